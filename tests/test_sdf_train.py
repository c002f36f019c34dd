"""Coarse / fine SDF training on a tiny analytic sphere scene: convergence, resume, extra views, errors."""
from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import trimesh

from stages.common import InputError
from stages.scene.model import Scene
from stages.sdf import CoarseSDFConfig, FineSDFConfig, MeshConfig, load_model, run_coarse_sdf, run_extract_mesh
from stages.sdf import render_sdf, run_fine_sdf
from stages.sdf.bbox import visual_hull
from stages.sdf.fine import color_net_shape, continued_config, initial_model as fine_initial_model
from stages.sdf import grid as G
from stages.sdf.grid import GridGeometry, sphere_sdf
from stages.sdf.io import SDFVolume, read_sdf_h5, write_sdf_h5
from stages.sdf.synthetic import write_sphere_scene

CENTRE, RADIUS = np.array([0.05, -0.03, 0.02]), 0.5
SMALL = dict(batch_rays=256, net_width=32, net_depth=2, viewdir_freqs=2, feature_channels=4, log_every=10)


def coarse_cfg(**kw) -> CoarseSDFConfig:
    return CoarseSDFConfig(**{**SMALL, "resolution": 32, "hull_resolution": 32, "inv_s_start": 5.0, "inv_s_end": 100.0,
                              **kw})  # fmt: skip


