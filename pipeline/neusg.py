"""NeuSG as a task: Gaussians fitted by standard 3DGS, then SDF + Gaussians optimised jointly."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.base import StageTask
from pipeline.tasks import CoarseSDF, SceneStage, TrainGaussians, anchor_upstream, joint_sdf
from stages.common import ProgressFn

# Ablation rows (label, method, cycle, extra overrides): the paper's guidance ablation and SurfaceSplat + NeuSG.
NEUSG_ROWS: list[tuple[str, str, int, str]] = [
    ("NeuSG: L_pt only", "neusg", 1, "neusg.scale_weight=0 neusg.align_weight=0"),
    ("NeuSG: L_pt + L_scale", "neusg", 1, "neusg.align_weight=0"),
    ("NeuSG: L_pt + L_scale + L_align", "neusg", 1, ""),
    ("SurfaceSplat + NeuSG constraints", "surfacesplat", 1, "cycle.neusg_constraints=true"),
]


class NeuSG(SceneStage):
    """Joint SDF + Gaussian optimisation with point, scale and normal-alignment losses -> mesh.ply, gaussians.ply."""

    sections = ("neusg", "fine_sdf", "mesh")
    gpu = True

    def upstream(self) -> dict[str, StageTask]:
        # Standard 3DGS from COLMAP points (NeuSG does not use SurfaceSplat's mesh); the SDF starts from the coarse
        # stage and gets the fine stage's budget, exactly as the SDF-only baseline.
        return {
            **super().upstream(),
            "init": self.clone(CoarseSDF),
            "gaussians": self.variant(TrainGaussians, "sample_points.init=colmap"),
            **anchor_upstream(self, "fine_sdf"),
        }

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        return joint_sdf(self, self.inp("init"), self.inp("gaussians"), out_dir, progress, extra=[])
