"""Simulated monocular normal priors (scene.simulated_normals): accuracy on a sphere, PrepareScene, the Ablation rows."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

import pipeline
from pipeline.workflows import MESH_INIT, NO_NORMAL_LOSS, NORMAL_ROW, SIMULATED_PRIORS
from stages.common import InputError
from stages.scene.config import DemoSceneConfig, SceneConfig
from stages.scene.model import Scene
from stages.scene.prepare import run_prepare_scene
from stages.scene.simulated_normals import simulated_normals
from stages.scene.writers import write_scene
from stages.sdf.synthetic import write_sphere_scene

CENTRE, RADIUS = np.array([0.05, -0.03, 0.02]), 0.5
DEMO = DemoSceneConfig(resolution=33, n_train=4, n_test=3, seed=2)


@pytest.fixture(scope="module")
def sphere(tmp_path_factory) -> tuple[Scene, trimesh.Trimesh, list[np.ndarray]]:
    """The analytic sphere scene, its mesh (fine icosphere) and the analytic camera-frame normals of its views."""
    scene = Scene.load(write_sphere_scene(tmp_path_factory.mktemp("sphere"), n_train=3, n_test=0, resolution=48,
                                          with_normals=True))  # fmt: skip
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    mesh.apply_translation(CENTRE)
    return scene, mesh, [v.load_normal() for v in scene.views]


def angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles in degrees between the unit vectors of a and b [..., 3]."""
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def simulate(sphere, **kw) -> list[np.ndarray]:
    scene, mesh, _ = sphere
    return simulated_normals(mesh, scene.views, SceneConfig(simulated_normals=True, **kw))


def test_exact_normals_match_the_sphere_and_background_is_zero(sphere) -> None:
    truth = sphere[2]
    for sim, ref in zip(simulate(sphere, simulated_normals_noise_deg=0.0, simulated_normals_bias_deg=0.0), truth):
        assert sim.dtype == np.float32 and sim.shape == ref.shape
        fg_sim, fg_ref = np.linalg.norm(sim, axis=-1) > 0.5, np.linalg.norm(ref, axis=-1) > 0.5
        assert (fg_sim != fg_ref).mean() < 0.02  # the icosphere's silhouette is the sphere's up to edge pixels
        assert np.all(sim[~fg_sim] == 0)
        both = fg_sim & fg_ref
        assert np.abs(np.linalg.norm(sim[fg_sim], axis=-1) - 1).max() < 1e-5
        assert angles(sim[both], ref[both]).max() < 1.5  # facet error only
        assert (sim[both][:, 2] < 0).all()  # facing the camera (OpenCV: z forward)


def test_noise_and_bias_have_the_configured_size(sphere) -> None:
    truth = sphere[2]
    fg = [np.linalg.norm(n, axis=-1) > 0.5 for n in truth]
    noisy = simulate(sphere, simulated_normals_noise_deg=5.0, simulated_normals_bias_deg=0.0)
    err = np.concatenate([angles(s[m], t[m]) for s, t, m in zip(noisy, truth, fg)])
    assert 4.5 < np.sqrt(np.mean(err**2)) < 5.5  # RMS angle = noise_deg (plus the sub-degree facet error)
    biased = simulate(sphere, simulated_normals_noise_deg=0.0, simulated_normals_bias_deg=10.0)
    for s, t, m in zip(biased, truth, fg):
        e = angles(s[m], t[m])
        assert e.max() < 10.0 + 1.5 and e.mean() > 3.0  # bounded by bias_deg, and present
    step = [error_step(s, t) for s, t in zip(biased, truth)], [error_step(s, t) for s, t in zip(noisy, truth)]
    assert max(step[0]) < 1.0 < 2.0 < min(step[1])  # the bias varies slowly across the image, the noise per pixel


