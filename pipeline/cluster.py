"""Slurm submission of one stage: ``run_on_cluster(task)``, called by ``StageTask.run`` under the stage's lock.

One stage = one batch job whose command is ``python -m pipeline.job <signature>.request.json``; the job re-creates the
task on the compute node and computes it into the shared ``<signature>.partial/`` folder (``StageTask.run_here``).
The Luigi worker waits for the job with ``scontrol show job``. Files beside the stage folder ``<signature>/``:

- ``<signature>.request.json``: what the job runs (task module, class, ``to_str_params()``, directory);
- ``<signature>.job``: one line per submitted job (``JOBID<TAB>time``); the last line is the stage's current job, so
  a rerun while that job is queued or running waits for it instead of submitting a duplicate;
- ``<signature>.log``: stdout and stderr of the jobs (appended; a header line per submission);
- ``<signature>.progress``: the running job's last progress, relayed to the Luigi scheduler.

A job that died (failed, cancelled, timed out, node lost) is resubmitted by the next run, and the stage resumes from
the checkpoint in its partial folder. Luigi 3.8 has no Slurm support, hence ``sbatch``/``scontrol`` here.
"""
from __future__ import annotations

import getpass
import hashlib
import json
import logging
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Optional

from luigi.task_register import Register, TaskClassNotFoundException

from pipeline.config import ConfigError, section
from pipeline.settings import ClusterConfig

if TYPE_CHECKING:
    from pipeline.base import StageTask

logger = logging.getLogger("pipeline")

REPO_ROOT = Path(__file__).resolve().parent.parent  # holds pipeline/ and stages/; on PYTHONPATH of every job
OVERRIDE_KEYS = ("cpus", "mem", "time", "partition", "gpus", "extra_flags")
# Job states in which the job may still run (anything else has ended); see `man squeue`, JOB STATE CODES.
ACTIVE_STATES = frozenset({
    "PENDING", "CONFIGURING", "RUNNING", "COMPLETING", "SUSPENDED", "REQUEUED", "REQUEUE_FED", "REQUEUE_HOLD",
    "RESIZING", "SIGNALING", "STAGE_OUT", "STOPPED", "RESV_DEL_HOLD",
})
LOG_TAIL_LINES = 20
MAX_QUERY_FAILURES = 5  # consecutive failed scontrol calls before a waiting worker gives up


class ClusterError(RuntimeError):
    """Submitting or running a stage's cluster job failed (the message carries the job log's tail)."""


@dataclass(frozen=True)
class JobFiles:
    """The submission files beside one stage folder."""

    root: Path  # <workdir>/<scene>/<stage>/<signature>

    def _beside(self, suffix: str) -> Path:
        return self.root.with_name(self.root.name + suffix)

    @property
    def request(self) -> Path:
        return self._beside(".request.json")

    @property
    def jobs(self) -> Path:
        return self._beside(".job")

    @property
    def log(self) -> Path:
        return self._beside(".log")

    @property
    def progress(self) -> Path:
        return self._beside(".progress")

    def current_job(self) -> Optional[str]:
        """The id of the last job submitted for this stage, if any."""
        if not self.jobs.exists():
            return None
        lines = [ln.split("\t")[0] for ln in self.jobs.read_text().splitlines() if ln.strip()]
        return lines[-1] if lines else None

    def record(self, job_id: str) -> None:
        with open(self.jobs, "a") as fh:
            fh.write(f"{job_id}\t{time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n")
            fh.flush()
            os.fsync(fh.fileno())

    def log_tail(self, n: int = LOG_TAIL_LINES) -> str:
        if not self.log.exists():
            return f"(no log at {self.log})"
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])


@dataclass(frozen=True)
class JobResources:
    """What one stage asks the scheduler for."""

    cpus: int
    mem: str
    time: str
    partition: str
    gpus: int
    extra_flags: str

    def sbatch_flags(self) -> list[str]:
        flags = [f"--cpus-per-task={self.cpus}"]
        if self.mem:
            flags.append(f"--mem={self.mem}")
        if self.time:
            flags.append(f"--time={self.time}")
        if self.partition:
            flags.append(f"--partition={self.partition}")
        if self.gpus > 0:
            flags.append(f"--gpus={self.gpus}")
        return flags + shlex.split(self.extra_flags)


