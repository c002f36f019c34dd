"""SamplePoints: the 3DGS initialisation of SurfaceSplat.

The cleaned mesh is ray-cast into every training camera (open3d), about ``points_per_view`` valid depth pixels per view
(inside the mask, when there is one) are back-projected to 3D and coloured by their pixel; COLMAP sparse points away
from the object (outside its bbox or farther than ``background_margin`` from the mesh) are added for the background.
``init: random`` starts from ``n_random`` points uniform in the bbox instead, so that the Gaussians owe nothing to the
mesh (see the README: at 5 views their renders then correct the fine SDF where the mesh is wrong).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import open3d as o3d
import trimesh

from stages import logger
from stages.common import InputError, ProgressFn, no_progress, track
from stages.gaussians.config import SamplePointsConfig
from stages.meshfile import load_mesh, raycasting_scene
from stages.scene.model import Scene, View
from stages.sparse import load_points


@dataclass
class SamplePointsResult:
    """Key figures of SamplePoints."""

    init: str  # initialisation mode used
    n_points: int  # points in init_points.ply
    n_mesh_points: int  # points sampled from the mesh depth maps
    n_sparse_points: int  # sparse points kept (background only when a mesh is used)
    n_sparse_total: int  # sparse points read
    n_random_points: int  # random points in the bbox (init=random, or init=colmap without sparse points)
    fallback: Optional[str]  # why random points were used, else None
    n_views: int  # training views ray-cast


def mesh_depth_points(
    rc: o3d.t.geometry.RaycastingScene, view: View, n: int, use_mask: bool, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` surface points [M, 3] of the mesh seen by ``view`` and their pixel colours [M, 3] in [0, 1]."""
    origins, dirs = view.rays()  # [H, W, 3] each
    hits = rc.cast_rays(o3d.core.Tensor(np.concatenate([origins, dirs], -1).reshape(-1, 6)))
    t = hits["t_hit"].numpy()  # [H * W], inf where the ray misses
    valid = np.isfinite(t)
    mask = view.load_mask() if use_mask else None
    if mask is not None:
        if mask.shape != (view.height, view.width):
            raise InputError(view.mask, f"mask is {mask.shape[1]}x{mask.shape[0]}, expected {view.width}x{view.height}")
        valid &= mask.reshape(-1)
    idx = np.flatnonzero(valid)
    if len(idx) > n:
        idx = rng.choice(idx, size=n, replace=False)
    rgb = view.load_rgb().reshape(-1, 3)[idx]
    o, d = origins.reshape(-1, 3)[idx].astype(np.float64), dirs.reshape(-1, 3)[idx].astype(np.float64)
    return o + t[idx, None].astype(np.float64) * d, rgb.astype(np.float64)


def background_points(
    xyz: np.ndarray, bbox: np.ndarray, rc: Optional[o3d.t.geometry.RaycastingScene], margin: float
) -> np.ndarray:
    """[N] bool: sparse points outside the object bbox or farther than ``margin`` from the mesh."""
    outside = np.any((xyz < bbox[0]) | (xyz > bbox[1]), axis=1)
    if rc is None or len(xyz) == 0:
        return outside
    dist = rc.compute_distance(o3d.core.Tensor(xyz.astype(np.float32))).numpy()
    return outside | (dist > margin)


def write_point_cloud(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """Write points [N, 3] with colours [N, 3] in [0, 1] as a PLY point cloud (trimesh)."""
    rgb8 = np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8)
    colors = np.concatenate([rgb8, np.full((len(rgb), 1), 255, np.uint8)], axis=1)  # [N, 4] RGBA
    Path(path).write_bytes(trimesh.exchange.ply.export_ply(trimesh.PointCloud(xyz, colors=colors), encoding="binary"))
    return Path(path)


def run_sample_points(
    mesh: Optional[Path],
    scene_dir: Path,
    sparse_points: Optional[Path],
    cfg: SamplePointsConfig,
    out_dir: Path,
    progress: ProgressFn = no_progress,
) -> SamplePointsResult:
    """Build the Gaussian initialisation ``init_points.ply`` from mesh depth samples and/or sparse points.

    Args:
        mesh: cleaned mesh (needed when ``cfg.init`` has ``mesh``).
        scene_dir: prepared scene folder.
        sparse_points: COLMAP ``points3D.ply`` (needed when ``cfg.init`` has ``colmap``).
        cfg: sampling settings.
        out_dir: output folder.
        progress: progress callback.
    """
    scene = Scene.load(Path(scene_dir))
    views = scene.train_views
    if not views:
        raise InputError(Path(scene_dir) / "scene.json", "scene has no training views")
    use_mesh, use_sparse = "mesh" in cfg.init, "colmap" in cfg.init
    if use_mesh and mesh is None:
        raise InputError("mesh", f"init={cfg.init} needs a mesh")
    if use_sparse and sparse_points is None:
        raise InputError("sparse_points", f"init={cfg.init} needs sparse points")
    rng = np.random.default_rng(cfg.seed)

    parts_xyz, parts_rgb = [np.zeros((0, 3))], [np.zeros((0, 3))]
    rc = None
    if use_mesh:
        rc = raycasting_scene(load_mesh(mesh))
        for view in track(views, total=len(views), desc="sample mesh points", progress=progress):
            xyz, rgb = mesh_depth_points(rc, view, cfg.points_per_view, cfg.use_mask, rng)
            parts_xyz.append(xyz)
            parts_rgb.append(rgb)
        if sum(len(p) for p in parts_xyz) == 0:
            raise InputError(mesh, "mesh is not visible (inside the masks) in any training view")
    n_mesh = sum(len(p) for p in parts_xyz)

    n_sparse_total = n_sparse = 0
    if use_sparse:
        sxyz, srgb = load_points(Path(sparse_points))
        n_sparse_total = len(sxyz)
        keep = background_points(sxyz, scene.bbox, rc, cfg.background_margin) if use_mesh else np.ones(len(sxyz), bool)
        n_sparse = int(keep.sum())
        parts_xyz.append(sxyz[keep])
        parts_rgb.append(srgb[keep].astype(np.float64) / 255.0)

    n_random, fallback = 0, None
    if n_mesh + n_sparse == 0:
        if cfg.init != "random":
            fallback = f"no sparse points in {sparse_points}: {cfg.n_random} random points in the bbox"
            logger.warning("SamplePoints: %s", fallback)
        n_random = cfg.n_random
        lo, hi = scene.bbox
        parts_xyz.append(lo + rng.random((n_random, 3)) * (hi - lo))
        parts_rgb.append(np.full((n_random, 3), 0.5))

    xyz, rgb = np.concatenate(parts_xyz), np.concatenate(parts_rgb)
    write_point_cloud(Path(out_dir) / "init_points.ply", xyz, rgb)
    logger.info("SamplePoints: %d mesh + %d sparse + %d random points", n_mesh, n_sparse, n_random)
    return SamplePointsResult(
        init=cfg.init,
        n_points=len(xyz),
        n_mesh_points=n_mesh,
        n_sparse_points=n_sparse,
        n_sparse_total=n_sparse_total,
        n_random_points=n_random,
        fallback=fallback,
        n_views=len(views) if use_mesh else 0,
    )
