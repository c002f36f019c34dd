"""Evaluate: mesh and image metrics with known answers, and the metrics.json of run_evaluate."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from stages.common import InputError
from stages.evaluate import EvaluateConfig, run_evaluate
from stages.evaluate.image_metrics import psnr, psnr_foreground, ssim
from stages.evaluate.mesh_metrics import mesh_metrics, point_metrics, roughness, sample_surface
from stages.evaluate.observed import view_counts
from stages.scene.model import Scene, View

SPHERE = trimesh.creation.icosphere(subdivisions=5)  # faceting error ~1e-3 of the radius


def sphere(radius: float) -> trimesh.Trimesh:
    out = SPHERE.copy()
    out.apply_scale(radius)
    return out


def test_identical_surfaces_are_perfect():
    points, face = trimesh.sample.sample_surface(SPHERE, 5000, seed=0)
    normals = SPHERE.face_normals[face]
    m = point_metrics(points, normals, points, normals, [1e-6, 0.01])
    assert m["chamfer"] == 0.0 and m["chamfer_sum"] == 0.0
    assert [e["f1"] for e in m["fscore"]] == [1.0, 1.0]
    assert m["normal_consistency"] == pytest.approx(1.0)
    # Independent samples of one mesh: distances are only the sampling spacing.
    m = mesh_metrics(SPHERE, SPHERE, 20000, (0.01,), seed=0)  # sample spacing ~0.025, threshold ~0.035
    assert m["chamfer"] < 0.02 and m["fscore"][0]["f1"] > 0.99 and m["normal_consistency"] > 0.999


@pytest.mark.parametrize("r", [0.9, 1.1])
def test_sphere_against_scaled_sphere(r):
    gap = abs(1 - r)
    m = mesh_metrics(sphere(r), SPHERE, 20000, (), thresholds_abs=(0.5 * gap, 1.5 * gap), seed=0)
    assert m["accuracy"] == pytest.approx(gap, abs=5e-3)
    assert m["completeness"] == pytest.approx(gap, abs=5e-3)
    assert m["chamfer"] == pytest.approx(gap, abs=5e-3)
    assert m["chamfer_sum"] == pytest.approx(2 * gap, abs=1e-2)
    below, above = m["fscore"]
    assert below["f1"] == 0.0 and below["precision"] == 0.0 and below["recall"] == 0.0
    assert above["f1"] == 1.0
    assert above["relative"] is None and m["gt_diagonal"] == pytest.approx(2 * np.sqrt(3), rel=0.01)
    assert m["normal_consistency"] > 0.999  # concentric spheres share their normals


def unit_sphere_samples(n: int, seed: int) -> np.ndarray:
    """[n, 3] uniform points on the unit sphere (= their normals)."""
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def radial(points: np.ndarray, wavelength: float, amplitude: float) -> np.ndarray:
    """The points moved along their normal by a 3D cosine lattice of this wavelength (RMS ~0.35 amplitude)."""
    k = 2 * np.pi / wavelength
    bump = amplitude * np.cos(k * points[:, 0]) * np.cos(k * points[:, 1]) * np.cos(k * points[:, 2])
    return points * (1 + bump)[:, None]


def test_roughness_sees_bumps_not_offsets_or_waves():
    gt = unit_sphere_samples(200000, 0)
    pred = unit_sphere_samples(100000, 1)
    a, radius, match = 0.01, 0.15, 0.05
    rough = lambda p: roughness(p, gt, gt, radius, match, 20000, 0)  # noqa: E731
    flat, share = rough(pred)
    assert flat < 0.05 * a and share > 0.95  # the same sphere: only the sample spacing along the normal
    assert rough(pred * 1.02)[0] < 0.1 * a  # a smooth surface 0.02 off is not rough (Chamfer would see it)
    bumped = radial(pred, 0.1, a)
    bumpy = rough(bumped)[0]  # bumps 2/3 of the radius across: nearly all high-pass
    lattice_rms = float(np.sqrt(np.mean((np.linalg.norm(bumped, axis=1) - 1) ** 2)))
    assert 0.7 * lattice_rms < bumpy < 1.1 * lattice_rms
    assert rough(radial(pred, 2.0, a))[0] < 0.2 * bumpy  # waves 13x the radius across: low-pass, not counted
    far, share = rough(pred * 1.1)  # further from the truth than ``match``: nothing counts
    assert far is None and share == 0.0
    assert rough(pred[:3]) == (None, 0.0)  # too few samples for local means


def test_roughness_skips_creases():
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    m = mesh_metrics(box, box, 50000, (0.01,), roughness_radius_rel=0.05)
    assert m["roughness"] < 1e-6  # faces are planes: offsets 0
    assert 0.6 < m["roughness_share"] < 0.95  # points within the radius of an edge (not smooth) do not count


def test_world_units_and_relative_thresholds():
    to_world = np.diag([250.0, 250.0, 250.0, 1.0])  # DTU-like millimetres
    to_world[:3, 3] = [10.0, -5.0, 600.0]
    m = mesh_metrics(sphere(1.1), SPHERE, 20000, (0.025, 0.075), transform=to_world, seed=0)
    assert m["chamfer"] == pytest.approx(25.0, rel=0.03)
    assert m["gt_diagonal"] == pytest.approx(500.0 * np.sqrt(3), rel=0.01)  # GT bbox: 2 * 250 mm per axis
    assert [e["threshold"] for e in m["fscore"]] == pytest.approx([0.025 * m["gt_diagonal"], 0.075 * m["gt_diagonal"]])


def test_gt_diagonal_of_a_box():
    box = trimesh.creation.box(extents=(1.0, 2.0, 2.0))
    m = mesh_metrics(box, box, 2000, (0.01,), seed=0)
    assert m["gt_diagonal"] == pytest.approx(3.0)


def test_max_dist_drops_outliers():
    far = sphere(0.1)
    far.apply_translation([5.0, 0.0, 0.0])
    pred = trimesh.util.concatenate([SPHERE, far])
    plain = mesh_metrics(pred, SPHERE, 20000, (0.01,), seed=0)
    capped = mesh_metrics(pred, SPHERE, 20000, (0.01,), max_dist=1.0, seed=0)
    assert plain["accuracy"] > 0.04 and capped["accuracy"] < 0.02  # 0.02: sampling spacing of the clean sphere
    assert capped["completeness"] == pytest.approx(plain["completeness"])


def test_crop_removes_outside_geometry():
    far = sphere(0.5)
    far.apply_translation([4.0, 0.0, 0.0])
    pred = trimesh.util.concatenate([SPHERE, far])
    bounds = np.array([[-1.2] * 3, [1.2] * 3])
    points, normals = sample_surface(pred, 10000, 0, bounds)
    assert abs(len(points) - 10000) < 300 and np.abs(points).max() <= 1.2
    m = mesh_metrics(pred, SPHERE, 20000, (0.01,), crop_bounds=bounds, seed=0)
    assert m["accuracy"] < 0.02
    half, _ = sample_surface(SPHERE, 10000, 0, np.array([[-2, -2, 0.0], [2, 2, 2]]))
    assert half[:, 2].min() >= 0 and abs(len(half) - 10000) < 300
    assert np.mean(half[:, 2]) == pytest.approx(0.5, abs=0.02)  # hemisphere centroid height r / 2: area-uniform
    assert mesh_metrics(far, SPHERE, 100, (0.01,), crop_bounds=bounds) is None


def test_psnr_of_constant_offset():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.2, 0.8, size=(32, 40, 3))
    for c in (0.01, 0.1):
        assert psnr(gt + c, gt) == pytest.approx(-20 * np.log10(c))
    assert psnr(gt, gt) == pytest.approx(100.0)  # capped, finite


def test_psnr_f_ignores_background():
    rng = np.random.default_rng(1)
    gt = rng.uniform(0, 1, size=(20, 30, 3))
    mask = np.zeros((20, 30), bool)
    mask[5:15, 10:20] = True
    pred = gt.copy()
    pred[mask] += 0.05
    pred[~mask] = rng.uniform(0, 1, size=((~mask).sum(), 3))  # background garbage
    assert psnr_foreground(pred, gt, mask) == pytest.approx(-20 * np.log10(0.05))
    assert psnr(pred, gt) < psnr_foreground(pred, gt, mask)
    # squared error summed over mask pixels / (mask pixels * 3), even for a per-channel error
    pred2 = gt.copy()
    pred2[mask, 0] += 0.3
    assert psnr_foreground(pred2, gt, mask) == pytest.approx(-10 * np.log10(0.3**2 / 3))
    assert psnr_foreground(pred, gt, np.zeros_like(mask)) is None


def test_ssim():
    rng = np.random.default_rng(2)
    gt = rng.uniform(0, 1, size=(48, 48, 3))
    assert ssim(gt, gt) == pytest.approx(1.0)
    noisy = np.clip(gt + rng.normal(0, 0.1, gt.shape), 0, 1)
    assert 0.0 < ssim(noisy, gt) < 0.99


# -- run_evaluate on a tiny prepared scene ---------------------------------------------------------------------
def write_png(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor((np.clip(rgb, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))


def tiny_scene(root: Path, n_test: int = 3) -> Scene:
    """Prepared scene: sphere GT mesh, DTU-like to_world (x200 mm), 1 train + ``n_test`` held-out views with masks."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    rng = np.random.default_rng(0)
    K = np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]])
    views = []
    for i in range(n_test + 1):
        name = f"{i:03d}"
        write_png(root / "images" / f"{name}.png", rng.uniform(0.2, 0.8, size=(32, 32, 3)))
        mask = np.zeros((32, 32), np.uint8)
        mask[8:24, 8:24] = 255
        cv2.imwrite(str(root / "masks" / f"{name}.png"), mask)
        c2w = np.eye(4)
        c2w[2, 3] = -3.0
        views.append(View(name=name, K=K, c2w=c2w, width=32, height=32, image=root / "images" / f"{name}.png",
                          mask=root / "masks" / f"{name}.png", split="train" if i == 0 else "test"))
    sphere(0.5).export(root / "gt_mesh.ply")
    to_world = np.diag([200.0, 200.0, 200.0, 1.0])
    scene = Scene(name="tiny", root=root, views=views, bbox=np.array([[-0.5] * 3, [0.5] * 3]), to_world=to_world,
                  background="white", gt_mesh=root / "gt_mesh.ply", format="test")
    scene.save()
    return scene


