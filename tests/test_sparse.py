"""SparsePoints on tiny synthetic prepared scenes: points on the true surface, consistent with the known cameras."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
import trimesh

from stages.common import InputError
from stages.scene.demo import look_at
from stages.scene.model import Scene, View
from stages.sparse import SparseConfig, epipolar_matches, fundamental_matrix, load_observations, load_points
from stages.sparse import run_sparse_points
from tests.textured_scenes import box_mesh, make_scene


@pytest.fixture(scope="module")
def textured_run(tmp_path_factory) -> tuple[Scene, Path, object]:
    root = tmp_path_factory.mktemp("scene")
    scene = make_scene(root, box_mesh())
    out = tmp_path_factory.mktemp("sparse")
    return scene, out, run_sparse_points(root, SparseConfig(), out)


def test_points_lie_on_the_true_surface(textured_run):
    scene, out, result = textured_run
    xyz, rgb = load_points(out / "points3D.ply")
    assert result.status == "ok"
    assert result.num_points == len(xyz) >= 50
    dist = np.abs(trimesh.proximity.signed_distance(box_mesh(), xyz))
    assert np.median(dist) < 0.01  # object size ~1.4
    assert np.quantile(dist, 0.9) < 0.05
    assert rgb.shape == (len(xyz), 3) and rgb.std() > 10  # coloured by the texture, not constant


def test_model_keeps_known_cameras(textured_run):
    scene, out, result = textured_run
    rec = pycolmap.Reconstruction(out / "colmap")
    assert rec.num_reg_images() == len(scene.train_views)
    assert rec.num_points3D() == result.num_points
    by_name = {v.image.name: v for v in scene.train_views}
    for image in rec.images.values():
        view = by_name[Path(image.name).name]
        np.testing.assert_allclose(image.cam_from_world().matrix(), view.w2c[:3, :4], atol=1e-9)
        np.testing.assert_allclose(rec.cameras[image.camera_id].calibration_matrix(), view.K, atol=1e-9)
    # Every observation reprojects close to its keypoint through our own (OpenCV, +0.5 centre) projection.
    errors = []
    for image in rec.images.values():
        view = by_name[Path(image.name).name]
        obs = [p for p in image.points2D if p.has_point3D()]
        uv, z = view.project(np.array([rec.points3D[p.point3D_id].xyz for p in obs]))
        assert (z > 0).all()
        errors.append(np.linalg.norm(uv - np.array([p.xy for p in obs]), axis=1))
    errors = np.concatenate(errors)
    assert np.median(errors) < 1.0 and errors.max() <= SparseConfig().max_reproj_error + 1e-6
    assert result.mean_track_length >= 2 and (out / "database.db").is_file()


def test_exhaustive_matcher(tmp_path, textured_run):
    scene, _, _ = textured_run
    out = tmp_path / "out"
    out.mkdir()
    result = run_sparse_points(scene.root, SparseConfig(matcher="exhaustive"), out)
    xyz, _ = load_points(out / "points3D.ply")
    assert result.status == "ok" and len(xyz) >= 50
    assert np.median(np.abs(trimesh.proximity.signed_distance(box_mesh(), xyz))) < 0.01


def two_views() -> tuple[View, View]:
    K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    a = View("a", K, look_at(np.array([3.0, 0.0, 0.5]), np.zeros(3)), 128, 96, Path("a.png"))
    b = View("b", K, look_at(np.array([2.8, 1.0, 0.8]), np.zeros(3)), 128, 96, Path("b.png"))
    return a, b


def test_fundamental_matrix_of_known_cameras():
    a, b = two_views()
    points = np.random.default_rng(0).uniform(-0.5, 0.5, size=(50, 3))
    (ua, _), (ub, _) = a.project(points), b.project(points)
    F = fundamental_matrix(a, b)
    ha, hb = np.c_[ua, np.ones(50)], np.c_[ub, np.ones(50)]
    lines = ha @ F.T
    residual = np.abs(np.sum(hb * lines, 1)) / np.linalg.norm(lines[:, :2], axis=1)  # pixels
    assert residual.max() < 1e-9


def test_epipolar_matches_recover_planted_matches():
    a, b = two_views()
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.5, 0.5, size=(40, 3))
    (ua, _), (ub, _) = a.project(points), b.project(points)
    desc = rng.normal(size=(40, 128))
    desc_b = desc + 0.05 * rng.normal(size=desc.shape)
    # A distractor off every epipolar line: the exact descriptor of point 0, placed far from its line.
    ub_all = np.concatenate([ub, ub[:1] + np.array([[0.0, 30.0]])])
    desc_b = np.concatenate([desc_b, desc[:1]])
    perm = rng.permutation(len(ub_all))  # shuffle b so the indices carry no information
    t = lambda x: torch.tensor(x, dtype=torch.float32)  # noqa: E731
    unit = lambda x: torch.nn.functional.normalize(t(x), dim=1)  # noqa: E731
    m = epipolar_matches(t(ua), unit(desc), t(ub_all[perm]), unit(desc_b[perm]), t(fundamental_matrix(a, b)),
                         SparseConfig(max_epipolar_error=2.0)).numpy()
    assert len(m) >= 35  # a few may be ambiguous when two points share an epipolar band
    np.testing.assert_array_equal(perm[m[:, 1]], m[:, 0])  # every match is the planted one, never the distractor
    assert 0 in m[:, 0]  # ... although the distractor is the better descriptor match of point 0


def test_textureless_gives_empty_cloud(tmp_path):
    make_scene(tmp_path / "scene", box_mesh(), n_views=2, size=96, textured=False)
    out = tmp_path / "out"
    out.mkdir()
    result = run_sparse_points(tmp_path / "scene", SparseConfig(), out)
    assert result.num_points == 0 and result.status != "ok"
    xyz, _ = load_points(out / "points3D.ply")
    assert len(xyz) == 0
    assert "element vertex 0" in (out / "points3D.ply").read_bytes()[:300].decode("ascii", "ignore")
    assert pycolmap.Reconstruction(out / "colmap").num_reg_images() == 2


def test_missing_image_is_input_error(tmp_path):
    scene = make_scene(tmp_path / "scene", box_mesh(), n_views=2, size=64)
    scene.train_views[1].image.unlink()
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError, match="missing image"):
        run_sparse_points(tmp_path / "scene", SparseConfig(), out)


def test_observations_pair_each_point_with_the_cameras_that_saw_it(textured_run):
    scene, out, result = textured_run
    points, centres = load_observations(out / "observations.npz")
    xyz, _ = load_points(out / "points3D.ply")
    assert len(points) == len(centres) >= 2 * result.num_points  # every kept point has a track of >= 2 views
    gap = np.linalg.norm(points[:, None] - xyz[None], axis=-1)  # [M, N]; points3D.ply stores float32
    assert gap.min(1).max() < 1e-5 and gap.min(0).max() < 1e-5  # the same points, each observed
    cams = np.array([v.center for v in scene.train_views])
    assert np.min(np.linalg.norm(centres[:, None] - cams[None], axis=-1), axis=1).max() < 1e-5  # stored as float32
    with pytest.raises(InputError, match="missing.npz.*not an observations file"):
        load_observations(out / "missing.npz")