def read_log(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors: a single thread avoids OpenMP overhead on a busy machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    return write_sphere_scene(tmp_path_factory.mktemp("sphere"), n_train=6, n_test=2, resolution=32, with_normals=True)


def test_visual_hull_contains_the_sphere(scene_dir):
    scene = Scene.load(scene_dir)
    hull = visual_hull(scene.train_views, scene.bbox, 32, 0.05, 1, "scene.json")
    assert hull.from_masks
    assert (hull.bbox[0] < CENTRE - RADIUS).all() and (hull.bbox[1] > CENTRE + RADIUS).all()
    assert (hull.bbox[1] - hull.bbox[0] < 2 * RADIUS * 1.8).all()  # carved well inside the scene box


def test_coarse_training_converges_to_the_sphere(scene_dir, tmp_path):
    out = tmp_path / "coarse"
    out.mkdir()
    torch.manual_seed(0)
    res = run_coarse_sdf(scene_dir, coarse_cfg(iterations=250, normal_weight=0.05), out)
    log = read_log(out / "log.csv")
    assert float(log[-1]["loss"]) < 0.5 * float(log[0]["loss"])
    assert res.final_psnr > 20 and res.test_psnr is not None and res.test_psnr > 18
    assert float(log[-1]["normal"]) > 0  # the normal prior was used
    assert {p.name for p in (out / "renders" / "test").iterdir()} == {"test006.png", "test007.png"}
    assert not (out / "checkpoint.pt").exists()
    vol = read_sdf_h5(out / "sdf.h5")
    assert vol.stage == "coarse" and vol.config["iterations"] == 250 and vol.features.shape[-1] == 4

    mesh_dir = tmp_path / "mesh"
    mesh_dir.mkdir()
    m = run_extract_mesh(out / "sdf.h5", MeshConfig(resolution=48), mesh_dir)
    assert m.watertight
    r = np.linalg.norm(trimesh.load(mesh_dir / "mesh.ply").vertices - CENTRE, axis=1)
    assert abs(np.median(r) - RADIUS) < 0.08 and np.percentile(np.abs(r - RADIUS), 90) < 0.12

    model = load_model(out / "sdf.h5", out / "color.pt")
    view = Scene.load(scene_dir).test_views[0]
    img = render_sdf(model, view, np.ones(3))
    assert img["rgb"].shape == (32, 32, 3) and (img["acc"] > 0.5).sum() > 50


def test_sdf_far_outside_the_hull_never_moves(scene_dir):
    from stages.sdf.coarse import initial_model
    from stages.sdf.rays import PixelPool
    from stages.sdf.train import Trainer

    scene = Scene.load(scene_dir)
    cfg = coarse_cfg(iterations=5, render_test=False)
    model, _ = initial_model(scene, cfg, torch.device("cpu"))
    ring = F.max_pool3d(model.hull.view(1, 1, *model.geom.shape).float(), 5, 1, 2).view(-1) > 0
    outside = (~ring).nonzero().squeeze(1)  # beyond the 2-voxel ring around the hull that samples can read
    before = model.sdf.clone()

    def push_outside_down(model, it, rows, grad):  # a gradient that would grow a surface outside the hull
        return torch.cat([rows, outside]), torch.cat([grad, torch.ones(len(outside), 1)])

    pool = PixelPool(scene.train_views, [1.0] * len(scene.train_views), model.device)
    trainer = Trainer(model, pool, cfg, scene.background_rgb, sdf_gradient=push_outside_down)
    for it in range(5):
        trainer.step(it)
    assert len(outside) and torch.equal(model.sdf[outside], before[outside])
    assert not torch.equal(model.sdf[model.hull], before[model.hull])


@pytest.mark.parametrize("region", ["touched", "band"])
def test_tv_region_band_regularises_points_no_ray_reads(scene_dir, region):
    from stages.sdf.coarse import initial_model
    from stages.sdf.rays import PixelPool
    from stages.sdf.train import Trainer

    scene = Scene.load(scene_dir)
    cfg = coarse_cfg(render_test=False, tv_region=region, grad_smooth_sigma=0.0, tv_sdf_weight=1.0)
    model, _ = initial_model(scene, cfg, torch.device("cpu"))
    trainer = Trainer(model, PixelPool(scene.train_views, [1.0] * 6, model.device), cfg, scene.background_rgb)
    before = model.sdf.clone()
    trainer.step(0)
    moved = (model.sdf != before)[:, 0]
    read = torch.zeros_like(moved)
    read[trainer.gather.sdf_rows] = True  # every row a sample of this step read
    band = trainer._band_rows()
    assert len(band) and moved[read].any()
    assert moved[~read].any() == (region == "band")  # only "band" reaches points no ray read this step
    if region == "band":
        assert moved[band].float().mean() > 0.9


def test_smooth_render_renders_the_blur_of_the_raw_grid(scene_dir):
    from stages.sdf.coarse import initial_model
    from stages.sdf.rays import PixelPool
    from stages.sdf.train import Trainer

    scene = Scene.load(scene_dir)
    cfg = coarse_cfg(iterations=5, render_test=False, smooth_render=True, grad_smooth_sigma=1.0)
    model, _ = initial_model(scene, cfg, torch.device("cpu"))
    trainer = Trainer(model, PixelPool(scene.train_views, [1.0] * 6, model.device), cfg, scene.background_rgb)
    raw0 = trainer.raw_sdf.clone()
    for it in range(5):
        trainer.step(it)
    assert not torch.equal(trainer.raw_sdf, raw0)  # Adam moves the raw grid ...
    blurred = G.blur_dense(trainer.raw_sdf, model.geom, G.gaussian_kernel(1.0))
    inside = trainer.movable
    assert torch.allclose(model.sdf[inside], blurred[inside], atol=1e-6)  # ... and the model renders its blur
    assert torch.equal(model.sdf[~trainer.movable], trainer.raw_sdf[~trainer.movable])


def test_blur_dense_keeps_linear_fields_and_damps_noise():
    geom = GridGeometry((0.0, 0.0, 0.0), 0.1, (12, 10, 14))
    pts = geom.points().reshape(-1, 3)
    linear = (pts @ torch.tensor([0.3, -0.5, 0.8]))[:, None] + 0.1
    kernel = G.gaussian_kernel(1.5)
    assert torch.allclose(G.blur_dense(linear, geom, kernel).view(*geom.shape)[3:-3, 3:-3, 3:-3],
                          linear.view(*geom.shape)[3:-3, 3:-3, 3:-3], atol=1e-5)  # fmt: skip
    noise = torch.randn(geom.n_points, 1, generator=torch.Generator().manual_seed(0))
    assert G.blur_dense(noise, geom, kernel).std() < 0.3 * noise.std()


@pytest.mark.parametrize("smooth_render, second_moment", [(False, "per_entry"), (True, "per_entry"), (False, "blend")])
def test_resume_from_checkpoint_matches_uninterrupted_run(scene_dir, tmp_path, smooth_render, second_moment):
    cfg = coarse_cfg(iterations=40, checkpoint_every=20, render_test=False, resolution=20, hull_resolution=20,
                     smooth_render=smooth_render, sdf_second_moment=second_moment)  # fmt: skip
    ref = tmp_path / "ref"
    ref.mkdir()
    run_coarse_sdf(scene_dir, cfg, ref)

    class Stop(Exception):
        pass

    def stop_late(fraction: float, message: str) -> None:
        if fraction >= 0.75:
            raise Stop(message)

    out = tmp_path / "resumed"
    out.mkdir()
    with pytest.raises(Stop):
        run_coarse_sdf(scene_dir, cfg, out, progress=stop_late)
    assert torch.load(out / "checkpoint.pt", weights_only=False)["iteration"] == 20
    run_coarse_sdf(scene_dir, cfg, out)
    assert [int(r["iteration"]) for r in read_log(out / "log.csv")] == [10, 20, 30, 40]
    assert np.allclose(read_sdf_h5(out / "sdf.h5").sdf, read_sdf_h5(ref / "sdf.h5").sdf, atol=1e-5)


def test_corrupt_checkpoint_is_discarded_and_training_restarts(scene_dir, tmp_path, caplog):
    cfg = coarse_cfg(iterations=20, render_test=False, resolution=20, hull_resolution=20)
    ref, out = tmp_path / "ref", tmp_path / "out"
    ref.mkdir()
    out.mkdir()
    run_coarse_sdf(scene_dir, cfg, ref)
    (out / "checkpoint.pt").write_bytes(b"PK\x03\x04" + bytes(range(256)) * 8)  # a zip header, then garbage
    run_coarse_sdf(scene_dir, cfg, out)
    assert f"{out / 'checkpoint.pt'}: corrupt checkpoint" in caplog.text
    assert [int(r["iteration"]) for r in read_log(out / "log.csv")] == [10, 20]
    assert np.allclose(read_sdf_h5(out / "sdf.h5").sdf, read_sdf_h5(ref / "sdf.h5").sdf, atol=1e-5)


def test_fine_stage_consumes_extra_views(scene_dir, tmp_path):
    geom = GridGeometry.from_bbox(np.stack([CENTRE - 0.8, CENTRE + 0.8]), 20)
    init = tmp_path / "init.h5"
    write_sdf_h5(init, SDFVolume(geom, sphere_sdf(geom, CENTRE, 0.55).numpy()), "coarse", {})
    extra = write_sphere_scene(tmp_path / "novel", n_train=3, n_test=0, resolution=24, split="extra", seed=3)
    cfg = FineSDFConfig(**SMALL, iterations=30, resolution_start=20, resolution=28, upsample_at_frac=(0.5,),
                        inv_s_start=60.0, inv_s_end=120.0, extra_weight=0.5)  # fmt: skip
    out = tmp_path / "fine"
    out.mkdir()
    res = run_fine_sdf(scene_dir, init, cfg, MeshConfig(resolution=32), out, extra_scene_dirs=[extra])
    assert res.n_extra_views == 3 and res.n_train_views == 6 and res.iterations == 30
    assert max(res.grid_shape) > max(geom.shape)  # upsampled
    for name in ("sdf.h5", "color.pt", "log.csv", "mesh.ply", "mesh_raw.ply"):
        assert (out / name).exists(), name
    assert res.mesh["watertight"] and len(list((out / "renders" / "test").glob("*.png"))) == 2
    assert read_sdf_h5(out / "sdf.h5").stage == "fine"
    model = load_model(out / "sdf.h5", out / "color.pt")
    assert model.color.kind == "dual"

    with pytest.raises(InputError, match="split 'extra'"):
        run_fine_sdf(scene_dir, init, cfg, MeshConfig(resolution=32), tmp_path, extra_scene_dirs=[scene_dir])


def test_fine_stage_starts_from_the_coarse_colours(scene_dir, tmp_path):
    out = tmp_path / "coarse"
    out.mkdir()
    cfg = coarse_cfg(iterations=20, diffuse_shortcut=True, render_test=False, resolution=20, hull_resolution=20)
    run_coarse_sdf(scene_dir, cfg, out)
    coarse = load_model(out / "sdf.h5", out / "color.pt")
    fcfg = FineSDFConfig(**SMALL, resolution_start=20, resolution=20, upsample_at_frac=(), diffuse_shortcut=True)
    fine = fine_initial_model(out / "sdf.h5", fcfg, torch.device("cpu"))
    assert fine.features.abs().mean() > 0.5 * coarse.features.abs().mean() > 0  # resampled (same bbox, ~same grid)
    view = Scene.load(scene_dir).test_views[0]
    a, b = render_sdf(coarse, view, np.ones(3)), render_sdf(fine, view, np.ones(3))
    hit = (a["acc"] > 0.5) & (b["acc"] > 0.5)
    assert hit.sum() > 50 and np.abs(a["rgb"] - b["rgb"])[hit].mean() < 0.02  # the zero-init geometry net adds 0
    fresh = fine_initial_model(out / "sdf.h5", dataclasses.replace(fcfg, carry_over=False), torch.device("cpu"))
    assert not fresh.features.any()
    follow = dataclasses.replace(fcfg, net_width=None, net_depth=None)  # the colour nets follow the coarse one's shape
    assert (fine_initial_model(out / "sdf.h5", follow, torch.device("cpu")).color.hparams["width"], color_net_shape(
        follow, out / "color.pt")) == (32, (32, 2))
    assert color_net_shape(follow, tmp_path / "missing.pt") == (128, 3)  # no previous net: the shared default
    assert color_net_shape(dataclasses.replace(follow, net_depth=0), out / "color.pt") == (32, 0)


def test_carving_grid_follows_the_sdf_grid():
    assert [CoarseSDFConfig(resolution=r).carving_resolution for r in (96, 64, 40)] == [64, 48, 32]
    assert CoarseSDFConfig(resolution=96, hull_resolution=20).carving_resolution == 20


def test_second_cycle_continues_from_the_first_cycles_grid_and_sharpness(scene_dir, tmp_path):
    coarse, fine = tmp_path / "coarse", tmp_path / "fine"
    coarse.mkdir(), fine.mkdir()
    run_coarse_sdf(scene_dir, coarse_cfg(iterations=10, render_test=False, resolution=16, hull_resolution=16), coarse)
    fcfg = FineSDFConfig(**SMALL, iterations=10, resolution_start=16, resolution=20, upsample_at_frac=(0.5,),
                         inv_s_start=200.0, inv_s_end=300.0, render_test=False)
    run_fine_sdf(scene_dir, coarse / "sdf.h5", fcfg, MeshConfig(resolution=24), fine)
    first = read_sdf_h5(fine / "sdf.h5")
    assert continued_config(fcfg, read_sdf_h5(coarse / "sdf.h5")) == fcfg  # cycle 1 starts from the coarse SDF as set
    again = continued_config(fcfg, first)
    assert (again.resolution_start, again.upsample_at_frac) == (20, ())
    assert again.inv_s_start == again.inv_s_end == pytest.approx(first.inv_s)  # s went 200 -> 300 in cycle 1
    model = fine_initial_model(fine / "sdf.h5", again, torch.device("cpu"))
    assert model.geom.shape == first.geom.shape and torch.allclose(model.sdf.view(-1), torch.from_numpy(first.sdf).view(-1))
    restart = dataclasses.replace(fcfg, continue_fine=False)
    assert continued_config(restart, first) == restart


def test_scene_without_training_views_raises(tmp_path):
    root = write_sphere_scene(tmp_path / "s", n_train=2, n_test=1, resolution=16, split="extra")
    with pytest.raises(InputError, match="no training views"):
        run_coarse_sdf(root, coarse_cfg(iterations=1), tmp_path)


def _sphere_model(resolution: int, radius: float):
    from stages.sdf.color import ColorModel
    from stages.sdf.model import SDFModel

    geom = GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), resolution)
    sdf = sphere_sdf(geom, np.zeros(3), radius, None).reshape(-1, 1).contiguous()
    color = ColorModel("feature", 4, 8, 1, 1)
    hull = torch.ones(geom.n_points, dtype=torch.bool)
    return SDFModel(geom, sdf, torch.zeros(geom.n_points, 4), hull, color, 50.0)