def test_run_evaluate_writes_metrics(tmp_path):
    scene = tiny_scene(tmp_path / "scene")
    pred_mesh = tmp_path / "pred.ply"
    sphere(0.55).export(pred_mesh)
    renders = tmp_path / "renders"
    renders.mkdir()
    for view in scene.test_views[:2]:  # the third view has no render: skipped with a warning
        rgb = view.load_rgb()
        mask = view.load_mask()
        rgb[mask] += 10 / 255  # exactly 10 grey levels on the foreground
        write_png(renders / f"{view.name}.png", rgb)
    out = tmp_path / "out"
    out.mkdir()
    cfg = EvaluateConfig(n_samples=20000, thresholds_rel=(0.01,), thresholds_abs=(5.0, 15.0))
    result = run_evaluate(tmp_path / "scene", cfg, out, mesh=pred_mesh, renders_dir=renders)
    metrics = json.loads((out / "metrics.json").read_text())
    assert result.chamfer == pytest.approx(10.0, rel=0.05)  # 0.05 normalised * 200 mm
    assert result.chamfer_sum == pytest.approx(20.0, rel=0.05)
    assert result.f1[1:] == [0.0, 1.0] and result.thresholds[1:] == [5.0, 15.0]
    assert result.psnr_f == pytest.approx(-20 * np.log10(10 / 255), abs=1e-4)
    fg = 16 * 16 / (32 * 32)
    assert result.psnr == pytest.approx(-10 * np.log10(fg * (10 / 255) ** 2), abs=1e-4)
    assert result.lpips is None and result.n_views == 2
    assert set(metrics["images"]["views"]) == {"001", "002"} and metrics["images"]["missing"] == ["003"]
    assert metrics["mesh"]["chamfer"] == result.chamfer and metrics["scale"] == pytest.approx(200.0)


