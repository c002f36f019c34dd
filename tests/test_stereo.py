"""StereoPoints on a tiny textured box: depth maps equal to the ray-cast truth, points on the surface, consistency."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from stages.common import InputError
from stages.scene.model import Scene
from stages.sparse import load_observations, load_points
from stages.stereo import StereoConfig, agreeing_views, gray, run_stereo_points, select_sources
from tests.textured_scenes import box_mesh, make_scene, true_depth

CFG = StereoConfig(depth_planes=128, plane_chunk=32)


@pytest.fixture(scope="module")
def stereo_run(tmp_path_factory) -> tuple[Scene, Path, object]:
    root = tmp_path_factory.mktemp("stereo")
    scene = make_scene(root / "scene", box_mesh(), n_views=4, size=128)
    out = root / "out"
    out.mkdir()
    return scene, out, run_stereo_points(root / "scene", CFG, out)


def test_depth_maps_match_the_ray_cast_truth(stereo_run):
    scene, out, result = stereo_run
    assert result.status == "ok" and result.num_views == 4 and result.coverage > 0.3
    for view in scene.train_views:
        depth = np.load(out / "depth" / f"{view.name}.npy")
        truth = true_depth(scene, view)
        kept = depth > 0
        assert np.isfinite(truth[kept]).all() and kept.sum() > 0.3 * np.isfinite(truth).sum()  # on the box only
        rel = np.abs(depth[kept] - truth[kept]) / truth[kept]
        # fronto-parallel windows: the top face, seen at 20 degrees, holds most of the misses
        assert np.median(rel) < 0.01 and np.mean(rel < 0.02) > 0.7, view.name


def test_points_lie_on_the_surface_and_carry_their_observations(stereo_run):
    scene, out, result = stereo_run
    xyz, rgb = load_points(out / "points3D.ply")
    assert len(xyz) == result.num_points > 1000 and rgb.shape == xyz.shape
    _, dist, _ = trimesh.proximity.closest_point(trimesh.load(scene.gt_mesh), xyz)
    assert np.median(dist) < 0.01 and np.mean(dist < 0.05) > 0.85
    points, centres = load_observations(out / "observations.npz")
    assert len(points) == result.num_observations >= 2 * len(xyz)  # the reference and >= 1 agreeing view each
    cams = np.array([v.center for v in scene.train_views])
    assert np.min(np.linalg.norm(centres[:, None] - cams[None], axis=-1), axis=1).max() < 1e-5
    assert cKDTree(xyz).query(points)[0].max() < 1e-5  # every observation is of a kept point (stored as float32)


def test_a_wrong_depth_map_finds_no_agreeing_view(stereo_run):
    scene, out, _ = stereo_run
    views = scene.train_views
    depths = [torch.as_tensor(np.load(out / "depth" / f"{v.name}.npy")) for v in views]
    good = agreeing_views(views, depths, 1, CFG)
    assert not good[1].any() and good.any(0)[depths[1].reshape(-1) > 0].float().mean() > 0.9
    depths[1] = depths[1] * 1.05  # 5 % too far: beyond max_depth_error
    assert agreeing_views(views, depths, 1, CFG).any(0).float().mean() < 0.01


def test_sources_are_the_closest_viewing_directions(stereo_run):
    scene, _, _ = stereo_run
    views = scene.train_views  # an arc from -40 to 40 degrees of azimuth
    two = StereoConfig(sources=2)
    assert select_sources(views, 0, two) == [1, 2] and sorted(select_sources(views, 1, two)) == [0, 2]
    assert select_sources(views, 0, CFG) == [1, 2, 3]  # all the others, nearest first
    assert select_sources(views, 0, StereoConfig(max_source_angle=10.0)) == []


def test_textureless_scene_gives_an_empty_cloud(tmp_path):
    make_scene(tmp_path / "scene", box_mesh(), n_views=3, size=64, textured=False)
    out = tmp_path / "out"
    out.mkdir()
    result = run_stereo_points(tmp_path / "scene", CFG, out)
    assert result.num_points == 0 and "no depth" in result.status
    xyz, _ = load_points(out / "points3D.ply")
    points, _ = load_observations(out / "observations.npz")
    assert len(xyz) == len(points) == 0


def test_bad_input(tmp_path):
    scene = make_scene(tmp_path / "scene", box_mesh(), n_views=2, size=32)
    scene.views = scene.views[:1]
    scene.save()
    with pytest.raises(InputError, match="scene.json.*at least 2 training views"):
        run_stereo_points(tmp_path / "scene", CFG, tmp_path)
    with pytest.raises(ValueError, match="odd number"):
        run_stereo_points(tmp_path / "scene", StereoConfig(window=6), tmp_path)


def test_tilted_planes_match_the_oblique_top_face_better(stereo_run):
    from stages.stereo import plane_sweep

    scene, _, _ = stereo_run
    views = scene.train_views
    images = [gray(v.load_rgb(), torch.device("cpu")) for v in views]
    truth = true_depth(scene, views[1])
    top = torch.as_tensor(views[1].load_mask())  # the box; the top face is what fronto-parallel windows miss

    def share_within(cfg: StereoConfig) -> float:
        depth, score = plane_sweep(views, 1, select_sources(views, 1, cfg), images, scene.bbox, cfg)
        kept = (score >= cfg.min_ncc) & top
        with np.errstate(invalid="ignore"):  # inf - inf where the ray misses the box (outside `top`)
            rel = np.abs(depth.numpy() - truth) / truth
        return float(np.mean(rel[kept.numpy()] < 0.02))

    wta = dataclasses.replace(CFG, sources=2, best_sources=0, smooth_large=0.0)  # each pixel's own best plane
    fronto = share_within(dataclasses.replace(wta, slants=0))
    tilted = share_within(wta)
    assert tilted > fronto + 0.05 and tilted > 0.8, (fronto, tilted)


def scanline_reference(cost: np.ndarray, small: float, large: float) -> np.ndarray:
    """Semi-global recursion of one scanline [N, D] written out pixel by pixel and label by label."""
    out = np.empty_like(cost)
    out[0] = cost[0]
    for i in range(1, len(cost)):
        prev, low = out[i - 1], out[i - 1].min()
        for d in range(cost.shape[1]):
            step = min(prev[d - 1] if d > 0 else np.inf, prev[d + 1] if d + 1 < cost.shape[1] else np.inf)
            out[i, d] = cost[i, d] + min(prev[d], step + small, low + large) - low
    return out


def test_scanline_matches_the_written_out_recursion():
    from stages.stereo import scanline

    cost = np.random.default_rng(0).random((9, 6, 3))  # [N, D, M]: 3 independent scanlines
    got = scanline(torch.as_tensor(cost), 0.1, 0.4).numpy()
    for m in range(3):
        np.testing.assert_allclose(got[:, :, m], scanline_reference(cost[:, :, m], 0.1, 0.4), rtol=1e-12)
    assert np.allclose(scanline(torch.as_tensor(cost), 0.0, 0.0).numpy(), cost)  # no penalty: nothing aggregated


def test_semi_global_recovers_a_plane_under_ambiguous_costs():
    from stages.stereo import semi_global

    rng = np.random.default_rng(1)
    cost = rng.random((32, 40, 40)) * 0.2 + 0.5  # [D, H, W]
    cost[12] -= 0.1  # the true plane is better on average...
    decoys = rng.random((40, 40)) < 0.4  # ...but a repeated pattern makes a far plane win, narrowly, at 40 % of
    cost[25][decoys] = cost[12][decoys] - 0.05  # the pixels
    wta = cost.argmin(0)
    sgm = semi_global(torch.as_tensor(cost), 0.05, 0.5).argmin(0).numpy()
    assert np.mean(wta == 12) < 0.4 and np.mean(sgm == 12) > 0.9


def test_best_sources_keeps_the_depth_where_one_source_is_occluded(stereo_run):
    from stages.stereo import plane_sweep

    scene, _, _ = stereo_run
    views = scene.train_views
    images = [gray(v.load_rgb(), torch.device("cpu")) for v in views]
    truth = true_depth(scene, views[1])
    box = torch.as_tensor(views[1].load_mask())
    images[0] = images[0].flip(-1)  # source 0 now shows nothing that matches: an occluder over the whole view

    def kept_and_right(cfg: StereoConfig) -> float:
        """Share of the box's pixels whose depth is within 2 % and whose NCC clears a strict 0.7."""
        depth, score = plane_sweep(views, 1, select_sources(views, 1, cfg), images, scene.bbox, cfg)
        rel = np.abs(depth.numpy() - truth) / truth
        return float(np.mean(((rel < 0.02) & (score.numpy() >= 0.7))[box.numpy()]))

    every = kept_and_right(dataclasses.replace(CFG, sources=3, best_sources=0))
    best = kept_and_right(dataclasses.replace(CFG, sources=3, best_sources=2))
    assert best > every + 0.2 and best > 0.35, (every, best)