def _points_on_sphere(n: int, radius: float, seed: int = 0) -> torch.Tensor:
    d = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed))
    return radius * d / d.norm(dim=-1, keepdim=True)


def test_point_anchor_gradient_matches_finite_differences():
    from stages.sdf.anchor import PointAnchor

    model = _sphere_model(12, 0.5)
    model.sdf += 0.01 * torch.randn(model.sdf.shape, generator=torch.Generator().manual_seed(1))
    anchor = PointAnchor(_points_on_sphere(20, 0.45), weight=0.7)
    empty = torch.zeros(0, dtype=torch.long), torch.zeros(0, 1)
    rows, grad = anchor(model, 0, *empty)
    assert len(rows) == len(torch.unique(rows)) and len(rows) > 0

    def loss() -> float:
        cells = G.lookup(model.geom, anchor.points)
        values = model.sdf[G.stencil_indices(model.geom, cells, False), 0]
        return 0.7 * float((values * cells.weights).sum(-1).abs().mean())

    eps = 1e-4
    for k in torch.randperm(len(rows), generator=torch.Generator().manual_seed(2))[:6]:
        r = int(rows[k])
        model.sdf[r, 0] += eps
        up = loss()
        model.sdf[r, 0] -= 2 * eps
        down = loss()
        model.sdf[r, 0] += eps
        assert abs((up - down) / (2 * eps) - float(grad[k, 0])) < 1e-3