def test_run_evaluate_either_part(tmp_path):
    tiny_scene(tmp_path / "scene")
    pred_mesh = tmp_path / "pred.ply"
    sphere(0.5).export(pred_mesh)
    (tmp_path / "a").mkdir()
    only_mesh = run_evaluate(tmp_path / "scene", EvaluateConfig(n_samples=20000), tmp_path / "a", mesh=pred_mesh)
    assert only_mesh.psnr is None and only_mesh.chamfer < 2.0  # mm: sample spacing ~2.5 mm on the 100 mm GT sphere
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["images"] is None
    (tmp_path / "b").mkdir()
    with pytest.raises(InputError, match="nothing to evaluate"):
        run_evaluate(tmp_path / "scene", EvaluateConfig(), tmp_path / "b")
    (tmp_path / "renders").mkdir()
    with pytest.raises(InputError, match="no render matches"):
        run_evaluate(tmp_path / "scene", EvaluateConfig(), tmp_path / "b", renders_dir=tmp_path / "renders")
    write_png(tmp_path / "renders" / "001.png", np.zeros((16, 16, 3)))
    with pytest.raises(InputError, match="render is 16x16"):
        run_evaluate(tmp_path / "scene", EvaluateConfig(), tmp_path / "b", renders_dir=tmp_path / "renders")
    trimesh.Trimesh().export(tmp_path / "empty.ply")
    with pytest.raises(InputError, match="empty mesh"):
        run_evaluate(tmp_path / "scene", EvaluateConfig(), tmp_path / "b", mesh=tmp_path / "empty.ply")


