"""Slurm backend: sbatch flags, request round trip, and real runs on a one-node Slurm started by scripts/slurm-local.sh.

The Slurm tests need root (the script installs slurm-wlm + munge with apt-get when missing and runs the daemons).
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import luigi
import pytest

from pipeline import artifacts
from pipeline.cluster import JobFiles, cluster_config, job_resources, job_state, sbatch_command, write_request
from pipeline.config import ConfigError, load_config
from pipeline.job import TRUSTED_MODULES_ENV, load_task
from pipeline.tasks import ExpandPoses, SparsePoints
from tests.slurm_tasks import FAILURE_MARKER, TinyGpuPower, TinyPower, TinySource, TinyTotal

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "scripts" / "slurm-local.sh"
SLURM_DIR = Path(os.environ.get("SURFACESPLAT_SLURM_DIR", "/tmp/surfacesplat-slurm"))
STARTED_BY_TESTS = "started-by-tests"  # marker in the leases folder: a test session started the running cluster
SLURM = "cluster.backend=slurm cluster.cpus=1 cluster.mem= cluster.time=10 cluster.gpus=0 cluster.poll_seconds=0.3"


# -- without a cluster -------------------------------------------------------------------------------------------
def test_resources_per_stage_kind_and_overrides():
    conf = cluster_config(load_config("", "cluster.cpus=8 cluster.mem=32G cluster.gpus=2 cluster.gpu_partition=gpu "
                                          "cluster.partition=cpu cluster.extra_flags='--qos=high --account=p1'"))
    conf.overrides = {"TinyGpuPower": {"mem": "64G", "time": "08:00:00"}}
    cpu = job_resources(conf, "TinyPower", gpu=False).sbatch_flags()
    gpu = job_resources(conf, "TinyGpuPower", gpu=True).sbatch_flags()
    assert cpu == ["--cpus-per-task=8", "--mem=32G", "--time=04:00:00", "--partition=cpu", "--qos=high", "--account=p1"]
    assert gpu == ["--cpus-per-task=8", "--mem=64G", "--time=08:00:00", "--partition=gpu", "--gpus=2",
                   "--qos=high", "--account=p1"]
    conf.gpus = 0  # GPU stages then run on CPU nodes of the default partition
    assert job_resources(conf, "TinyPower", gpu=True).sbatch_flags()[3:] == ["--partition=cpu", "--qos=high",
                                                                              "--account=p1"]
    conf.overrides = {"TinyPower": {"memory": "1G"}}
    with pytest.raises(ConfigError, match="memory"):
        cluster_config({"cluster": {"overrides": conf.overrides}})
    with pytest.raises(ConfigError, match="not a task name"):
        cluster_config({"cluster": {"overrides": {"FineSFD": {"mem": "1G"}}}})
    with pytest.raises(ConfigError, match="backend"):
        cluster_config(load_config("", "cluster.backend=pbs"))


def test_cluster_section_is_not_part_of_signatures(tmp_path):
    local = TinyTotal(scene="demo", workdir=str(tmp_path))
    slurm = TinyTotal(scene="demo", workdir=str(tmp_path), set=SLURM + " cluster.cpus=16")
    assert local.task_id != slurm.task_id
    assert local.signature == slurm.signature and local.folder == slurm.folder


def test_request_round_trip_and_sbatch_command(tmp_path, monkeypatch):
    monkeypatch.setenv(TRUSTED_MODULES_ENV, "tests.slurm_tasks")
    task = TinyGpuPower(scene="demo", workdir=str(tmp_path), set=SLURM + " cluster.gpus=1", power=3, delay=0.5)
    files = JobFiles(task.folder.root)
    files.root.parent.mkdir(parents=True)
    write_request(task, files)
    request = json.loads(files.request.read_text())
    assert request["module"] == "tests.slurm_tasks" and request["class"] == "TinyGpuPower"
    again = load_task(request)
    assert again.task_id == task.task_id and again.signature == task.signature
    cmd = sbatch_command(task, cluster_config(task.cfg), files)
    assert cmd[:2] == ["sbatch", "--parsable"] and "--gpus=1" in cmd
    assert f"--output={files.log}" in cmd and any(a.startswith("--job-name=TinyGpuPower.") for a in cmd)
    assert cmd[-1].startswith("--wrap=") and f"-m pipeline.job {files.request}" in cmd[-1]


# -- on the local Slurm cluster ----------------------------------------------------------------------------------
@contextlib.contextmanager
def cluster_lock() -> Iterator[Path]:
    """The folder of the test sessions' leases on the local cluster, held exclusively (flock) while in use."""
    leases = SLURM_DIR / "test-sessions"
    leases.mkdir(parents=True, exist_ok=True)
    with open(leases / ".lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        for lease in leases.glob("*.pid"):  # sessions that died without their teardown
            if not Path(f"/proc/{lease.stem}").exists():
                lease.unlink()
        yield leases


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    """A one-node Slurm on 127.0.0.1 and a workdir. Test sessions on one machine share the cluster: each holds a
    lease while it runs, and the last one out stops the cluster if a test session started it (one that was running
    before any test session is left running)."""
    with cluster_lock() as leases:
        running = subprocess.run(["bash", str(SCRIPT), "status"], capture_output=True).returncode == 0
        if not running:
            subprocess.run(["bash", str(SCRIPT), "start"], check=True, timeout=900)
            (leases / STARTED_BY_TESTS).touch()
        (leases / f"{os.getpid()}.pid").touch()
    patch = pytest.MonkeyPatch()
    patch.setenv("SLURM_CONF", str(SLURM_DIR / "slurm.conf"))
    yield tmp_path_factory.mktemp("slurm")  # one workdir: the Tiny tests share TinySource
    patch.undo()
    with cluster_lock() as leases:
        (leases / f"{os.getpid()}.pid").unlink(missing_ok=True)
        if (leases / STARTED_BY_TESTS).exists() and not any(leases.glob("*.pid")):
            subprocess.run(["bash", str(SCRIPT), "stop"], check=True, timeout=120)
            (leases / STARTED_BY_TESTS).unlink()


def luigi_cmd(task: str, workdir: Path, *args: str, workers: int = 1) -> list[str]:
    return [sys.executable, "-m", "luigi", "--module", "tests.slurm_tasks", task, "--scene", "demo",
            "--workdir", str(workdir), "--set", SLURM, "--workers", str(workers), "--local-scheduler", *args]


def luigi_env() -> dict[str, str]:
    path = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path, TRUSTED_MODULES_ENV: "tests.slurm_tasks"}  # the jobs inherit it


