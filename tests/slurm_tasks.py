"""Tiny stage tasks for the cluster and parallelism tests (imported by name on the Slurm compute node).

TinySource -> TinyPower(power=2), TinyPower(power=3) -> TinyTotal. They write real files, read the ``demo`` config
section (so the signature covers config), log every compute call in ``starts.txt`` and every finished one (job id,
start, end) in ``runs.txt``, checkpoint one step per value (``delay`` seconds each: the slow mode) and raise on
request (``fail``: the failure mode).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import luigi

from pipeline.base import StageTask
from stages.common import ProgressFn

FAILURE_MARKER = "TinyPower: deliberate failure"


def _write_json(path: Path, value: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(value))
    os.replace(tmp, path)


class TinySource(StageTask):
    """Eight small integers from the demo section's seed/resolution and the scene name -> values.json."""

    sections = ("demo",)

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        demo = self.typed("demo")
        offset = sum(map(ord, self.scene_name))
        values = [(demo.seed * 31 + i * demo.resolution + offset) % 97 for i in range(8)]
        _write_json(out_dir / "values.json", values)
        progress(1.0, "values written")
        return {"n": len(values)}


class TinyPower(StageTask):
    """values ** power -> result.json, one checkpointed step per value (step<i>.json)."""

    power = luigi.IntParameter(default=2, description="exponent")
    delay = luigi.FloatParameter(default=0.0, description="seconds per step (slow mode; not part of the signature)")
    fail = luigi.BoolParameter(default=False, description="raise at the first step (failure mode)")

    def upstream(self) -> dict[str, StageTask]:
        return {"source": self.clone(TinySource)}

    def extra_signature(self) -> dict[str, Any]:
        return {"power": self.power, "fail": self.fail}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        values = json.loads((self.inp("source") / "values.json").read_text())
        start = time.time()
        with open(out_dir / "starts.txt", "a") as fh:  # one line per compute call, also for interrupted ones
            fh.write(f"{os.environ.get('SLURM_JOB_ID', 'local')}\n")
        for i, v in enumerate(values):
            step = out_dir / f"step{i}.json"
            if step.exists():  # checkpoint of an earlier, interrupted job
                continue
            time.sleep(self.delay)
            if self.fail:
                raise RuntimeError(f"{FAILURE_MARKER} at step {i}")
            _write_json(step, v**self.power)
            progress((i + 1) / len(values), f"step {i + 1}/{len(values)}")
        result = [json.loads((out_dir / f"step{i}.json").read_text()) for i in range(len(values))]
        _write_json(out_dir / "result.json", result)
        with open(out_dir / "runs.txt", "a") as fh:
            fh.write(f"{os.environ.get('SLURM_JOB_ID', 'local')} {start:.3f} {time.time():.3f}\n")
        return {"sum": sum(result)}


class TinyGpuPower(TinyPower):
    """TinyPower marked as a GPU stage (Luigi 'gpu' resource locally, --gpus on Slurm); touches no GPU."""

    gpu = True


class TinyBatchPower(TinyPower):
    """TinyPower that takes about two seconds (for the batch test, which passes no task parameters)."""

    delay = luigi.FloatParameter(default=0.25, description="seconds per step")


class TinyTotal(StageTask):
    """Sum of squares and cubes -> total.json (two independent upstream branches)."""

    delay = luigi.FloatParameter(default=0.0, description="seconds per step of the branches")

    def upstream(self) -> dict[str, StageTask]:
        return {"square": self.clone(TinyPower, power=2), "cube": self.clone(TinyPower, power=3)}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        total = sum(sum(json.loads((self.inp(k) / "result.json").read_text())) for k in ("square", "cube"))
        _write_json(out_dir / "total.json", total)
        return {"total": total}


def runs(folder: Path) -> list[tuple[str, float, float]]:
    """(job id, start, end) of every compute call recorded in a TinyPower folder."""
    lines = (Path(folder) / "runs.txt").read_text().split("\n")
    return [(a, float(b), float(c)) for a, b, c in (ln.split() for ln in lines if ln.strip())]