def test_point_anchor_pulls_the_zero_level_onto_the_points():
    from stages.sdf.anchor import PointAnchor

    model = _sphere_model(24, 0.35)
    points = _points_on_sphere(400, 0.5)
    anchor = PointAnchor(points, weight=1.0, batch=64)  # a fresh batch of 64 of the 400 points every step
    losses = [terms[0] for terms in optimise_anchor(model, anchor, 300)]
    assert losses[0] > 0.14  # the zero level starts 0.15 inside the points
    assert losses[-1] < 0.1 * model.geom.voxel_size  # ... and ends within a tenth of a voxel of them


def test_free_space_term_carves_in_front_of_the_observed_points():
    from stages.sdf.anchor import PointAnchor

    model = _sphere_model(48, 0.6)  # the SDF's sphere is too big: the points lie on a radius-0.3 sphere
    ends = _points_on_sphere(300, 0.3)
    origins = 3.0 * ends / ends.norm(dim=-1, keepdim=True)  # each point seen from a camera straight outside it
    anchor = PointAnchor(ends, 0.0, ends, origins, free_weight=1.0)
    shell = 0.5 * ends / ends.norm(dim=-1, keepdim=True)  # on the free segments, inside the initial sphere
    f0 = grid_sdf_values(model, shell)
    free = [terms[1] for terms in optimise_anchor(model, anchor, 200)]
    assert (f0 < 0).all() and free[0] > 0
    assert free[-1] < 0.1 * free[0] and (grid_sdf_values(model, shell) > 0).float().mean() > 0.9
    # the free segments stop short of the points: the anchor never pushes the points themselves outside
    assert anchor.free_samples(model, torch.Generator().manual_seed(0)).norm(dim=-1).min() > 0.3 + 2 * model.geom.voxel_size


