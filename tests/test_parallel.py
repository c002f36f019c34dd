"""Parallel workers: a two-scene batch in parallel, the 'gpu' resource, no CUDA in the scheduling process, luigid."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
import urllib.parse
import urllib.request
from pathlib import Path

import luigi

import pipeline
from pipeline.batch import Batch
from tests.slurm_tasks import TinyBatchPower, TinyGpuPower, TinyPower, runs

REPO = Path(__file__).resolve().parent.parent


def overlap(a: tuple[str, float, float], b: tuple[str, float, float]) -> bool:
    return a[1] < b[2] and b[1] < a[2]


def test_batch_runs_two_scenes_in_parallel(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "TinyBatchPower", TinyBatchPower, raising=False)  # Batch finds tasks in pipeline
    scenes = tmp_path / "scenes.yaml"
    scenes.write_text("defaults: {task: TinyBatchPower}\nscenes:\n  - {scene: sceneA}\n  - {scene: sceneB}\n")
    workdir = tmp_path / "w"
    assert luigi.build([Batch(scenes_file=str(scenes), workdir=str(workdir))], local_scheduler=True, workers=2,
                       log_level="WARNING")
    folders = [TinyBatchPower(scene=s, workdir=str(workdir)).folder.root for s in ("sceneA", "sceneB")]
    assert folders[0].parent.parent.name == "sceneA" and folders[1].parent.parent.name == "sceneB"
    (a,), (b,) = runs(folders[0]), runs(folders[1])
    assert overlap(a, b), (a, b)  # each branch sleeps 8 x 0.25 s; run one after the other they would not overlap
    assert json.loads((folders[0] / "result.json").read_text()) != json.loads((folders[1] / "result.json").read_text())


def test_gpu_stages_never_run_at_once_on_one_machine(tmp_path):
    kw = dict(scene="demo", workdir=str(tmp_path), set="device=cuda", delay=0.15)
    tasks = [TinyGpuPower(power=2, **kw), TinyGpuPower(power=3, **kw)]
    assert all(t.resources == {"gpu": 1} for t in tasks)  # [resources] gpu=1 in pipeline/luigi.cfg
    assert TinyPower(power=2, **kw).resources == {}
    assert luigi.build(tasks, local_scheduler=True, workers=2, log_level="WARNING")
    (a,), (b,) = (runs(t.folder.root) for t in tasks)
    assert not overlap(a, b), (a, b)


def test_scheduling_process_never_initialises_cuda(tmp_path):
    """`import pipeline`, the real workflow graph and a 2-worker run make no CUDA call in the parent (fork-safe)."""
    script = textwrap.dedent(f"""
        import json, sys, torch
        calls = []
        for name in ("init", "_lazy_init", "is_available", "device_count", "current_device", "set_device"):
            def spy(*a, _f=getattr(torch.cuda, name), _n=name, **k):
                calls.append(_n)
                return _f(*a, **k)
            setattr(torch.cuda, name, spy)
        import luigi, pipeline
        from pipeline.base import StageTask
        from pipeline.cli import walk
        from tests.slurm_tasks import TinyGpuPower, TinyTotal
        w = {str(tmp_path)!r}
        top = pipeline.SurfaceSplatCycle(scene="demo", config="configs/tiny.yaml", workdir=w, cycles=2)
        graph = [t for t in walk(top) if isinstance(t, StageTask)]  # the real graph: what the scheduler evaluates
        assert len({{(t.signature, str(t.resources), t.complete()) for t in graph}}) > 10
        tasks = [TinyTotal(scene="demo", workdir=w), TinyGpuPower(scene="demo", workdir=w, power=7)]
        ok = luigi.build(tasks, local_scheduler=True, workers=2, log_level="WARNING")
        seen = list(calls)
        tasks[1].device  # control: the spies do see a CUDA query
        print(json.dumps({{"ok": ok, "parent": seen, "initialised": torch.cuda.is_initialized(), "control": calls}}))
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["ok"] and result["parent"] == [] and not result["initialised"]
    assert "is_available" in result["control"]
    manifest = json.loads(next(tmp_path.glob("demo/TinyGpuPower/*/manifest.json")).read_text())
    assert manifest["device"] in ("cpu", "cuda")  # decided in the worker process


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_central_scheduler_shows_progress(tmp_path):
    port = free_port()
    luigid = subprocess.Popen(
        [sys.executable, "-c", "import sys; from luigi.cmdline import luigid; luigid(sys.argv[1:])",
         "--address", "127.0.0.1", "--port", str(port), "--logdir", str(tmp_path),
         "--state-path", str(tmp_path / "state.pickle")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        url = f"http://127.0.0.1:{port}/api/task_list?" + urllib.parse.urlencode({"data": '{"status": "DONE"}'})
        end = time.time() + 30
        while True:
            try:
                urllib.request.urlopen(url, timeout=2)
                break
            except OSError:
                assert time.time() < end and luigid.poll() is None, "luigid did not start"
                time.sleep(0.2)
        task = TinyPower(scene="demo", workdir=str(tmp_path / "w"))
        assert luigi.build([task], scheduler_host="127.0.0.1", scheduler_port=port, workers=1, log_level="WARNING")
        tasks = json.loads(urllib.request.urlopen(url, timeout=5).read())["response"]
        info = tasks[task.task_id]
        assert info["progress_percentage"] == 100 and info["status_message"] == "step 8/8"
    finally:
        luigid.terminate()
        luigid.wait(timeout=30)


def test_stage_modules_load_torch_with_passive_openmp():
    """A bench or user script that imports a stage module (and torch with it) before ``pipeline`` still gets
    OMP_WAIT_POLICY=PASSIVE when libgomp loads: busy-waiting threads made two side-by-side runs ~40x slower."""
    code = "import os, sys; import stages.report; assert 'torch' in sys.modules; print(os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "PASSIVE"
