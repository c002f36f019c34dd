"""A mesh's silhouette in a view as fractional pixel coverage (RenderNovelViews caps the 3DGS alpha by the visual
hull's: no training mask lets the object be where the hull is not)."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from stages.scene.model import View


def subpixel_rays(view: View, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray origins and unit directions [H s, W s, 3] (normalised world) through the centres of an s x s grid of
    sub-pixels in every pixel, s = ``supersample``."""
    s = supersample
    u, v = np.meshgrid((np.arange(view.width * s) + 0.5) / s, (np.arange(view.height * s) + 0.5) / s)
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(view.K).T @ view.c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.broadcast_to(view.c2w[:3, 3], d.shape).astype(np.float32), d.astype(np.float32)


def silhouette_coverage(scene: o3d.t.geometry.RaycastingScene, view: View, supersample: int = 4) -> np.ndarray:
    """[H, W] float32 share of each pixel's ``supersample`` x ``supersample`` sub-pixel rays that hit the mesh."""
    origins, dirs = subpixel_rays(view, supersample)
    hits = scene.cast_rays(o3d.core.Tensor(np.concatenate([origins, dirs], -1).reshape(-1, 6)))
    hit = np.isfinite(hits["t_hit"].numpy()).reshape(view.height, supersample, view.width, supersample)
    return hit.mean((1, 3)).astype(np.float32)