def optimise_anchor(model, anchor, steps: int) -> list[tuple[float, float]]:
    """Adam on the SDF table with the anchor's gradient alone; (point term, free-space term) of every step."""
    from stages.sdf.optim import SparseAdam

    opt = SparseAdam(model.sdf, 5e-3)
    terms = []
    for it in range(steps):
        rows, grad = anchor(model, it, torch.zeros(0, dtype=torch.long), torch.zeros(0, 1))
        terms.append((anchor.last_loss, anchor.last_free))
        opt.step(rows, grad)
    return terms


def grid_sdf_values(model, points: torch.Tensor) -> torch.Tensor:
    from stages.sdf.query import grid_sdf

    return grid_sdf(model)(points, False)[0]


def test_point_anchor_needs_points(tmp_path):
    from stages.sdf.anchor import PointAnchor
    from stages.sparse import EMPTY_PLY

    path = tmp_path / "points3D.ply"
    path.write_bytes(EMPTY_PLY)
    with pytest.raises(InputError, match="points3D.ply.*no points"):
        PointAnchor.from_points(path, 0.1, 0.0, torch.device("cpu"))


def test_coarse_run_with_the_anchor(scene_dir, tmp_path):
    points = _points_on_sphere(300, RADIUS).numpy() + CENTRE
    ply = tmp_path / "points3D.ply"
    ply.write_bytes(trimesh.exchange.ply.export_ply(trimesh.PointCloud(points), encoding="binary"))
    cfg = coarse_cfg(iterations=60, render_test=False, resolution=20, hull_resolution=20, point_weight=0.5)
    with pytest.raises(ValueError, match="need the anchor points"):
        run_coarse_sdf(scene_dir, cfg, tmp_path)
    out = tmp_path / "anchored"
    out.mkdir()
    run_coarse_sdf(scene_dir, cfg, out, anchor_points=ply)
    vol = read_sdf_h5(out / "sdf.h5")
    model = load_model(out / "sdf.h5", out / "color.pt")
    from stages.sdf.query import grid_sdf

    f, _ = grid_sdf(model)(torch.as_tensor(points, dtype=torch.float32), False)
    assert vol.config["point_weight"] == 0.5 and float(f.abs().mean()) < 0.5 * vol.geom.voxel_size


