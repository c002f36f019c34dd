"""VisualHull: space carving of the training masks as a signed distance grid, then marching cubes and cleaning.

The classical floor of every mask-based reconstruction, and an SDF initialisation (``coarse_sdf.init: visual_hull``).
Each masked view contributes the signed distance of a point's projection to its silhouette boundary (pixels, sub-pixel
from the anti-aliased mask coverage), scaled to world units by depth / focal: the distance to the view's silhouette
cone. The hull's signed distance is the maximum over views (a point is inside only when inside every cone): exact
near the surface where one cone bounds it, a lower bound of the true distance elsewhere, and smooth, so marching cubes
places the surface to a fraction of a voxel instead of on voxel corners.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from stages import logger
from stages.common import InputError, ProgressFn, config_to_dict, no_progress, track
from stages.scene.model import Scene, View
from stages.sdf.config import MeshConfig
from stages.sdf.grid import GridGeometry
from stages.sdf.io import SDFVolume, write_sdf_h5
from stages.sdf.mesh import MeshResult, run_extract_mesh


@dataclass
class VisualHullConfig:
    """VisualHull: carving grid and mask handling."""

    resolution: int = 128  # carving grid resolution: cube root of the number of grid points in the scene bbox
    mask_dilation: int = 0  # pixels by which masks grow before carving (tolerance to mask / calibration errors)
    truncation: float = 0.1  # |signed distance| is clipped to this (normalised units; the far field is unused)
    chunk: int = 1 << 20  # grid points projected at once


@dataclass
class VisualHullResult:
    """Key figures of a VisualHull run."""

    grid_shape: list[int]  # carving grid points per axis
    voxel_size: float  # carving grid spacing (normalised units)
    n_views: int  # masked training views carved with
    occupied_fraction: float  # fraction of grid points inside the hull
    mesh: dict  # MeshResult of the extracted, cleaned mesh


def edge_offset(c: np.ndarray, nx: np.ndarray, ny: np.ndarray) -> np.ndarray:
    """Distance from a pixel centre, along the unit outward normal (nx, ny), to a straight edge that leaves the
    unit pixel with coverage ``c`` on its inner side (all arrays [H, W]; ``c - 0.5`` for an axis-aligned edge)."""
    a, b = np.maximum(np.abs(nx), np.abs(ny)), np.minimum(np.abs(nx), np.abs(ny))
    a = np.maximum(a, 1e-6)
    corner = b / (2 * a)  # coverage where the edge passes a pixel corner
    ab2 = 2 * a * b
    low = np.sqrt(ab2 * np.clip(c, 0, 1)) - (a + b) / 2
    high = (a + b) / 2 - np.sqrt(ab2 * np.clip(1 - c, 0, 1))
    return np.where(c < corner, low, np.where(c > 1 - corner, high, a * (c - 0.5))).astype(np.float32)


def silhouette_distance(coverage: np.ndarray, dilation: int = 0) -> np.ndarray:
    """Signed distance in pixels (negative inside) from each pixel centre to the silhouette boundary, [H, W].

    Each boundary pixel (partly covered, or, where the mask is binary, one whose 3x3 neighbourhood holds both
    classes of ``coverage > 0.5``) places a boundary point along the outward normal (the negative coverage gradient) at ``c - 0.5`` pixels from its centre: where a
    straight edge crosses a pixel of coverage ``c``. Every pixel takes the distance to the boundary point of its
    nearest boundary pixel (Euclidean distance transform; within 2 pixels, to the edge's tangent line there), signed
    by its side; for a binary mask this is the
    half-pixel boundary between pixel centres, for an anti-aliased one it is sub-pixel.

    Args:
        coverage: [H, W] float object coverage in [0, 1] (anti-aliased mask).
        dilation: pixels by which the silhouette grows (the distances shift by it).
    """
    c = coverage.astype(np.float32)
    inside = c > 0.5
    if not inside.any() or inside.all():
        far = float(np.hypot(*c.shape))
        return np.full(c.shape, -far if inside.all() else far, np.float32) - float(dilation)
    structure = np.ones((3, 3), bool)
    partial = (c > 1e-3) & (c < 1 - 1e-3)  # pixels the edge crosses (anti-aliased masks)
    binary_edge = ndimage.binary_dilation(inside, structure) & ~ndimage.binary_erosion(inside, structure, border_value=1)
    edge = partial | (binary_edge & ~ndimage.binary_dilation(partial, structure))  # binary masks: both sides
    gx, gy = cv2.Sobel(c, cv2.CV_32F, 1, 0), cv2.Sobel(c, cv2.CV_32F, 0, 1)
    norm = np.hypot(gx, gy)
    ok = norm > 1e-6
    nx, ny = np.where(ok, -gx / np.maximum(norm, 1e-6), 0), np.where(ok, -gy / np.maximum(norm, 1e-6), 0)  # outward
    yy, xx = np.mgrid[: c.shape[0], : c.shape[1]].astype(np.float32)
    t = edge_offset(c, nx, ny)
    bx, by = xx + nx * t, yy + ny * t  # boundary point of each (edge) pixel
    _, (iy, ix) = ndimage.distance_transform_edt(~edge, return_indices=True)
    dx, dy = xx - bx[iy, ix], yy - by[iy, ix]
    dist = np.hypot(dx, dy)
    tangent = np.abs(dx * nx[iy, ix] + dy * ny[iy, ix])  # to the edge's tangent line: exact near a smooth boundary
    dist = np.where(dist < 2.0, tangent, dist)
    return (np.where(inside, -dist, dist) - float(dilation)).astype(np.float32)


def hull_sdf(views: Sequence[View], points: torch.Tensor, dilation: int = 0, chunk: int = 1 << 20,
             progress: ProgressFn = no_progress) -> torch.Tensor:  # fmt: skip
    """Signed distance (normalised units, negative inside) of points [N, 3] to the visual hull of the masked views.

    Per view the silhouette distance (:func:`silhouette_distance`) is sampled bilinearly at the projection and scaled
    by depth / focal length. A point in front of the camera but outside its image reads the nearest border pixel
    plus its distance beyond the frame when that pixel is background; where the mask touches the border the object
    may continue outside the frame, so the border's (inside) value is kept. Views that a point lies behind do not
    constrain it. Points constrained by no view get +inf.
    """
    out = torch.full((len(points),), -float("inf"), dtype=torch.float32)
    constrained = torch.zeros(len(points), dtype=torch.bool)
    masked = [v for v in views if v.mask is not None]
    for v in track(masked, len(masked), "visual hull", progress):
        sd = torch.from_numpy(silhouette_distance(v.load_coverage(), dilation))
        h, w = sd.shape
        rot = torch.as_tensor(v.c2w[:3, :3], dtype=torch.float64)
        centre = torch.as_tensor(v.c2w[:3, 3], dtype=torch.float64)
        K = torch.as_tensor(v.K, dtype=torch.float64)
        focal = float(np.sqrt(v.K[0, 0] * v.K[1, 1]))
        for start in range(0, len(points), chunk):
            p = points[start:start + chunk].double()
            cam = (p - centre) @ rot  # world -> camera (OpenCV): R^T (p - c)
            z = cam[:, 2]
            front = z > 1e-6
            uv = (cam @ K.T)[:, :2] / z.clamp(min=1e-6)[:, None]
            px = uv - 0.5  # pixel centres at integer coordinates
            clamped = torch.stack([px[:, 0].clamp(0, w - 1), px[:, 1].clamp(0, h - 1)], -1)
            beyond = (px - clamped).norm(dim=-1)
            grid = torch.stack([clamped[:, 0] / max(w - 1, 1), clamped[:, 1] / max(h - 1, 1)], -1) * 2 - 1
            val = F.grid_sample(sd[None, None], grid.float().view(1, -1, 1, 2), align_corners=True).view(-1).double()
            val = torch.where(val > 0, val + beyond, val)
            dist = (val * z / focal).float()
            sl = slice(start, start + len(p))
            out[sl] = torch.where(front, torch.maximum(out[sl], dist), out[sl])
            constrained[sl] |= front
    return torch.where(constrained, out, torch.full_like(out, float("inf")))


def run_visual_hull(
    scene_dir: Path, cfg: VisualHullConfig, mesh_cfg: MeshConfig, out_dir: Path, progress: ProgressFn = no_progress
) -> VisualHullResult:
    """Carve the training masks of a prepared scene into ``sdf.h5`` and extract ``mesh_raw.ply`` / ``mesh.ply``.

    Args:
        scene_dir: prepared scene folder (``scene.json``); training views without a mask do not carve.
        cfg: carving settings.
        mesh_cfg: marching-cubes resolution and cleaning (as ExtractMesh).
        out_dir: existing folder for the artifacts (normalised scene coordinates).
        progress: progress callback.

    Without any masked training view nothing is written and the result has ``n_views == 0``.

    Raises:
        InputError: when nothing survives the carving.
    """
    out_dir = Path(out_dir)
    scene = Scene.load(scene_dir)
    views = [v for v in scene.train_views if v.mask is not None]
    if not views:  # a valid, empty result: the report and the ablation show the row as not applicable
        logger.warning("visual hull: no training view has a mask; nothing to carve (no sdf.h5, no mesh)")
        return VisualHullResult([], 0.0, 0, 0.0, {})
    if len(views) < len(scene.train_views):
        logger.warning("visual hull: %d of %d training views have no mask and do not carve",
                       len(scene.train_views) - len(views), len(scene.train_views))  # fmt: skip
    geom = GridGeometry.from_bbox(scene.bbox, cfg.resolution)
    pts = geom.points().view(-1, 3)
    sdf = hull_sdf(views, pts, cfg.mask_dilation, cfg.chunk, lambda f, m: progress(0.8 * f, m))
    sdf = sdf.clamp(-cfg.truncation, cfg.truncation).view(geom.shape)
    inside = sdf < 0
    if not inside.any():
        raise InputError(Path(scene_dir) / "scene.json", "visual hull is empty: no grid point is inside all masks")
    vol = SDFVolume(geom=geom, sdf=sdf.numpy(), hull=np.ones(geom.shape, dtype=bool))
    write_sdf_h5(out_dir / "sdf.h5", vol, "visual_hull", config_to_dict(cfg))
    mesh: MeshResult = run_extract_mesh(out_dir / "sdf.h5", mesh_cfg, out_dir, lambda f, m: progress(0.8 + 0.2 * f, m))
    frac = float(inside.float().mean())
    logger.info("visual hull: %d views, grid %s, %.1f%% occupied", len(views), geom.shape, 100 * frac)
    return VisualHullResult(list(geom.shape), geom.voxel_size, len(views), frac, asdict(mesh))
