"""Code fingerprints: a stage's signature covers the code it runs, and only that code."""
from __future__ import annotations

import shutil
from typing import Callable

import pytest

import pipeline
import pipeline.fingerprint as fp
from pipeline.base import StageTask

TASKS = {name: getattr(pipeline, name) for name in pipeline.__all__
         if isinstance(getattr(pipeline, name), type) and issubclass(getattr(pipeline, name), StageTask)}  # fmt: skip


def readers(module: str) -> set[str]:
    return {name for name, cls in TASKS.items() if module in fp.code_modules(cls, StageTask)}


def test_each_stage_module_is_read_by_the_stages_that_run_it():
    assert readers("stages.sdf.train") == {"CoarseSDF", "FineSDF", "NeuSG"}
    assert readers("stages.visual_hull") == {"VisualHull"}
    assert readers("stages.stereo") == {"StereoPoints"}
    assert "stages.sdf.train" not in fp.code_modules(pipeline.ExtractMesh, StageTask)  # the package's __init__ is not
    assert "stages.gaussians.train" in fp.code_modules(pipeline.TrainGaussians, StageTask)
    assert readers("stages.gaussians.config") >= {"TrainGaussians", "RenderNovelViews"}
    assert not readers("stages.gaussians.config") & {"VisualHull", "CoarseSDF", "ExtractMesh"}  # 3DGS edits: no SDF rerun


def test_fine_sdf_reads_the_neusg_code_only_with_the_constraints(tmp_path):
    def modules(neusg_constraints: bool) -> list[str]:
        task = pipeline.FineSDF(scene="demo", config="configs/tiny.yaml", workdir=str(tmp_path),
                                set=f"cycle.neusg_constraints={str(neusg_constraints).lower()}")
        return fp.code_modules(pipeline.FineSDF, StageTask, task.code_skip)

    plain, joint = modules(False), modules(True)
    assert "stages.sdf.fine" in plain and not [m for m in plain if m.startswith(("stages.neusg", "stages.gaussians"))]
    assert {"stages.neusg.run", "stages.gaussians.train", "stages.sdf.fine"} <= set(joint)
    assert fp.code_fingerprint(pipeline.FineSDF, StageTask, ("joint_sdf",)) != fp.code_fingerprint(
        pipeline.FineSDF, StageTask)


@pytest.fixture
def fresh_caches():
    caches = (fp.code_fingerprint, fp._task_code, fp._module_closure, fp._direct_imports)
    for cache in caches:
        cache.cache_clear()
    yield
    for cache in caches:
        cache.cache_clear()


def fingerprints_with_edit(tmp_path, monkeypatch, module: str, edit: Callable[[str], str]) -> dict[str, str]:
    """Every stage's code fingerprint with ``module``'s source replaced by ``edit(source)``."""
    edited = tmp_path / "edited.py"
    shutil.copy(fp.module_file(module), edited)
    edited.write_text(edit(edited.read_text()))
    original = fp.module_file
    monkeypatch.setattr(fp, "module_file", lambda name: edited if name == module else original(name))
    fp.code_fingerprint.cache_clear()  # what the file says is read again; which modules import which is unchanged
    return {name: fp.code_fingerprint(cls, StageTask) for name, cls in TASKS.items()}


def test_editing_a_module_changes_exactly_its_readers_fingerprints(tmp_path, monkeypatch, fresh_caches):
    before = {name: fp.code_fingerprint(cls, StageTask) for name, cls in TASKS.items()}
    after = fingerprints_with_edit(tmp_path, monkeypatch, "stages.sdf.mesh", lambda src: src + "\n_EDIT = 1\n")
    changed = {name for name in TASKS if before[name] != after[name]}
    assert changed == readers("stages.sdf.mesh")
    assert {"ExtractMesh", "FineSDF", "VisualHull"} <= changed
    assert not changed & {"PrepareScene", "CoarseSDF", "TrainGaussians", "SparsePoints"}


def reworded(source: str) -> str:
    """``source`` with another module docstring, comments and blank lines: nothing the interpreter runs."""
    _, doc, rest = source.split('"""', 2)
    return f'"""Reworded. {doc}"""\n\n# a comment\n' + rest.replace("\n\n", "\n\n\n", 3) + "\n# the end\n"


def test_comments_docstrings_and_layout_change_no_fingerprint(tmp_path, monkeypatch, fresh_caches):
    before = {name: fp.code_fingerprint(cls, StageTask) for name, cls in TASKS.items()}
    assert fingerprints_with_edit(tmp_path, monkeypatch, "stages.sdf.mesh", reworded) == before
    same = ("def f(x):\n    '''Doc.'''\n    return x  # c\n", "def f(x):\n\n    return x\n")
    assert fp.code_text(same[0]) == fp.code_text(same[1])
    assert fp.code_text("def f(x):\n    return x\n") != fp.code_text("def f(x):\n    return -x\n")
    assert fp.code_text("x = 'a'  # c\n") != fp.code_text("x = 'b'\n")  # strings that are values count


def test_signature_carries_the_code_fingerprint(tmp_path):
    task = pipeline.ExtractMesh(scene="demo", config="configs/tiny.yaml", workdir=str(tmp_path))
    other = pipeline.ExtractMesh(scene="demo", config="configs/tiny.yaml", workdir=str(tmp_path))
    assert task.signature == other.signature
    assert fp.code_fingerprint(pipeline.ExtractMesh, StageTask) != fp.code_fingerprint(pipeline.CoarseSDF, StageTask)
