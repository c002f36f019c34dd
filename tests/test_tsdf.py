"""GaussianMesh: TSDF fusion recovers known surfaces from depth maps and from rendered Gaussians."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from stages.common import InputError
from stages.gaussians.model import GaussianModel
from stages.gaussians.ply import write_ply
from stages.poses import look_at
from stages.scene.model import Scene, View
from stages.sdf.config import MeshConfig
from stages.tsdf import TSDFConfig, fuse_depth_maps, run_tsdf_mesh

UP = np.array([0.0, 0.0, 1.0])
BBOX = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def ring_views(size: int, elevations=(-30.0, 30.0), n_azimuth: int = 6, offset: float = 0.0) -> list[View]:
    """Cameras at distance 3 on rings around the origin, looking at it."""
    K = np.array([[1.5 * size, 0, size / 2], [0, 1.5 * size, size / 2], [0, 0, 1]])
    views = []
    for el in np.radians(elevations):
        for az in np.radians(np.arange(n_azimuth) * 360.0 / n_azimuth + offset):
            eye = 3.0 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            views.append(View(f"{len(views):03d}", K, look_at(eye, np.zeros(3), UP), size, size, Path("unused.png")))
    return views


def raycast_depth(mesh: trimesh.Trimesh, view: View) -> np.ndarray:
    """[H, W] camera-z depth of ``mesh`` through the project's pixel centres (0 = background)."""
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    o, d = view.rays()
    t = rc.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).reshape(-1, 6)))["t_hit"].numpy()
    t = t.reshape(view.height, view.width)
    return np.where(np.isfinite(t), t * (d @ view.c2w[:3, 2]), 0.0).astype(np.float32)


def chamfer(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 20000) -> float:
    pa, pb = a.sample(n, seed=0), b.sample(n, seed=1)
    return 0.5 * (cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean())


def test_fuse_depth_maps_recovers_sphere():
    sphere = trimesh.creation.icosphere(5, radius=0.6)
    views = ring_views(64)
    depths = [raycast_depth(sphere, v) for v in views]
    colors = [np.full((64, 64, 3), 0.5, np.float32) for _ in views]
    cfg = TSDFConfig(resolution=116)
    voxel = 2.0 / cfg.resolution  # 0.0172: the cube's side over the resolution
    mesh = fuse_depth_maps(depths, colors, views, cfg, BBOX)
    radius_error = np.abs(np.linalg.norm(mesh.vertices, axis=1) - 0.6)
    assert radius_error.mean() < 0.25 * voxel and radius_error.max() < 1.5 * voxel
    assert chamfer(mesh, sphere) < 0.6 * voxel
    assert np.allclose(mesh.visual.vertex_colors[:, :3], 128, atol=2)  # fused colour
    assert cKDTree(mesh.vertices).query(sphere.sample(5000, seed=2))[0].max() < 3 * voxel  # no holes


def test_fuse_depth_maps_crop_and_invalid_pixels():
    sphere = trimesh.creation.icosphere(4, radius=0.6)
    views = ring_views(48)
    depths = [raycast_depth(sphere, v) for v in views]
    colors = [np.ones((48, 48, 3), np.float32) for _ in views]
    box = np.array([[-1.0, -1.0, 0.0], [1.0, 1.0, 1.0]])  # upper half only
    mesh = fuse_depth_maps(depths, colors, views, TSDFConfig(resolution=53), box)  # voxel 0.03
    assert len(mesh.faces) and mesh.vertices[:, 2].min() >= 0.0 and mesh.vertices[:, 2].max() > 0.55
    empty = fuse_depth_maps([np.zeros_like(d) for d in depths], colors, views, TSDFConfig(), BBOX)
    assert len(empty.faces) == 0


def gaussian_scene(root: Path) -> Scene:
    """Prepared scene of 8 train + 4 test cameras (images unused by the TSDF stage) with a cube bbox."""
    (root / "images").mkdir(parents=True)
    views = ring_views(40, elevations=(-25.0, 35.0), n_azimuth=4) + ring_views(40, (10.0,), 4, offset=45.0)
    for i, v in enumerate(views):
        v.name, v.split, v.image = f"{i:03d}", "train" if i < 8 else "test", root / "images" / f"{i:03d}.png"
        v.image.write_bytes(b"")
    scene = Scene("toy", root, views, BBOX.copy(), background="white")
    scene.save()
    return scene


def write_gaussians(path: Path, points: np.ndarray, scale: float, opacity: float = 0.98) -> Path:
    """Opaque grey isotropic Gaussians (SH degree 0) at ``points``."""
    model = GaussianModel.from_points(points, np.full_like(points, 0.6), sh_degree=0, init_opacity=opacity)
    model.params["log_scales"].data.fill_(float(np.log(scale)))
    return write_ply(path, model)


def test_run_tsdf_mesh_on_gaussians(tmp_path):
    gaussian_scene(tmp_path / "scene")
    sphere = trimesh.creation.icosphere(4, radius=0.5)
    floater = np.random.default_rng(0).normal([0.6, 0.6, 0.6], 0.02, size=(30, 3))  # a separate blob
    points = np.concatenate([sphere.vertices, floater])
    gaussians = write_gaussians(tmp_path / "gaussians.ply", points, scale=0.012)
    out = tmp_path / "out"
    out.mkdir()
    cfg = TSDFConfig(resolution=72, backend="torch")  # voxel 0.028
    result = run_tsdf_mesh(gaussians, tmp_path / "scene", cfg, MeshConfig(clean=True), out, device=torch.device("cpu"))
    assert result.n_views == 8  # training views only, never the held-out ones
    raw = trimesh.load(out / "mesh_raw.ply", process=False)
    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert result.n_components >= 2 and len(mesh.faces) == result.n_faces < result.n_faces_raw == len(raw.faces)
    assert np.linalg.norm(raw.vertices - 0.6, axis=1).min() < 0.1  # the floater is in the raw mesh ...
    assert np.linalg.norm(mesh.vertices - 0.6, axis=1).min() > 0.15  # ... and cleaned away
    # near the sphere of centres: expected depth of blobs runs up to a pixel footprint (2.5 / 60 = 0.04) outward
    error = np.linalg.norm(mesh.vertices, axis=1) - 0.5
    assert abs(np.median(error)) < 0.035 and np.abs(error).max() < 0.1


def test_run_tsdf_mesh_interpolated_views_and_no_cleaning(tmp_path):
    gaussian_scene(tmp_path / "scene")
    sphere = trimesh.creation.icosphere(3, radius=0.5)
    gaussians = write_gaussians(tmp_path / "gaussians.ply", sphere.vertices, scale=0.04)
    out = tmp_path / "out"
    out.mkdir()
    cfg = TSDFConfig(resolution=38, n_interpolated=3, backend="torch")  # voxel 0.053
    result = run_tsdf_mesh(gaussians, tmp_path / "scene", cfg, MeshConfig(clean=False), out)
    assert result.n_views == 11 and (out / "interpolated" / "cameras.json").is_file()
    assert result.n_faces == result.n_faces_raw > 0


def test_run_tsdf_mesh_empty_raises(tmp_path):
    gaussian_scene(tmp_path / "scene")
    gaussians = write_gaussians(tmp_path / "gaussians.ply", np.zeros((5, 3)), scale=0.01, opacity=0.01)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError, match="gaussians.ply"):
        run_tsdf_mesh(gaussians, tmp_path / "scene", TSDFConfig(backend="torch"), MeshConfig(), out)
