"""Per-pixel confidence of a 3DGS render used as a training view of the fine SDF.

A rendered view is not a photograph: near-transparent edges, surfaces the Gaussians place off the current mesh,
directions far from every training camera (where 3DGS extrapolates) and points whose colour the nearest training
photographs do not confirm (the Gaussians' surface is off the true one there, or hidden from those views) are less
trustworthy. Each term is a weight in [0, 1]; the confidence is their product (``NovelViewsConfig.confidence_*``),
FineSDF's per-ray loss weight.
"""
from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np
import open3d as o3d

from stages.gaussians.config import NovelViewsConfig
from stages.scene.model import View


def enabled(cfg: NovelViewsConfig) -> bool:
    """Whether any confidence term is switched on."""
    return cfg.confidence_alpha or cfg.confidence_depth > 0 or cfg.confidence_angle_deg > 0 or cfg.confidence_photo > 0


def alpha_certainty(alpha: np.ndarray) -> np.ndarray:
    """|2 alpha - 1| [H, W]: 1 where the render is surely object or surely background, 0 at alpha = 1/2."""
    return np.abs(2.0 * np.clip(alpha, 0.0, 1.0) - 1.0)


def mesh_depth(rc: o3d.t.geometry.RaycastingScene, view: View) -> np.ndarray:
    """[H, W] z-depth of the mesh in ``view`` (inf where the ray misses it)."""
    origins, dirs = view.rays()
    hits = rc.cast_rays(o3d.core.Tensor(np.concatenate([origins, dirs], -1).reshape(-1, 6)))
    t = hits["t_hit"].numpy().reshape(view.height, view.width)
    return t * (dirs @ view.c2w[:3, 2])  # distance along the unit ray -> z-depth


def depth_agreement(depth: np.ndarray, present: np.ndarray, mesh_z: np.ndarray, tolerance: float) -> np.ndarray:
    """exp(-(dz / tolerance)^2 / 2) [H, W] where both the render (``present``) and the mesh see a surface; 1 where
    neither does (background in both); 0 where only one of them does."""
    hit = np.isfinite(mesh_z)
    dz = np.where(present & hit, depth - np.where(hit, mesh_z, 0.0), 0.0)
    both = np.exp(-0.5 * (dz / tolerance) ** 2)
    return np.where(present & hit, both, np.where(present | hit, 0.0, 1.0))


def surface_points(view: View, depth: np.ndarray) -> np.ndarray:
    """[H, W, 3] the point at z-depth ``depth`` [H, W] on each pixel's ray (normalised coordinates)."""
    origins, dirs = view.rays()  # [H, W, 3]
    cos_z = np.maximum(dirs @ view.c2w[:3, 2], 1e-6)  # z-depth -> distance along the unit ray
    return origins + dirs * (depth / cos_z)[..., None]


def nearest_views(view: View, train: Sequence[View], centre: np.ndarray, k: int) -> list[int]:
    """Indices into ``train`` of the ``k`` views whose direction from the object centre is closest to ``view``'s."""
    def direction(v: View) -> np.ndarray:
        d = v.center - centre
        return d / max(float(np.linalg.norm(d)), 1e-9)

    cos = [float(direction(view) @ direction(t)) for t in train]
    return [int(i) for i in np.argsort(cos)[::-1][:k]]


def photo_error(rgb: np.ndarray, points: np.ndarray, present: np.ndarray, others: Sequence[View],
                images: Sequence[np.ndarray], radius: int = 0) -> np.ndarray:
    """[H, W] mean absolute RGB difference between the render ``rgb`` [H, W, 3] and the images [h, w, 3] of ``others``
    at the projections of ``points`` [H, W, 3] (bilinear), the smallest over the views that see the point inside
    their frame and over the pixel offsets up to ``radius`` around the projection (a misregistration of that many
    pixels costs nothing); inf where no view sees it or the render has no surface (``present`` false)."""
    best = np.full(present.shape, np.inf)
    flat = points.reshape(-1, 3)
    offsets = [(dx, dy) for dx in range(-radius, radius + 1) for dy in range(-radius, radius + 1)]
    for other, image in zip(others, images):
        uv, z = other.project(flat)
        uv = uv.reshape(*present.shape, 2).astype(np.float32) - 0.5  # pixel centres at +0.5 -> cv2's integer centres
        inside = (z.reshape(present.shape) > 0) & (uv[..., 0] >= 0) & (uv[..., 1] >= 0)
        inside &= (uv[..., 0] <= other.width - 1) & (uv[..., 1] <= other.height - 1)
        for dx, dy in offsets:
            seen = cv2.remap(image, uv[..., 0] + dx, uv[..., 1] + dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            best = np.where(inside, np.minimum(best, np.abs(seen - rgb).mean(-1)), best)
    return np.where(present, best, np.inf)


def nearest_view_angle(view: View, depth: np.ndarray, present: np.ndarray, train: Sequence[View],
                       centre: np.ndarray) -> np.ndarray:
    """[H, W] angle (degrees) at the rendered point between this pixel's ray and the ray from the nearest training
    camera; pixels without a rendered surface use the object centre as their point."""
    point = np.where(present[..., None], surface_points(view, depth), centre)
    to_this = view.center - point
    to_this /= np.maximum(np.linalg.norm(to_this, axis=-1, keepdims=True), 1e-9)
    best = np.full(depth.shape, -1.0)
    for t in train:
        to_train = t.center - point
        to_train /= np.maximum(np.linalg.norm(to_train, axis=-1, keepdims=True), 1e-9)
        best = np.maximum(best, (to_this * to_train).sum(-1))
    return np.degrees(np.arccos(np.clip(best, -1.0, 1.0)))


def confidence_map(
    view: View,
    rgb: np.ndarray,  # [H, W, 3] rendered colour
    alpha: np.ndarray,  # [H, W] rendered opacity
    depth: np.ndarray,  # [H, W] rendered z-depth (0 where alpha ~ 0)
    cfg: NovelViewsConfig,
    train: Sequence[View],
    centre: np.ndarray,  # [3] object centre (normalised coordinates)
    rc: Optional[o3d.t.geometry.RaycastingScene] = None,  # the cycle's mesh, needed when cfg.confidence_depth > 0
    train_images: Optional[Sequence[np.ndarray]] = None,  # [h, w, 3] images of ``train``, needed by confidence_photo
) -> np.ndarray:
    """[H, W] float32 confidence in [0, 1]: the product of the enabled terms (see the module docstring)."""
    present = alpha > cfg.alpha_threshold
    conf = np.ones(alpha.shape, np.float64)
    if cfg.confidence_alpha:
        conf *= alpha_certainty(alpha)
    if cfg.confidence_depth > 0:
        if rc is None:
            raise ValueError("confidence_depth needs the cycle's mesh")
        conf *= depth_agreement(depth, present, mesh_depth(rc, view), cfg.confidence_depth)
    if cfg.confidence_angle_deg > 0:
        theta = nearest_view_angle(view, depth, present, train, centre)
        conf *= np.exp(-0.5 * (theta / cfg.confidence_angle_deg) ** 2)
    if cfg.confidence_photo > 0:
        if train_images is None:
            raise ValueError("confidence_photo needs the training images")
        picked = nearest_views(view, train, centre, cfg.confidence_photo_views)
        err = photo_error(rgb, surface_points(view, depth), present, [train[i] for i in picked],
                          [train_images[i] for i in picked], cfg.confidence_photo_radius)  # fmt: skip
        conf *= np.where(present, np.exp(-0.5 * (err / cfg.confidence_photo) ** 2), 1.0)  # unseen (inf): 0
    return conf.astype(np.float32)
