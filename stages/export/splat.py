"""The compact ``.splat`` format of web splat viewers (antimatter15/splat and the viewers that read it).

No header; 32 bytes per Gaussian, little endian, most important first (exp(sum of log scales) * opacity,
descending, as antimatter15's ``convert.py`` sorts)::

    position  3 x float32   x y z
    scale     3 x float32   exp(log_scale), linear standard deviations
    color     4 x uint8     RGB of the SH DC term (0.5 + C0 f_dc) and the opacity sigmoid(logit), times 255, clipped
    rotation  4 x uint8     unit quaternion w x y z, q * 128 + 128, clipped

Only the DC colour is kept: the format has no view-dependent terms.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stages.gaussians.model import GaussianModel
from stages.gaussians.sh import SH2RGB

SPLAT_DTYPE = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("color", "u1", 4), ("rotation", "u1", 4)])


def splat_records(model: GaussianModel) -> np.ndarray:
    """[N] structured array of ``SPLAT_DTYPE`` rows, sorted by importance."""
    with torch.no_grad():
        means = model.means.cpu().double().numpy()
        log_scales = model.params["log_scales"].cpu().double().numpy()
        opacity = model.opacities.cpu().double().numpy()
        rgb = SH2RGB(model.params["sh0"][:, 0]).cpu().double().numpy()
        quats = model.quats.cpu().double().numpy()
    order = np.argsort(-np.exp(log_scales.sum(1)) * opacity, kind="stable")
    out = np.empty(len(model), SPLAT_DTYPE)
    out["position"] = means[order]
    out["scale"] = np.exp(log_scales[order])
    out["color"] = (np.concatenate([rgb, opacity[:, None]], 1)[order] * 255).clip(0, 255).astype(np.uint8)
    out["rotation"] = (quats[order] * 128 + 128).clip(0, 255).astype(np.uint8)
    return out


def write_splat(path: Path, model: GaussianModel) -> Path:
    """Write ``model`` (world frame) as a ``.splat`` file. Returns ``path``."""
    path = Path(path)
    path.write_bytes(splat_records(model).tobytes())
    return path