def test_fine_run_keeps_the_anchor(scene_dir, tmp_path):
    """The coarse stage's anchor through the fine stage: from a sphere 0.05 too large, the anchored fine SDF ends
    nearer the anchor points (on the true sphere) than the same run without them."""
    points = _points_on_sphere(300, RADIUS).numpy() + CENTRE
    ply = tmp_path / "points3D.ply"
    ply.write_bytes(trimesh.exchange.ply.export_ply(trimesh.PointCloud(points), encoding="binary"))
    geom = GridGeometry.from_bbox(np.stack([CENTRE - 0.8, CENTRE + 0.8]), 20)
    init = tmp_path / "init.h5"
    write_sdf_h5(init, SDFVolume(geom, sphere_sdf(geom, CENTRE, RADIUS + 0.05).numpy()), "coarse", {})
    cfg = FineSDFConfig(**SMALL, iterations=40, resolution_start=20, resolution=20, upsample_at_frac=(),
                        inv_s_start=60.0, inv_s_end=120.0, render_test=False)  # fmt: skip
    anchored = dataclasses.replace(cfg, point_weight=0.5)
    with pytest.raises(ValueError, match="fine_sdf.point_weight .* need the anchor points"):
        run_fine_sdf(scene_dir, init, anchored, MeshConfig(resolution=24), tmp_path)
    error = {}
    for name, c, ply_or_none in (("plain", cfg, None), ("anchored", anchored, ply)):
        out = tmp_path / name
        out.mkdir()
        run_fine_sdf(scene_dir, init, c, MeshConfig(resolution=24), out, anchor_points=ply_or_none)
        f = grid_sdf_values(load_model(out / "sdf.h5", out / "color.pt"), torch.as_tensor(points, dtype=torch.float32))
        error[name] = float(f.abs().mean())
    assert error["anchored"] < 0.5 * error["plain"], error


