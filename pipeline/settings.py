"""Typed sections read by the Luigi layer itself (not by any stage)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class CycleConfig:
    cycles: int = 1  # number of SDF -> 3DGS -> SDF cycles (the --cycles parameter overrides it)
    neusg_constraints: bool = False  # add NeuSG's L_pt / L_scale / L_align between fine SDF and the cycle's Gaussians
