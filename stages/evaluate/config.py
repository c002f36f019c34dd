"""Evaluate settings."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class EvaluateConfig:
    """Mesh and image metrics settings (distances in the scene's source world units)."""

    n_samples: int = 1_000_000  # points sampled (area-weighted) on each surface, after cropping
    seed: int = 0  # surface sampling seed
    crop: bool = True  # cut both meshes to the object bounds (scene.bbox padded by crop_padding) before sampling
    crop_padding: float = 0.05  # padding of the crop box, relative to the bbox size on each axis
    max_dist: float = 0.0  # DTU-style outlier cap (world units): larger distances are left out of the means; 0 = off
    thresholds_rel: tuple[float, ...] = (0.005, 0.01, 0.02)  # F-score thresholds as fractions of the GT bbox diagonal
    thresholds_abs: tuple[float, ...] = ()  # extra F-score thresholds in world units (MobileBrick: 0.0025, 0.005 m)
    roughness_radius_rel: float = 0.05  # roughness: bumps narrower than ~2x this fraction of the GT bbox diagonal count
    roughness_points: int = 20000  # roughness: samples of each surface in its local means (a random subset)
    observed_views: int = 1  # observed metrics: a GT sample counts when this many training views see it (0 = off)
    lpips: bool = True  # compute LPIPS when the `lpips` package (and its weights) is available
    lpips_net: Literal["alex", "vgg", "squeeze"] = "alex"  # LPIPS backbone: alex | vgg | squeeze
