"""The stage framework: signatures, caching, selective reruns, atomic completion, resume after SIGKILL."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import luigi
import pytest

import pipeline  # noqa: F401  (loads the shipped luigi.cfg)
from tests.toy_tasks import ToyEval, ToyMesh, ToyPoints

ROOT = Path(__file__).resolve().parent.parent


def build(task: luigi.Task) -> bool:
    return luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")


def runs(workdir: Path) -> list[str]:
    log = workdir / "runs.log"
    return log.read_text().split() if log.exists() else []


def test_identical_rerun_does_nothing(tmp_path: Path) -> None:
    assert build(ToyEval(scene="demo", workdir=str(tmp_path)))
    assert runs(tmp_path) == ["ToyPoints", "ToyMesh", "ToyEval"]
    assert build(ToyEval(scene="demo", workdir=str(tmp_path)))
    assert runs(tmp_path) == ["ToyPoints", "ToyMesh", "ToyEval"]  # nothing re-ran


def test_changing_one_section_reruns_that_stage_and_downstream_only(tmp_path: Path) -> None:
    assert build(ToyEval(scene="demo", workdir=str(tmp_path)))
    (tmp_path / "runs.log").unlink()
    t = ToyEval(scene="demo", workdir=str(tmp_path), set="scene.downscale=3")
    assert t.clone(ToyPoints).signature == ToyPoints(scene="demo", workdir=str(tmp_path)).signature
    assert t.clone(ToyMesh).signature != ToyMesh(scene="demo", workdir=str(tmp_path)).signature
    assert build(t)
    assert runs(tmp_path) == ["ToyMesh", "ToyEval"]
    # a key no stage of this graph reads changes nothing
    (tmp_path / "runs.log").unlink()
    assert build(ToyEval(scene="demo", workdir=str(tmp_path), set="scene.downscale=3 demo.seed=5"))
    assert runs(tmp_path) == []


def test_manifest_contents(tmp_path: Path) -> None:
    t = ToyMesh(scene="demo", workdir=str(tmp_path))
    assert build(t)
    import json

    m = json.loads(t.folder.manifest.read_text())
    assert m["signature"] == t.signature and m["stage"] == "ToyMesh"
    assert m["upstream"]["points"]["signature"] == t.clone(ToyPoints).signature
    assert "scene" in m["config"] and m["wall_time_s"] >= 0
    assert t.folder.root.parent.name == "ToyMesh" and t.folder.root.parent.parent.name == "demo"


def test_bad_input_leaves_no_artifact(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TOY_BAD_INPUT", "1")
    t = ToyMesh(scene="demo", workdir=str(tmp_path))
    assert not build(t)
    assert not t.folder.root.exists() and not t.folder.partial.exists()


def _luigi_cmd(workdir: Path) -> list[str]:
    return [sys.executable, "-m", "luigi", "--module", "tests.toy_tasks", "ToyEval", "--scene", "demo",
            "--workdir", str(workdir), "--local-scheduler", "--log-level", "WARNING"]


def test_sigkill_then_resume(tmp_path: Path) -> None:
    env = {**os.environ, "TOY_SLEEP": "0.4", "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(_luigi_cmd(tmp_path), cwd=ROOT, env=env, start_new_session=True)
    t = ToyPoints(scene="demo", workdir=str(tmp_path))
    deadline = time.time() + 60
    while time.time() < deadline and not (t.folder.partial / "step.txt").exists():
        time.sleep(0.05)
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert t.folder.partial.exists() and not t.folder.root.exists()  # nothing complete-looking
    done_before = int((t.folder.partial / "step.txt").read_text())
    assert 0 < done_before < 5
    env["TOY_SLEEP"] = "0"
    subprocess.run(_luigi_cmd(tmp_path), cwd=ROOT, env=env, check=True)
    assert t.folder.is_complete() and not t.folder.partial.exists()
    assert f"resumed_from={done_before}" in (t.folder.root / "points.txt").read_text()


def test_failed_run_exits_nonzero(tmp_path: Path) -> None:
    env = {**os.environ, "TOY_BAD_INPUT": "1", "PYTHONPATH": str(ROOT)}
    res = subprocess.run(_luigi_cmd(tmp_path), cwd=ROOT, env=env, capture_output=True, text=True)
    assert res.returncode != 0
    assert "toy bad input" in res.stdout + res.stderr