def error_step(sim: np.ndarray, ref: np.ndarray) -> float:
    """Mean change in degrees of the angular error between vertically neighbouring foreground pixels."""
    e = np.where((np.linalg.norm(sim, axis=-1) > 0.5) & (np.linalg.norm(ref, axis=-1) > 0.5), angles(sim, ref), np.nan)
    d = np.abs(e[1:] - e[:-1])
    return float(d[np.isfinite(d)].mean())


def test_simulated_normals_are_deterministic_per_seed(sphere) -> None:
    a, b = simulate(sphere), simulate(sphere)
    c = simulate(sphere, simulated_normals_seed=1)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])


def test_prepare_writes_simulated_priors_for_every_view(tmp_path: Path) -> None:
    (tmp_path / "scene").mkdir()
    res = run_prepare_scene("demo", SceneConfig(simulated_normals=True), DEMO, tmp_path / "scene")
    scene = Scene.load(tmp_path / "scene")
    assert res.has_normals and len(scene.views) == 7
    for v in scene.views:
        n = v.load_normal()
        assert v.normal == tmp_path / "scene" / "normals" / f"{v.name}.npy" and n.shape == (33, 33, 3)
        fg = np.linalg.norm(n, axis=-1) > 0.5
        assert 0.05 < fg.mean() < 0.95 and np.all(n[~fg] == 0)
        assert (v.load_mask()[~fg] < 0.5).mean() > 0.95  # zero normals where the mug is not


def test_simulated_normals_without_gt_mesh_is_one_input_error(tmp_path: Path) -> None:
    (tmp_path / "demo").mkdir()
    run_prepare_scene("demo", SceneConfig(), DEMO, tmp_path / "demo")
    src = write_scene(Scene.load(tmp_path / "demo"), tmp_path / "dtu", "dtu")
    (src / "gt_mesh.ply").unlink(missing_ok=True)  # a DTU folder without its GT mesh
    (tmp_path / "out").mkdir()
    with pytest.raises(InputError, match="scene.simulated_normals needs a ground-truth mesh"):
        run_prepare_scene(src, SceneConfig(simulated_normals=True), DEMO, tmp_path / "out")
    assert not any((tmp_path / "out").iterdir())


def test_ablation_compares_no_normal_loss_with_simulated_priors(tmp_path: Path) -> None:
    """On the demo (GT mesh, no priors) the normal row uses simulated priors and the row before it no normal loss."""
    ablation = pipeline.Ablation(scene="demo", config="configs/tiny.yaml", workdir=str(tmp_path))
    rows = {label: (i, extra) for i, (label, _, _, extra) in enumerate(ablation.rows())}
    plain, with_normals = rows["3DGS init: mesh + cleaning"], rows[NORMAL_ROW]
    assert plain[1] == f"{MESH_INIT} {NO_NORMAL_LOSS}" and with_normals[1] == f"{MESH_INIT} scene.simulated_normals=true"
    up = ablation.upstream()
    assert up[f"row{plain[0]}"].signature != up[f"row{with_normals[0]}"].signature
    assert len({t.signature for t in up.values()}) == len(up)  # no two rows are the same run


@pytest.mark.parametrize("files, extra", [(("normals/a.npy", "gt_mesh.ply"), ""), (("gt_mesh.ply",), SIMULATED_PRIORS),
                                          (("images/a.png",), None)])  # fmt: skip
def test_ablation_normal_row_follows_the_source_folder(tmp_path: Path, files, extra) -> None:
    """Real priors: the default; a GT mesh only: simulated priors; neither: no normal row (known before preparing)."""
    for f in files:
        (tmp_path / "src" / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "src" / f).touch()
    rows = pipeline.Ablation(scene=str(tmp_path / "src"), config="configs/tiny.yaml", workdir=str(tmp_path)).rows()
    by_label = {label: x for label, _, _, x in rows}
    assert by_label.get(NORMAL_ROW) == (None if extra is None else f"{MESH_INIT} {extra}".strip())
    assert by_label["3DGS init: mesh + cleaning"] == (MESH_INIT if extra is None else f"{MESH_INIT} {NO_NORMAL_LOSS}")