def test_chained_sdf_gradients_add_every_term():
    from stages.sdf.train import chain_gradients

    def term(value: float):
        def add(model, it, rows, grad):
            return torch.cat([rows, torch.tensor([7])]), torch.cat([grad, torch.tensor([[value]])])
        return add

    assert chain_gradients(None, None) is None
    single = term(1.0)
    assert chain_gradients(None, single) is single
    rows, grad = chain_gradients(term(1.0), None, term(2.0))(None, 0, torch.tensor([3]), torch.tensor([[0.5]]))
    assert rows.tolist() == [3, 7, 7] and grad[:, 0].tolist() == [0.5, 1.0, 2.0]


def test_normal_loss_changes_the_sdf_step_when_priors_exist(scene_dir):
    from stages.sdf.coarse import initial_model
    from stages.sdf.rays import PixelPool
    from stages.sdf.train import Trainer

    scene = Scene.load(scene_dir)
    pool = PixelPool(scene.train_views, [1.0] * 6, torch.device("cpu"))
    assert pool.has_normals
    grids = {}
    for weight in (0.0, 0.5):
        cfg = coarse_cfg(render_test=False, normal_weight=weight)
        torch.manual_seed(0)  # the same colour MLP in both runs
        model, _ = initial_model(scene, cfg, torch.device("cpu"))
        stats = Trainer(model, pool, cfg, scene.background_rgb).step(0)
        assert (stats.normal > 0) == (weight > 0)
        grids[weight] = model.sdf.clone()
    assert not torch.equal(grids[0.0], grids[0.5])


def test_normal_weight_without_priors_warns_once(tmp_path, caplog):
    from stages.sdf.coarse import initial_model
    from stages.sdf.rays import PixelPool
    from stages.sdf.train import Trainer

    scene = Scene.load(write_sphere_scene(tmp_path, n_train=2, n_test=0, resolution=16))
    cfg = coarse_cfg(render_test=False, normal_weight=0.05)
    model, _ = initial_model(scene, cfg, torch.device("cpu"))
    with caplog.at_level("WARNING", logger="stages"):
        trainer = Trainer(model, PixelPool(scene.train_views, [1.0] * 2, model.device), cfg, scene.background_rgb)
        for it in range(3):
            trainer.step(it)
    assert [r.getMessage() for r in caplog.records if "normal prior" in r.getMessage()] == [
        "normal_weight 0.05 but the training views have no normal prior: the normal loss is off "
        "(scene.simulated_normals makes priors from a GT mesh)"
    ]


def test_sdf_warmup_holds_the_sdf_while_the_colour_learns(scene_dir):
    from stages.sdf.coarse import initial_model
    from stages.sdf.rays import PixelPool
    from stages.sdf.train import Trainer

    scene = Scene.load(scene_dir)
    cfg = coarse_cfg(render_test=False, iterations=10, sdf_warmup_frac=0.5, diffuse_shortcut=True)
    model, _ = initial_model(scene, cfg, torch.device("cpu"))
    trainer = Trainer(model, PixelPool(scene.train_views, [1.0] * 6, model.device), cfg, scene.background_rgb)
    assert [trainer.sdf_warmup(it) for it in (0, 2, 5, 9)] == [0.0, 0.4, 1.0, 1.0]
    sdf, features = model.sdf.clone(), model.features.clone()
    trainer.step(0)
    assert torch.equal(model.sdf, sdf) and not torch.equal(model.features, features)
    trainer.step(1)
    assert not torch.equal(model.sdf, sdf)