def cluster_config(cfg: Mapping[str, Any]) -> ClusterConfig:
    """The typed ``cluster`` section of a merged config tree (per-stage override keys checked)."""
    conf = section(cfg, "cluster")
    if conf.backend not in ("local", "slurm"):
        raise ConfigError(f"cluster.backend: expected 'local' or 'slurm', got {conf.backend!r}")
    for stage, values in (conf.overrides or {}).items():
        try:
            Register.get_task_cls(stage)
        except TaskClassNotFoundException:
            raise ConfigError(f"cluster.overrides: {stage!r} is not a task name") from None
        unknown = sorted(set(values or {}) - set(OVERRIDE_KEYS))
        if unknown:
            raise ConfigError(f"cluster.overrides.{stage}: unknown keys {unknown}; valid: {list(OVERRIDE_KEYS)}")
    return conf


def job_resources(conf: ClusterConfig, stage: str, gpu: bool) -> JobResources:
    """Resources of stage ``stage``: the defaults (GPUs and GPU partition only for GPU stages), then its overrides."""
    values: dict[str, Any] = {
        "cpus": conf.cpus,
        "mem": conf.mem,
        "time": conf.time,
        "partition": (conf.gpu_partition or conf.partition) if gpu and conf.gpus > 0 else conf.partition,
        "gpus": conf.gpus if gpu else 0,
        "extra_flags": conf.extra_flags,
    }
    values.update((conf.overrides or {}).get(stage) or {})
    return JobResources(
        cpus=int(values["cpus"]),
        mem=str(values["mem"] or ""),
        time=str(values["time"] or ""),
        partition=str(values["partition"] or ""),
        gpus=int(values["gpus"] or 0),
        extra_flags=str(values["extra_flags"] or ""),
    )


def job_name(task: "StageTask") -> str:
    """Unique per stage folder: stage, signature and a hash of the folder's absolute path (two workdirs never mix)."""
    where = hashlib.sha256(str(task.folder.root.resolve()).encode()).hexdigest()[:6]
    return f"{type(task).__name__}.{task.signature}.{where}"


def write_request(task: "StageTask", files: JobFiles) -> None:
    """Serialise what the compute node needs to re-create ``task``."""
    cls = type(task)
    module = sys.modules[cls.__module__]
    if cls.__module__ == "__main__" or not getattr(module, "__file__", None):
        raise ClusterError(f"{cls.__name__}: a task submitted to the cluster must live in an importable module")
    request = {
        "module": cls.__module__,
        "class": cls.__name__,
        "params": task.to_str_params(),
        "cwd": os.getcwd(),
        "signature": task.signature,
    }
    tmp = files.request.with_name(files.request.name + ".tmp")
    tmp.write_text(json.dumps(request, indent=1))
    os.replace(tmp, files.request)


def sbatch_command(task: "StageTask", conf: ClusterConfig, files: JobFiles) -> list[str]:
    """The ``sbatch`` call that runs ``task`` as one job."""
    python = conf.python or sys.executable
    wrap = (f"export PYTHONPATH={shlex.quote(str(REPO_ROOT))}${{PYTHONPATH:+:$PYTHONPATH}}; "
            f"exec {shlex.quote(python)} -m pipeline.job {shlex.quote(str(files.request.resolve()))}")
    resources = job_resources(conf, type(task).__name__, task.gpu)
    return [
        "sbatch", "--parsable",
        f"--job-name={job_name(task)}",
        f"--output={files.log.resolve()}", "--open-mode=append",
        f"--chdir={os.getcwd()}",
        *resources.sbatch_flags(),
        f"--wrap={wrap}",
    ]


def _slurm(cmd: list[str]) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except FileNotFoundError:
        raise ClusterError(f"{cmd[0]} not found: cluster.backend=slurm needs the Slurm client commands") from None
    except subprocess.TimeoutExpired:
        raise ClusterError(f"{' '.join(cmd[:3])}: no answer from Slurm in 60 s") from None


def job_state(job_id: str) -> Optional[tuple[str, str]]:
    """(JobState, JobName) of a job the controller still knows, None for an unknown (long finished) job."""
    proc = _slurm(["scontrol", "show", "job", "-o", job_id])
    if proc.returncode != 0:
        if "Invalid job id" in proc.stderr:
            return None
        raise ClusterError(f"scontrol show job {job_id}: {proc.stderr.strip() or proc.stdout.strip()}")
    state = re.search(r"\bJobState=(\S+)", proc.stdout)
    name = re.search(r"\bJobName=(\S+)", proc.stdout)
    if state is None:
        return None
    return state.group(1), name.group(1) if name else ""


