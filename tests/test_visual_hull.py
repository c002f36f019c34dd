"""VisualHull: sub-pixel silhouette distances, carving of an analytic sphere, the hull initialisation of CoarseSDF."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import trimesh

from stages.common import InputError
from stages.scene.model import Scene
from stages.sdf import CoarseSDFConfig, MeshConfig
from stages.sdf.coarse import initial_model, with_start_sharpness
from stages.sdf.grid import sample_volume
from stages.sdf.io import read_sdf_h5
from stages.sdf.synthetic import write_sphere_scene
from stages.visual_hull import VisualHullConfig, hull_sdf, run_visual_hull, silhouette_distance

CENTRE, RADIUS = np.array([0.05, -0.03, 0.02]), 0.5


def disk_coverage(size: int, centre: tuple[float, float], radius: float, supersample: int = 16) -> np.ndarray:
    """[size, size] anti-aliased coverage of a disk (pixel (i, j) spans [j, j+1] x [i, i+1])."""
    s = (np.arange(size * supersample) + 0.5) / supersample
    u, v = np.meshgrid(s, s)
    inside = (u - centre[0]) ** 2 + (v - centre[1]) ** 2 < radius**2
    return inside.reshape(size, supersample, size, supersample).mean((1, 3))


def test_silhouette_distance_of_a_disk_is_sub_pixel():
    centre, radius = (32.3, 31.7), 17.4
    sd = silhouette_distance(disk_coverage(64, centre, radius))
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    truth = np.hypot(u - centre[0], v - centre[1]) - radius
    near = np.abs(truth) < 1.5
    assert np.abs(sd - truth)[near].max() < 0.3  # coverage places the edge inside the boundary pixels
    assert np.abs(sd - truth).max() < 0.7  # the distance transform of pixel centres elsewhere
    binary = silhouette_distance((disk_coverage(64, centre, radius) > 0.5).astype(np.float32))
    assert np.abs(binary - truth)[near].mean() > np.abs(sd - truth)[near].mean()  # coverage beats a binary mask
    assert np.allclose(silhouette_distance(disk_coverage(64, centre, radius), dilation=2), sd - 2)


@pytest.fixture(scope="module")
def sphere_dir(tmp_path_factory):
    return write_sphere_scene(tmp_path_factory.mktemp("sphere"), n_train=8, n_test=1, resolution=64)


def test_hull_contains_the_sphere_and_carves_close_to_it(sphere_dir):
    scene = Scene.load(sphere_dir)
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(2000, 3))
    surface = CENTRE + RADIUS * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    d = hull_sdf(scene.train_views, torch.from_numpy(surface).float())
    pixel = 2.5 / (64 * 1.1)  # one pixel at the sphere's distance
    assert d.max() < 0.75 * pixel  # the object is inside the hull (up to the binary masks' half pixel)
    far = torch.from_numpy(CENTRE + 1.5 * RADIUS * dirs[:50] / np.linalg.norm(dirs[:50], axis=1, keepdims=True))
    assert (hull_sdf(scene.train_views, far.float()) > 0).all()  # well outside: carved by some view
    assert torch.isinf(hull_sdf(scene.train_views, torch.tensor([[50.0, 0.0, 0.0]]))).item() is False


def test_run_visual_hull_writes_a_closed_mesh_near_the_sphere(sphere_dir, tmp_path):
    res = run_visual_hull(sphere_dir, VisualHullConfig(resolution=48), MeshConfig(resolution=64), tmp_path)
    vol = read_sdf_h5(tmp_path / "sdf.h5")
    assert vol.stage == "visual_hull" and list(vol.sdf.shape) == res.grid_shape
    mesh = trimesh.load(tmp_path / "mesh.ply")
    assert mesh.is_watertight and res.mesh["watertight"]
    r = np.linalg.norm(mesh.vertices - CENTRE, axis=1)
    assert r.min() > RADIUS - 0.03  # never inside the object
    assert np.median(r) < RADIUS + 0.06  # 8 views carve a sphere to a tight polyhedral hull
    assert json.dumps(dataclasses.asdict(res))  # the manifest's figures are JSON


def test_visual_hull_without_masks_is_an_empty_result(tmp_path):
    root = write_sphere_scene(tmp_path / "s", n_train=4, n_test=1, resolution=24)
    scene = Scene.load(root)
    for v in scene.views:
        v.mask = None
    scene.save()
    (tmp_path / "out").mkdir()
    res = run_visual_hull(root, VisualHullConfig(resolution=24), MeshConfig(resolution=24), tmp_path / "out")
    assert res.n_views == 0 and not any((tmp_path / "out").iterdir())


def test_coarse_sdf_starts_from_the_hull(sphere_dir, tmp_path):
    run_visual_hull(sphere_dir, VisualHullConfig(resolution=48), MeshConfig(resolution=48), tmp_path)
    scene = Scene.load(sphere_dir)
    cfg = CoarseSDFConfig(resolution=32, hull_resolution=32, net_width=16, net_depth=1, feature_channels=4)
    sphere_init, _ = initial_model(scene, dataclasses.replace(cfg, init="sphere"), torch.device("cpu"),
                                   tmp_path / "sdf.h5")  # fmt: skip
    hull_init, _ = initial_model(scene, dataclasses.replace(cfg, init="visual_hull"), torch.device("cpu"),
                                 tmp_path / "sdf.h5")  # fmt: skip
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(500, 3))
    surface = torch.from_numpy(CENTRE + RADIUS * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).float()

    def at_surface(model):
        return sample_volume(model.sdf.view(*model.geom.shape), model.geom, surface).abs().mean()

    assert at_surface(hull_init) < 0.5 * at_surface(sphere_init)  # the hull hugs the sphere more closely
    assert at_surface(hull_init) < 0.2 * hull_init.geom.voxel_size
    auto, _ = initial_model(scene, cfg, torch.device("cpu"), tmp_path / "sdf.h5")  # the default: the hull if any
    assert torch.equal(auto.sdf, hull_init.sdf)
    no_masks, _ = initial_model(scene, cfg, torch.device("cpu"), tmp_path / "missing.h5")
    assert torch.equal(no_masks.sdf, initial_model(scene, dataclasses.replace(cfg, init="sphere"),
                                                   torch.device("cpu"))[0].sdf)  # fmt: skip
    with pytest.raises(ValueError, match="VisualHull"):
        initial_model(scene, dataclasses.replace(cfg, init="visual_hull"), torch.device("cpu"))
    with pytest.raises(InputError, match="needs masks"):
        initial_model(scene, dataclasses.replace(cfg, init="visual_hull"), torch.device("cpu"), tmp_path / "x.h5")


def test_coarse_sdf_starts_from_the_ground_truth_mesh(sphere_dir, tmp_path):
    scene = Scene.load(sphere_dir)
    cfg = CoarseSDFConfig(resolution=32, hull_resolution=32, net_width=16, net_depth=1, feature_channels=4,
                          init="ground_truth")  # fmt: skip
    with pytest.raises(InputError, match="gt_mesh"):
        initial_model(scene, cfg, torch.device("cpu"))
    trimesh.creation.icosphere(subdivisions=5, radius=RADIUS).apply_translation(CENTRE).export(tmp_path / "gt.ply")
    scene.gt_mesh = tmp_path / "gt.ply"
    model, _ = initial_model(scene, cfg, torch.device("cpu"))
    pts = model.geom.points().view(-1, 3).double()
    exact = (pts - torch.from_numpy(CENTRE)).norm(dim=-1) - RADIUS  # [V]
    band = model.hull & (exact.abs() < 2 * model.geom.voxel_size)  # the near-surface band the hull keeps
    assert band.sum() > 100
    assert (model.sdf[band, 0].double() - exact[band]).abs().max() < 0.02 * RADIUS  # the icosphere's facets


def test_coarse_start_sharpness_follows_the_start(tmp_path):
    """inv_s_start = None: sharp (100) from the hull or the truth, NeuS's soft 5 from a sphere; a set value stays."""
    hull = tmp_path / "sdf.h5"
    hull.write_bytes(b"")
    cfg = CoarseSDFConfig()
    assert cfg.inv_s_start is None
    assert with_start_sharpness(cfg, hull).inv_s_start == 100.0
    assert with_start_sharpness(cfg, None).inv_s_start == 5.0  # auto without a hull: the sphere
    assert with_start_sharpness(cfg, tmp_path / "missing.h5").inv_s_start == 5.0
    assert with_start_sharpness(dataclasses.replace(cfg, init="sphere"), hull).inv_s_start == 5.0
    assert with_start_sharpness(dataclasses.replace(cfg, init="ground_truth"), None).inv_s_start == 100.0
    assert with_start_sharpness(dataclasses.replace(cfg, inv_s_start=42.0), None).inv_s_start == 42.0