def run_luigi(tmp_path: Path, task: str, workdir: Path, *args: str, workers: int = 1) -> subprocess.CompletedProcess:
    return subprocess.run(luigi_cmd(task, workdir, *args, workers=workers), cwd=tmp_path, env=luigi_env(),
                          capture_output=True, text=True, timeout=180)


def stage_folders(workdir: Path) -> dict[str, Path]:
    """'<Stage>/<signature>' -> folder of every completed stage."""
    return {f"{m.parent.parent.name}/{m.parent.name}": m.parent for m in workdir.glob("demo/*/*/manifest.json")}


def untimed(figures: dict) -> dict:
    """Key figures without wall-clock timings."""
    return {k: v for k, v in figures.items() if k not in ("seconds", "wall_time_s") and not k.endswith("_seconds")}


def wait_for(condition, timeout: float = 60.0) -> None:
    end = time.time() + timeout
    while not condition():
        assert time.time() < end, "timed out"
        time.sleep(0.2)


def test_slurm_batch_equals_local_run(slurm, tmp_path):
    """PrepareScene -> (SparsePoints | ExpandPoses) on the tiny demo: one Slurm job per stage, 2 workers."""
    local_dir, slurm_dir = tmp_path / "local", tmp_path / "slurm"
    tasks = [cls(scene="demo", config="tiny.yaml", workdir=str(local_dir)) for cls in (SparsePoints, ExpandPoses)]
    assert luigi.build(tasks, local_scheduler=True, workers=1, log_level="WARNING")
    batch = tmp_path / "scenes.yaml"
    batch.write_text(json.dumps({"defaults": {"config": "tiny.yaml", "set": SLURM},
                                 "scenes": [{"scene": "demo", "task": "SparsePoints"},
                                            {"scene": "demo", "task": "ExpandPoses"}]}))
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "batch", str(batch), "--workdir", str(slurm_dir),
                           "--workers", "2"], cwd=tmp_path, env=luigi_env(), capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    local, remote = stage_folders(local_dir), stage_folders(slurm_dir)
    assert sorted(remote) == sorted(local) and len(remote) == 3  # same stages, same signatures
    job_ids = set()
    for key, folder in remote.items():
        manifest, reference = artifacts.read_manifest(folder), artifacts.read_manifest(local[key])
        assert manifest["job_id"] == JobFiles(folder).current_job() and reference["job_id"] is None
        job_ids.add(manifest["job_id"])
        for field in ("signature", "config", "upstream"):
            assert manifest[field] == reference[field], (key, field)
        assert untimed(manifest["figures"]) == untimed(reference["figures"]), key
    assert len(job_ids) == 3  # one Slurm job per stage
    key_outputs = ["scene.json", "gt_mesh.ply", "images/train_000.png", "masks/train_000.png", "points3D.ply",
                   "cameras.json"]
    compared = 0
    for key, folder in remote.items():
        for name in key_outputs:
            if (local[key] / name).exists():
                assert (folder / name).read_bytes() == (local[key] / name).read_bytes(), (key, name)
                compared += 1
    assert compared == len(key_outputs)