def live_job(files: JobFiles, name: str) -> Optional[str]:
    """The stage's job that is still queued or running: its recorded job, else one of ours with the stage's name."""
    recorded = files.current_job()
    if recorded is not None:
        info = job_state(recorded)
        if info is not None and info[0] in ACTIVE_STATES and info[1] == name:
            return recorded
    proc = _slurm(["squeue", "--noheader", f"--user={getpass.getuser()}", f"--name={name}", "--format=%i %T"])
    if proc.returncode != 0:
        raise ClusterError(f"squeue: {proc.stderr.strip()}")
    for line in proc.stdout.splitlines():
        job_id, _, state = line.strip().partition(" ")
        if state in ACTIVE_STATES:
            if job_id != recorded:
                files.record(job_id)  # submitted by a run killed before it could record it
            return job_id
    return None


def submit(task: "StageTask", conf: ClusterConfig, files: JobFiles) -> str:
    """Submit ``task``'s job and record its id; returns the job id."""
    write_request(task, files)
    files.progress.unlink(missing_ok=True)  # an earlier job's progress
    cmd = sbatch_command(task, conf, files)
    with open(files.log, "a") as fh:
        fh.write(f"==== {time.strftime('%Y-%m-%dT%H:%M:%S%z')} submitting {type(task).__name__} {task.signature}\n")
    proc = _slurm(cmd)
    if proc.returncode != 0:
        raise ClusterError(f"sbatch failed for {type(task).__name__}: {proc.stderr.strip()}\n  {shlex.join(cmd)}")
    job_id = proc.stdout.strip().split(";")[0]
    files.record(job_id)
    logger.info("%s: submitted Slurm job %s (log %s)", type(task).__name__, job_id, files.log)
    return job_id


class _Relay:
    """Forwards the job's progress file and the job's state to the Luigi scheduler (when one is attached)."""

    def __init__(self, task: "StageTask", files: JobFiles):
        self.task = task
        self.files = files
        self.seen = 0.0

    def _send(self, percent: Optional[int], message: str) -> None:
        setter_p, setter_m = self.task.set_progress_percentage, self.task.set_status_message
        if percent is not None and callable(setter_p):
            setter_p(percent)
        if callable(setter_m):
            setter_m(message)

    def state(self, job_id: str, state: str) -> None:
        self._send(None, f"Slurm job {job_id}: {state}")

    def progress(self, job_id: str) -> None:
        try:
            mtime = self.files.progress.stat().st_mtime
            if mtime == self.seen:
                return
            data = json.loads(self.files.progress.read_text())
        except (OSError, ValueError):
            return
        self.seen = mtime
        self._send(int(data.get("percent", 0)), f"Slurm job {job_id}: {data.get('message', '')}")


def wait(job_id: str, task: "StageTask", conf: ClusterConfig, files: JobFiles) -> str:
    """Block until job ``job_id`` has ended; returns its final state ('GONE' when the controller forgot it)."""
    relay = _Relay(task, files)
    last, failures = None, 0
    while True:
        try:
            info = job_state(job_id)
            failures = 0
        except ClusterError:
            failures += 1
            if failures >= MAX_QUERY_FAILURES:
                raise
            info = ("UNKNOWN", "")
        state = info[0] if info is not None else "GONE"
        if state != last:
            logger.info("%s: Slurm job %s %s", type(task).__name__, job_id, state)
            relay.state(job_id, state)
            last = state
        relay.progress(job_id)
        if info is None or (state not in ACTIVE_STATES and state != "UNKNOWN"):
            return state
        time.sleep(conf.poll_seconds)


def run_on_cluster(task: "StageTask") -> str:
    """Compute ``task`` as a Slurm job (or wait for its job already in the queue); returns the job id.

    Raises:
        ClusterError: the submission failed, or the job ended without completing the stage; the message ends with
            the last lines of the job log.
    """
    conf = cluster_config(task.cfg)
    files = JobFiles(task.folder.root)
    files.root.parent.mkdir(parents=True, exist_ok=True)
    name = job_name(task)
    job_id = live_job(files, name)
    if job_id is not None:
        logger.info("%s: waiting for Slurm job %s submitted by an earlier run", type(task).__name__, job_id)
    else:
        job_id = submit(task, conf, files)
    state = wait(job_id, task, conf, files)
    if not task.folder.is_complete():
        raise ClusterError(
            f"{type(task).__name__} ({task.signature}): Slurm job {job_id} ended {state} without completing the "
            f"stage; last lines of {files.log}:\n{files.log_tail()}"
        )
    return job_id
