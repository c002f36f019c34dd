"""SamplePoints on an icosphere seen by a few cameras: points lie on the mesh and carry their pixel's colour."""
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from stages.common import InputError
from stages.gaussians.config import SamplePointsConfig
from stages.gaussians.sample import run_sample_points, write_point_cloud
from stages.poses import look_at
from stages.scene.model import Scene, View
from stages.sparse import load_points

RES = 24


def gradient_image(res: int) -> np.ndarray:
    """[H, W, 3] uint8 colours that encode the pixel: (u, v, const)."""
    u, v = np.meshgrid(np.arange(res), np.arange(res))
    return np.stack([u * 10, v * 10, np.full_like(u, 128)], -1).astype(np.uint8)


def sphere_scene(root: Path, n_views: int = 3, with_mask: bool = False) -> tuple[Scene, trimesh.Trimesh]:
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    mesh.export(root / "sphere.ply")
    K = np.array([[RES * 1.5, 0, RES / 2], [0, RES * 1.5, RES / 2], [0, 0, 1.0]])
    views = []
    for i in range(n_views):
        az = 2 * np.pi * i / n_views
        c2w = look_at(2.5 * np.array([np.cos(az), np.sin(az), 0.3]), np.zeros(3), np.array([0, 0, 1.0]))
        img = root / "images" / f"{i:03d}.png"
        cv2.imwrite(str(img), cv2.cvtColor(gradient_image(RES), cv2.COLOR_RGB2BGR))
        mask = None
        if with_mask:  # left half of the image only
            mask = root / "masks" / f"{i:03d}.png"
            m = np.zeros((RES, RES), np.uint8)
            m[:, : RES // 2] = 255
            cv2.imwrite(str(mask), m)
        views.append(View(f"{i:03d}", K, c2w, RES, RES, img, mask=mask))
    scene = Scene("sphere", root, views, np.array([[-0.55] * 3, [0.55] * 3]), background="white")
    scene.save()
    return scene, mesh


def sparse_cloud(path: Path) -> Path:
    """Two points on the sphere surface (object), two outside the bbox and one inside it but off the surface."""
    xyz = np.array([[0.5, 0, 0], [0, 0.501, 0], [2, 0, 0], [0, -3, 1], [0.35, 0.35, 0.35]])
    return write_point_cloud(path, xyz, np.full((5, 3), 0.25))


def test_mesh_points_lie_on_mesh_with_pixel_colours(tmp_path):
    scene, mesh = sphere_scene(tmp_path / "scene")
    out = tmp_path / "out"
    out.mkdir()
    cfg = SamplePointsConfig(init="mesh", points_per_view=100)
    res = run_sample_points(tmp_path / "scene" / "sphere.ply", scene.root, None, cfg, out)
    xyz, rgb = load_points(out / "init_points.ply")
    assert res.n_points == res.n_mesh_points == len(xyz) == 300
    _, dist, _ = trimesh.proximity.closest_point(mesh, xyz)
    assert dist.max() < 1e-4
    # every point projects onto a pixel centre of some view whose pixel colour it carries
    best = np.full(len(xyz), np.inf)
    for v in scene.views:
        uv, _ = v.project(xyz)
        on_centre = np.abs(uv - np.floor(uv) - 0.5).max(1) < 1e-3
        ij = np.clip(np.floor(uv).astype(int), 0, RES - 1)
        err = np.abs(gradient_image(RES)[ij[:, 1], ij[:, 0]].astype(int) - rgb.astype(int)).max(1)
        best = np.minimum(best, np.where(on_centre, err, np.inf))
    assert (best <= 1).all()


def test_mask_limits_samples_and_background_filter(tmp_path):
    scene, _ = sphere_scene(tmp_path / "scene", with_mask=True)
    out = tmp_path / "out"
    out.mkdir()
    sparse = sparse_cloud(tmp_path / "points3D.ply")
    cfg = SamplePointsConfig(init="mesh+colmap", points_per_view=10_000, background_margin=0.02)
    res = run_sample_points(tmp_path / "scene" / "sphere.ply", scene.root, sparse, cfg, out)
    xyz, _ = load_points(out / "init_points.ply")
    for v in scene.views[:1]:
        uv, _ = v.project(xyz[: res.n_mesh_points // 3])  # the first view's samples come first
        assert (uv[:, 0] < RES // 2).all()
    assert res.n_sparse_total == 5 and res.n_sparse_points == 3  # the two points on the surface are dropped
    assert len(xyz) == res.n_mesh_points + 3


def test_colmap_only_and_random_fallback(tmp_path):
    scene, _ = sphere_scene(tmp_path / "scene", n_views=1)
    out = tmp_path / "out"
    out.mkdir()
    res = run_sample_points(None, scene.root, sparse_cloud(tmp_path / "p.ply"), SamplePointsConfig(init="colmap"), out)
    assert res.n_points == 5 and res.fallback is None
    empty = tmp_path / "empty.ply"
    empty.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
        b"property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
        b"end_header\n"
    )
    out2 = tmp_path / "out2"
    out2.mkdir()
    res = run_sample_points(None, scene.root, empty, SamplePointsConfig(init="colmap", n_random=50), out2)
    xyz, _ = load_points(out2 / "init_points.ply")
    assert res.n_random_points == 50 == len(xyz) and res.fallback
    assert (xyz >= scene.bbox[0]).all() and (xyz <= scene.bbox[1]).all()
    with pytest.raises(InputError):
        run_sample_points(None, scene.root, None, SamplePointsConfig(init="mesh"), tmp_path)


def test_random_init_needs_neither_mesh_nor_sparse_points(tmp_path):
    scene, _ = sphere_scene(tmp_path / "scene", n_views=1)
    out = tmp_path / "out"
    out.mkdir()
    res = run_sample_points(None, scene.root, None, SamplePointsConfig(init="random", n_random=64), out)
    xyz, rgb = load_points(out / "init_points.ply")
    assert (res.n_points, res.n_random_points, res.n_mesh_points, res.n_sparse_points) == (64, 64, 0, 0)
    assert res.fallback is None and len(xyz) == 64
    assert (xyz >= scene.bbox[0]).all() and (xyz <= scene.bbox[1]).all()
    assert xyz.std(axis=0).min() > 0.2 * (scene.bbox[1] - scene.bbox[0]).min()  # spread over the box, not a point