def test_failing_stage_fails_luigi_with_the_job_log_tail(slurm, tmp_path):
    failed = run_luigi(tmp_path, "TinyPower", slurm, "--fail")
    assert failed.returncode != 0
    output = failed.stdout + failed.stderr
    assert "ended FAILED" in output and "last lines of" in output
    assert f"RuntimeError: {FAILURE_MARKER} at step 0" in output  # the job's traceback, in the Luigi error
    task = TinyPower(scene="demo", workdir=str(slurm), set=SLURM, fail=True)
    assert not task.folder.is_complete() and FAILURE_MARKER in JobFiles(task.folder.root).log.read_text()
    assert artifacts.read_manifest(task.clone(TinySource).folder.root)["job_id"]  # the upstream stage did run


def test_killed_luigi_rerun_waits_for_the_running_job(slurm, tmp_path):
    workdir = slurm
    task = TinyPower(scene="demo", workdir=str(workdir), set=SLURM, power=4, delay=0.5)
    files = JobFiles(task.folder.root)
    first = subprocess.Popen(luigi_cmd("TinyPower", workdir, "--power", "4", "--delay", "0.5"), cwd=tmp_path,
                             env=luigi_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    try:
        wait_for(lambda: (task.folder.partial / "step0.json").exists())
    finally:
        os.killpg(first.pid, signal.SIGKILL)  # the Luigi process and its workers; the Slurm job lives on
        first.wait()
    job_id = files.current_job()
    assert job_state(job_id)[0] == "RUNNING" and not task.folder.is_complete()

    rerun = run_luigi(tmp_path, "TinyPower", workdir, "--power", "4", "--delay", "0.5")
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert files.jobs.read_text().count("\n") == 1  # no second submission
    assert files.log.read_text().count("submitting TinyPower") == 1
    assert (task.folder.root / "starts.txt").read_text().split() == [job_id]  # computed once, by that job
    assert artifacts.read_manifest(task.folder.root)["job_id"] == job_id


def test_dead_job_is_resubmitted_and_resumes_from_checkpoint(slurm, tmp_path):
    workdir = slurm
    task = TinyPower(scene="demo", workdir=str(workdir), set=SLURM, power=5, delay=0.5)
    files = JobFiles(task.folder.root)
    first = subprocess.Popen(luigi_cmd("TinyPower", workdir, "--power", "5", "--delay", "0.5"), cwd=tmp_path,
                             env=luigi_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for(lambda: (task.folder.partial / "step1.json").exists())
    dead = files.current_job()
    subprocess.run(["scancel", dead], check=True)
    output, _ = first.communicate(timeout=60)
    assert first.returncode != 0 and f"Slurm job {dead} ended CANCELLED" in output
    checkpoint = {p.name: p.stat().st_mtime_ns for p in task.folder.partial.glob("step*.json")}
    assert len(checkpoint) >= 2

    rerun = run_luigi(tmp_path, "TinyPower", workdir, "--power", "5", "--delay", "0.5")
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    second = files.current_job()
    assert second != dead and files.jobs.read_text().count("\n") == 2
    assert (task.folder.root / "starts.txt").read_text().split() == [dead, second]
    for name, mtime in checkpoint.items():  # the resubmitted job kept the first job's steps
        assert (task.folder.root / name).stat().st_mtime_ns == mtime
    values = json.loads((TinySource(scene="demo", workdir=str(workdir)).folder.root / "values.json").read_text())
    assert json.loads((task.folder.root / "result.json").read_text()) == [v**5 for v in values]


def test_unrecorded_job_in_the_queue_is_adopted(slurm, tmp_path, monkeypatch):
    """A run killed between sbatch and recording the id: the rerun finds the job by its name in squeue."""
    monkeypatch.setenv(TRUSTED_MODULES_ENV, "tests.slurm_tasks")  # the jobs sbatch'ed from this process inherit it
    task = TinyPower(scene="demo", workdir=str(slurm), set=SLURM, power=6, delay=0.3)
    assert luigi.build([task.clone(TinySource)], local_scheduler=True, workers=1, log_level="WARNING")
    files = JobFiles(task.folder.root)
    files.root.parent.mkdir(parents=True, exist_ok=True)
    write_request(task, files)
    submitted = subprocess.run(sbatch_command(task, cluster_config(task.cfg), files), capture_output=True,
                               text=True, check=True).stdout.strip()
    assert files.current_job() is None
    rerun = run_luigi(tmp_path, "TinyPower", slurm, "--power", "6", "--delay", "0.3")
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert files.current_job() == submitted and "submitting" not in files.log.read_text()
    assert (task.folder.root / "starts.txt").read_text().split() == [submitted]
    assert artifacts.read_manifest(task.folder.root)["job_id"] == submitted
