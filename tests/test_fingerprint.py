"""Code fingerprints: a stage's signature covers the code it runs, and only that code."""
from __future__ import annotations

import shutil

import pytest

import pipeline
import pipeline.fingerprint as fp
from pipeline.base import StageTask

TASKS = {name: getattr(pipeline, name) for name in pipeline.__all__
         if isinstance(getattr(pipeline, name), type) and issubclass(getattr(pipeline, name), StageTask)}  # fmt: skip


def readers(module: str) -> set[str]:
    return {name for name, cls in TASKS.items() if module in fp.code_modules(cls, StageTask)}


def test_each_stage_module_is_read_by_the_stages_that_run_it():
    assert readers("stages.sdf.train") == {"CoarseSDF", "FineSDF", "NeuSG"}  # FineSDF: NeuSG constraints too
    assert readers("stages.visual_hull") == {"VisualHull"}
    assert readers("stages.stereo") == {"StereoPoints"}
    assert "stages.sdf.train" not in fp.code_modules(pipeline.ExtractMesh, StageTask)  # the package's __init__ is not
    assert "stages.gaussians.train" in fp.code_modules(pipeline.TrainGaussians, StageTask)
    assert readers("stages.gaussians.config") >= {"TrainGaussians", "RenderNovelViews"}
    assert not readers("stages.gaussians.config") & {"VisualHull", "CoarseSDF", "ExtractMesh"}  # 3DGS edits: no SDF rerun


@pytest.fixture
def fresh_caches():
    caches = (fp.code_fingerprint, fp._task_code, fp._module_closure, fp._direct_imports)
    for cache in caches:
        cache.cache_clear()
    yield
    for cache in caches:
        cache.cache_clear()


def test_editing_a_module_changes_exactly_its_readers_fingerprints(tmp_path, monkeypatch, fresh_caches):
    before = {name: fp.code_fingerprint(cls, StageTask) for name, cls in TASKS.items()}
    edited = tmp_path / "mesh.py"
    shutil.copy(fp.module_file("stages.sdf.mesh"), edited)
    edited.write_text(edited.read_text() + "\n# an edit\n")
    original = fp.module_file
    monkeypatch.setattr(fp, "module_file", lambda name: edited if name == "stages.sdf.mesh" else original(name))
    fp.code_fingerprint.cache_clear()  # what the file says is read again; which modules import which is unchanged
    after = {name: fp.code_fingerprint(cls, StageTask) for name, cls in TASKS.items()}
    changed = {name for name in TASKS if before[name] != after[name]}
    assert changed == readers("stages.sdf.mesh")
    assert {"ExtractMesh", "FineSDF", "VisualHull"} <= changed
    assert not changed & {"PrepareScene", "CoarseSDF", "TrainGaussians", "SparsePoints"}


def test_signature_carries_the_code_fingerprint(tmp_path):
    task = pipeline.ExtractMesh(scene="demo", config="configs/tiny.yaml", workdir=str(tmp_path))
    other = pipeline.ExtractMesh(scene="demo", config="configs/tiny.yaml", workdir=str(tmp_path))
    assert task.signature == other.signature
    assert fp.code_fingerprint(pipeline.ExtractMesh, StageTask) != fp.code_fingerprint(pipeline.CoarseSDF, StageTask)
