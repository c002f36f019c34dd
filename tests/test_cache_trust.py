"""A cache you can trust: verified artifacts, cache states, source fingerprints, safe publishing and job requests."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import pipeline.base
from pipeline.base import StageTask
import stages.scene.fingerprint as fingerprint
from pipeline import cli, job
from pipeline.tasks import ExpandPoses
from stages.common import InputError
from stages.scene.config import DemoSceneConfig, SceneConfig
from stages.scene.loaders import load_source
from tests.test_pipeline_cache import build, runs
from tests.toy_tasks import ToyEval, ToyMesh, ToyPoints, ToyResult

ROOT = Path(__file__).resolve().parent.parent


def fresh(task: StageTask) -> StageTask:
    """``task`` with its lineage and signature computed again (they are cached per task id)."""
    for prop in (StageTask.lineage, StageTask.signature):
        prop.fget.cache_clear()
    return task


# -- verified artifacts -------------------------------------------------------------------------------------------
def test_manifest_lists_every_file_with_size_and_hash(tmp_path: Path) -> None:
    t = ToyPoints(scene="demo", workdir=str(tmp_path))
    assert build(t)
    files = json.loads(t.folder.manifest.read_text())["files"]
    assert sorted(files) == ["points.txt", "step.txt"]
    import hashlib

    data = (t.folder.root / "points.txt").read_bytes()
    assert files["points.txt"] == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert t.folder.problems(hashes=True) == []


@pytest.mark.parametrize("tamper", ["delete", "truncate", "add"])
def test_tampered_folder_fails_the_size_check_and_is_recomputed(tmp_path: Path, tamper: str,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    t = ToyMesh(scene="demo", workdir=str(tmp_path))
    assert build(t)
    mesh = t.folder.root / "mesh.txt"
    original = mesh.read_bytes()
    if tamper == "delete":
        mesh.unlink()
    elif tamper == "truncate":
        mesh.write_bytes(original[:3])
    else:
        (t.folder.root / "extra.txt").write_text("x")
    assert not t.complete() and fresh(t).cache_state() == "invalid"
    assert "fails its size check" in caplog.text and str(t.folder.root) in caplog.text
    (tmp_path / "runs.log").unlink()
    assert build(fresh(t))
    assert runs(tmp_path) == ["ToyMesh"]  # recomputed; its upstream was not touched
    assert mesh.read_bytes() == original and t.folder.problems(hashes=True) == []
    aside = list(t.folder.root.parent.glob(t.signature + ".invalid-*"))
    assert len(aside) == 1 and (aside[0] / "extra.txt").exists() == (tamper == "add")


def test_verify_checks_hashes_and_names_the_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    t = ToyEval(scene="demo", workdir=str(tmp_path))
    assert build(t)
    assert cli.verify(t) == 0
    assert capsys.readouterr().out.count(" ok ") == 3
    mesh = t.clone(ToyMesh).folder.root / "mesh.txt"
    data = bytearray(mesh.read_bytes())
    data[0] ^= 1  # same size: only the hash can tell
    mesh.write_bytes(bytes(data))
    assert t.clone(ToyMesh).complete()  # the cheap check passes
    assert cli.verify(t) == 1
    out = capsys.readouterr().out
    assert "FAILED" in out and "mesh.txt: content differs from the manifest" in out and out.count(" ok ") == 2


def test_verify_command_reports_missing_stages_and_exits_0(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    code = cli.main(["verify", "--scene", "demo", "--config", "configs/tiny.yaml", "--task", "ExpandPoses",
                     "--workdir", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0 and "ExpandPoses" in out and "missing" in out and "0 failed" in out


# -- cache states -------------------------------------------------------------------------------------------------
def test_status_states(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    t = ToyMesh(scene="demo", workdir=str(tmp_path))
    assert t.cache_state() == "missing"
    assert build(t)
    assert t.cache_state() == t.clone(ToyPoints).cache_state() == "done"
    assert t.clone(ToyMesh, set="scene.downscale=3").cache_state() == "missing"  # other config: not stale
    lineage = json.loads(t.folder.manifest.read_text())["lineage"]
    assert lineage == t.lineage and set(lineage) == {"code", "input", "config"}
    lineage_signature = t.signature

    original = pipeline.base.code_fingerprint

    def edited_mesh(cls: type, stop: type, skip: tuple[str, ...] = ()) -> str:
        return "edited" if cls is ToyMesh else original(cls, stop, skip)

    with monkeypatch.context() as m:  # ToyMesh's code edited
        m.setattr(pipeline.base, "code_fingerprint", edited_mesh)
        edited = fresh(t)
        assert edited.signature != lineage_signature
        assert edited.cache_state() == "stale (code)" and edited.clone(ToyPoints).cache_state() == "done"
        edited.folder.begin()
        assert edited.cache_state() == "partial"
    with monkeypatch.context() as m:  # the source changed
        m.setattr(ToyPoints, "extra_signature", lambda self: {"source": "another"})
        other = fresh(t)
        assert other.cache_state() == other.clone(ToyPoints).cache_state() == "stale (input)"
    assert fresh(t).signature == lineage_signature
    cli.print_status(t)
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in out] == ["ToyPoints", "ToyMesh"] and all(" done " in line for line in out)


# -- concurrency --------------------------------------------------------------------------------------------------
def test_two_identical_concurrent_runs_both_succeed(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "luigi", "--module", "tests.toy_tasks", "ToyResult", "--scene", "demo",
           "--workdir", str(tmp_path), "--local-scheduler", "--log-level", "WARNING"]
    env = {**os.environ, "TOY_SLEEP": "0.1", "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for _ in range(2)]  # fmt: skip
    outputs = [p.communicate(timeout=120)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    assert sorted(runs(tmp_path)) == ["ToyEval", "ToyMesh", "ToyPoints", "ToyResult"]  # each stage computed once
    result = tmp_path / "demo" / "result"
    assert sorted(p.name for p in result.iterdir()) == ["SOURCE", "metrics.txt", "summary.txt"]
    assert (result / "summary.txt").read_text().startswith("summary of ")
    assert not list((tmp_path / "demo").glob("result.*"))


def test_publish_refuses_a_missing_source(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t = ToyResult(scene="demo", workdir=str(tmp_path))
    assert build(t)
    monkeypatch.setattr(ToyResult, "published_files", lambda self: {"mesh.ply": self.folder.root / "mesh.ply"})
    with pytest.raises(RuntimeError, match="missing .*mesh.ply"):
        t.publish()
    assert (t.result_dir / "metrics.txt").exists()  # the published result is left as it was


# -- cluster job requests -----------------------------------------------------------------------------------------
def test_job_accepts_only_the_projects_tasks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    params = ExpandPoses(scene="demo", workdir=str(tmp_path)).to_str_params()
    assert isinstance(job.load_task({"module": "pipeline.tasks", "class": "ExpandPoses", "params": params}),
                      ExpandPoses)
    (tmp_path / "evil.py").write_text(f"open({str(tmp_path / 'ran')!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    refused = [("evil", "ExpandPoses"), ("os", "system"), ("pipeline.tasks", "luigi"), ("tests.toy_tasks", "ToyMesh")]
    for module, name in refused:
        with pytest.raises(job.RequestError, match="not one of the project's stage tasks"):
            job.task_class(module, name)
    assert not (tmp_path / "ran").exists()  # a refused module is never imported
    monkeypatch.setenv(job.TRUSTED_MODULES_ENV, "tests.toy_tasks")
    assert job.task_class("tests.toy_tasks", "ToyMesh") is ToyMesh
    request = tmp_path / "x.request.json"
    request.write_text(json.dumps({"module": "evil", "class": "Evil", "params": {}, "cwd": str(tmp_path)}))
    res = subprocess.run([sys.executable, "-m", "pipeline.job", str(request)], cwd=ROOT, capture_output=True,
                         text=True, env={**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{tmp_path}"})
    assert res.returncode == 2 and "evil.Evil is not one of the project's stage tasks" in res.stderr
    assert not (tmp_path / "ran").exists()


# -- source fingerprints ------------------------------------------------------------------------------------------
SCENE, DEMO = SceneConfig(), DemoSceneConfig()


def test_fingerprint_sees_an_in_place_edit_in_the_middle_of_a_large_file(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    src, cache = tmp_path / "scene", tmp_path / "work" / ".cache" / "digests.json"
    (src / "normals").mkdir(parents=True)
    big = src / "normals" / "000.npy"
    np.save(big, np.random.default_rng(0).random((512, 512, 3), dtype=np.float32))  # 3 MiB
    (src / "cameras.json").write_text("{}")
    hashed: list[str] = []
    digest = fingerprint.sha256_file
    monkeypatch.setattr(fingerprint, "sha256_file", lambda p: hashed.append(Path(p).name) or digest(p))
    monkeypatch.setattr(fingerprint, "RACY_SECONDS", 0.0)  # the files were written just now
    base = fingerprint.fingerprint_source(src, SCENE, DEMO, cache)
    assert sorted(hashed) == ["000.npy", "cameras.json"] and len(json.loads(cache.read_text())) == 2
    hashed.clear()
    assert fingerprint.fingerprint_source(src, SCENE, DEMO, cache) == base and hashed == []  # a rerun hashes nothing
    with open(big, "r+b") as f:  # rows 20-50 of the first quarter: far from the start, middle and end of the file
        f.seek(big.stat().st_size // 4)
        f.write(b"\x00" * 4096)
    edited = fingerprint.fingerprint_source(src, SCENE, DEMO, cache)
    assert edited != base and hashed == ["000.npy"]
    assert fingerprint.fingerprint_source(src, SCENE, DEMO) == edited  # the same with no cache at all
    big.unlink()
    assert fingerprint.fingerprint_source(src, SCENE, DEMO, cache) not in (base, edited)
    assert len(json.loads(cache.read_text())) == 1  # the deleted file's entry is dropped


def test_fingerprint_does_not_cache_a_file_written_just_now(tmp_path: Path) -> None:
    src, cache = tmp_path / "scene", tmp_path / "digests.json"
    src.mkdir()
    (src / "cameras.json").write_text("{}")
    fingerprint.fingerprint_source(src, SCENE, DEMO, cache)
    assert not cache.exists()  # its timestamp could not yet tell a second edit within the same tick apart


def _ingp_scene(root: Path, file_path: str) -> Path:
    (root / "scene" / "images").mkdir(parents=True)
    img = np.zeros((8, 8, 3), np.uint8)
    for path in (root / "x.png", root / "scene" / ".hidden.png", *(root / "scene" / "images" / n for n in "ab")):
        cv2.imwrite(str(path.with_suffix(".png")), img)
    frames = [{"file_path": p, "transform_matrix": np.eye(4).tolist()} for p in ("images/a.png", file_path)]
    meta = {"fl_x": 8, "fl_y": 8, "cx": 4, "cy": 4, "w": 8, "h": 8, "frames": frames}
    (root / "scene" / "transforms.json").write_text(json.dumps(meta))
    return root / "scene"


@pytest.mark.parametrize("file_path", ["../x.png", "images/../../x.png", "ABS", ".hidden.png"])
def test_scene_may_not_read_files_outside_its_folder(tmp_path: Path, file_path: str) -> None:
    file_path = str(tmp_path / "x.png") if file_path == "ABS" else file_path
    folder = _ingp_scene(tmp_path, file_path)
    with pytest.raises(InputError) as err:
        load_source(folder)
    name = ".hidden.png" if "hidden" in file_path else str(tmp_path / "x.png")
    assert err.value.path.endswith(name) and "transforms.json" in str(err.value)
    assert len(load_source(_ingp_scene(tmp_path / "ok", "images/b.png")).views) == 2


def test_hashing_a_source_imports_no_mesh_library() -> None:
    """A cached rerun hashes the source first: the fingerprint module must not pull in open3d / trimesh (1.6 s)."""
    code = "import sys, stages.scene.fingerprint; print(sorted({'open3d', 'trimesh'} & set(sys.modules)))"
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True)
    assert res.stdout.strip() == "[]"
