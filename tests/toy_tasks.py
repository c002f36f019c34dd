"""Test-only stage tasks with real file outputs (no torch): exercise caching, resuming and failure handling."""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from pipeline.base import StageTask
from pipeline.workflows import _Published
from stages.common import InputError, ProgressFn


def _record(task: StageTask) -> None:
    with open(Path(task.workdir) / "runs.log", "a") as fh:
        fh.write(type(task).__name__ + "\n")


class ToyPoints(StageTask):
    """Reads `sparse`; resumable: counts to N through a checkpoint file, sleeping TOY_SLEEP s per step."""

    sections = ("sparse",)

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        _record(self)
        ckpt = out_dir / "step.txt"
        start = int(ckpt.read_text()) if ckpt.exists() else 0
        for step in range(start, 5):
            time.sleep(float(os.environ.get("TOY_SLEEP", "0")))
            ckpt.write_text(str(step + 1))
            progress((step + 1) / 5, f"step {step + 1}")
        (out_dir / "points.txt").write_text(f"{self.cfg['sparse']['max_num_features']} resumed_from={start}")
        return {"resumed_from": start}


class ToyMesh(StageTask):
    """Reads `scene`; depends on ToyPoints."""

    sections = ("scene",)

    def upstream(self) -> dict[str, StageTask]:
        return {"points": self.clone(ToyPoints)}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        _record(self)
        text = (self.inp("points") / "points.txt").read_text()
        if os.environ.get("TOY_BAD_INPUT"):
            (out_dir / "half_written.txt").write_text("x")
            raise InputError(self.inp("points") / "points.txt", "toy bad input")
        (out_dir / "mesh.txt").write_text(text + "|mesh")
        return {"n": 1}


class ToyEval(StageTask):
    """Reads `cycle`; depends on ToyMesh."""

    sections = ("cycle",)

    def upstream(self) -> dict[str, StageTask]:
        return {"mesh": self.clone(ToyMesh)}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        _record(self)
        (out_dir / "metrics.txt").write_text((self.inp("mesh") / "mesh.txt").read_text() + "|eval")
        return {}


class ToyResult(_Published):
    """Publishes ToyEval's metrics and its own summary to ``result/`` (the workflows' publish step)."""

    def upstream(self) -> dict[str, StageTask]:
        return {"eval": self.clone(ToyEval)}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        _record(self)
        (out_dir / "summary.txt").write_text("summary of " + (self.inp("eval") / "metrics.txt").read_text())
        return {}

    def published_files(self) -> dict[str, Path]:
        return {"metrics.txt": self.inp("eval") / "metrics.txt", "summary.txt": self.folder.root / "summary.txt"}