def test_a_view_sees_the_near_cap_of_a_sphere_and_nothing_behind_it(tmp_path):
    """From 3 units away a camera sees the cap of a radius-0.5 sphere nearer than z = -0.5^2 / 3 (0.417 of the
    area); a small sphere hidden behind the large one is seen by no view, and a second camera opposite adds the
    far cap."""
    view = tiny_scene(tmp_path / "scene").train_views[0]  # at z = -3, looking along +z
    big, hidden = sphere(0.5), sphere(0.1)
    hidden.apply_translation([0.0, 0.0, 1.0])
    mesh = trimesh.util.concatenate([big, hidden])
    points, _ = trimesh.sample.sample_surface(big, 20000, seed=0)
    counts = view_counts(mesh, points, [view], 1e-3)
    edge = -0.25 / 3
    assert set(np.unique(counts)) <= {0, 1} and counts.mean() == pytest.approx(0.5 + edge, abs=0.015)
    clear = np.abs(points[:, 2] - edge) > 0.02
    assert np.array_equal(counts[clear], (points[clear, 2] < edge).astype(counts.dtype))
    assert not view_counts(mesh, trimesh.sample.sample_surface(hidden, 2000, seed=1)[0], [view], 1e-3).any()
    opposite = View(name="opp", K=view.K, c2w=np.diag([-1.0, 1.0, -1.0, 1.0]) @ np.eye(4), width=32, height=32,
                    image=view.image)
    opposite.c2w[2, 3] = 3.0  # at z = +3, looking along -z
    both = view_counts(big, points, [view, opposite], 1e-3)  # (the small sphere would hide some of the far cap)
    clear &= np.abs(points[:, 2] + edge) > 0.02
    assert np.array_equal(both[clear], ((points[clear, 2] < edge) | (points[clear, 2] > -edge)).astype(both.dtype))


def test_observed_chamfer_leaves_out_what_no_training_view_sees(tmp_path):
    """The truth's near cap reconstructed and its far side missing: the Chamfer counts the missing side, the
    observed Chamfer only the cap the one training view sees."""
    tiny_scene(tmp_path / "scene")
    gt = sphere(0.5)
    cap = gt.submesh([np.flatnonzero(gt.triangles_center[:, 2] < -0.25 / 3 + 0.02)], append=True)
    cap.export(tmp_path / "cap.ply")

    def evaluate(name: str, **cfg) -> tuple:
        (tmp_path / name).mkdir()
        result = run_evaluate(tmp_path / "scene", EvaluateConfig(n_samples=20000, **cfg), tmp_path / name,
                              mesh=tmp_path / "cap.ply")
        return result, json.loads((tmp_path / name / "metrics.json").read_text())["mesh"]

    result, mesh = evaluate("one")
    assert mesh["observed_share"] == pytest.approx(0.417, abs=0.015)
    assert mesh["completeness_observed"] < 2.0 < 30.0 < mesh["completeness"]  # mm: the cap is the observed truth
    assert result.chamfer_observed == mesh["chamfer_observed"] == pytest.approx(
        0.5 * (mesh["accuracy"] + mesh["completeness_observed"]))
    assert result.chamfer_observed < 0.1 * result.chamfer
    off, mesh_off = evaluate("off", observed_views=0)
    assert off.chamfer_observed is None and "observed_share" not in mesh_off and off.chamfer == result.chamfer
    two, mesh_two = evaluate("two", observed_views=2)  # one training view: nothing is seen twice
    assert mesh_two["observed_share"] == 0.0 and two.chamfer_observed is None
