"""3DGS training on a tiny synthetic scene (coloured Gaussians rendered as ground truth): the loss goes down,
densification adds Gaussians (clone/split/prune/reset semantics), checkpoints resume exactly, regulariser hook."""
import functools
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from stages.gaussians.config import GaussiansConfig
from stages.gaussians.densify import Densifier, reset_opacity
from stages.gaussians.model import GaussianModel
from stages.gaussians.novel import render_view
from stages.gaussians.ply import read_ply
from stages.gaussians.sample import write_point_cloud
from stages.gaussians.train import (
    GaussianTrainer, make_optimizer, psnr, run_train_gaussians, ssim, supported_sh_degree,
)
from stages.poses import look_at
from stages.scene.model import Scene, View

RES = 20


def make_scene(root: Path, n_train: int = 4, n_test: int = 1, res: int = RES) -> GaussianModel:
    """Render 30 random coloured Gaussians from a ring of cameras into a prepared scene; returns the GT model."""
    (root / "images").mkdir(parents=True)
    g = torch.Generator().manual_seed(0)
    xyz, rgb = (torch.rand(30, 3, generator=g) - 0.5).numpy(), torch.rand(30, 3, generator=g).numpy()
    gt = GaussianModel.from_points(xyz, rgb, sh_degree=1, init_opacity=0.8)
    gt.params["log_scales"].data[:] = np.log(0.12)
    K = np.array([[res * 1.2, 0, res / 2], [0, res * 1.2, res / 2], [0, 0, 1.0]])
    views = []
    for i in range(n_train + n_test):
        az = 2 * np.pi * (i / n_train if i < n_train else (i - n_train + 0.5) / n_test)
        c2w = look_at(3.0 * np.array([np.cos(az), np.sin(az), 0.4]), np.zeros(3), np.array([0, 0, 1.0]))
        split = "train" if i < n_train else "test"
        v = View(f"{i:03d}", K, c2w, res, res, root / "images" / f"{i:03d}.png", split=split)
        with torch.no_grad():
            rgb = render_view(gt, v, torch.ones(3), backend="reference").rgb.clamp(0, 1).numpy()
        cv2.imwrite(str(v.image), cv2.cvtColor((rgb * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR))
        views.append(v)
    Scene("tiny", root, views, np.array([[-0.6] * 3, [0.6] * 3]), background="white").save()
    return gt


def init_points(path: Path, n: int = 20) -> Path:
    rng = np.random.default_rng(1)
    return write_point_cloud(path, rng.uniform(-0.5, 0.5, (n, 3)), np.full((n, 3), 0.5))


def tiny_cfg(**kw) -> GaussiansConfig:
    base = dict(
        iterations=40, sh_degree=1, sh_increase_every_frac=0.5, densify_from_frac=0.125, densify_until_frac=0.75,
        densify_every_frac=0.125, densify_grad_threshold=1e-4, opacity_reset_every_frac=0.0, checkpoint_every=10,
        log_every=5, backend="reference", sh_views_per_coefficient=0.0,
    )
    return GaussiansConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scene")
    make_scene(root)
    return root


def test_ssim_and_psnr_known_values():
    img = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(0))
    assert float(ssim(img, img)) == pytest.approx(1.0, abs=1e-5)
    assert float(ssim(img, 1 - img)) < 0.0
    assert psnr(img, (img + 0.1)) == pytest.approx(20.0, abs=1e-3)


def test_training_reduces_loss_and_densifies(scene, tmp_path):
    torch.manual_seed(0)  # as run_train_gaussians does: densification's split offsets draw from the global generator
    s = Scene.load(scene)
    pts = np.random.default_rng(1).uniform(-0.5, 0.5, (20, 3))
    model = GaussianModel.from_points(pts, np.full((20, 3), 0.5), sh_degree=1)
    trainer = GaussianTrainer(model, s.train_views, s.background_rgb, tiny_cfg(iterations=80), torch.device("cpu"))
    before, _ = trainer.evaluate(s.train_views)
    sizes = [trainer.step()["n_gaussians"] for _ in range(80)]
    after, _ = trainer.evaluate(s.train_views)
    assert after > before + 3.0, (before, after)
    assert sizes[-1] > 20 and trainer.sh_degree == 1


def test_supported_sh_degree_follows_the_view_count():
    assert [supported_sh_degree(n, 2.0, 3) for n in (1, 5, 7, 8, 17, 18, 31, 32, 100)] == [0, 0, 0, 1, 1, 2, 2, 3, 3]
    assert supported_sh_degree(100, 2.0, 1) == 1  # never above the stored degree
    assert supported_sh_degree(3, 0.0, 3) == 3  # 0: no cap


def test_few_views_train_only_the_supported_bands(scene, tmp_path):
    """4 views at 2 views a coefficient support degree 0: the higher bands stay zero, the PLY keeps degree 1."""
    torch.manual_seed(0)
    s = Scene.load(scene)
    model = GaussianModel.from_points(np.random.default_rng(1).uniform(-0.5, 0.5, (20, 3)), np.full((20, 3), 0.5),
                                      sh_degree=1)  # fmt: skip
    capped = GaussianTrainer(model, s.train_views, s.background_rgb, tiny_cfg(sh_views_per_coefficient=2.0),
                             torch.device("cpu"))  # fmt: skip
    before = model.params["sh0"].detach().clone()
    for _ in range(40):
        capped.step()
    assert capped.sh_degree == 0 and capped.model.max_sh_degree == 1
    assert not torch.equal(capped.model.params["sh0"][: len(before)], before)  # the DC colour trains ...
    assert torch.count_nonzero(capped.model.params["shN"]) == 0  # ... the view-dependent bands do not


def test_trainer_resolves_auto_cadence(scene):
    s = Scene.load(scene)
    model = GaussianModel.from_points(np.zeros((4, 3)), np.full((4, 3), 0.5), sh_degree=1)
    auto = GaussianTrainer(model, s.train_views, s.background_rgb, tiny_cfg(iterations=600, log_every=0,
                           checkpoint_every=0), torch.device("cpu"))  # fmt: skip
    assert (auto.log_every, auto.checkpoint_every) == (6, 120)
    explicit = GaussianTrainer(model, s.train_views, s.background_rgb, tiny_cfg(iterations=600), torch.device("cpu"))
    assert (explicit.log_every, explicit.checkpoint_every) == (5, 10)


def test_densify_clone_split_prune_reset():
    cfg = tiny_cfg(percent_dense=0.01, min_opacity=0.005)
    means = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    scales = torch.tensor([[0.005] * 3, [0.5, 0.1, 0.1], [0.005] * 3, [0.005] * 3])
    opacities = torch.tensor([0.5, 0.5, 0.5, 0.001])
    quats = torch.tensor([[1.0, 0, 0, 0]] * 4)
    model = GaussianModel(means, quats, scales.log(), opacities.logit(), torch.zeros(4, 1, 3), torch.zeros(4, 3, 3))
    opt = make_optimizer(model, cfg, extent=1.0)
    sum(p.sum() for p in model.params.values()).backward()
    opt.step()  # creates Adam moments that must follow the edits
    before, before_scales = model.means.detach().clone(), model.scales.detach().clone()
    d = Densifier(cfg, extent=1.0, n=4, device=torch.device("cpu"))
    grad = torch.tensor([[1e-3, 0], [1e-3, 0], [1e-6, 0], [1e-3, 0]])  # pixels; NDC = x W/2 = x 10
    d.update(grad, torch.tensor([3, 3, 3, 3]), RES, RES)
    stats = d.densify_and_prune(model, opt, prune_big=False)
    # 0: small, high grad -> cloned; 1: large, high grad -> split in two; 2: low grad -> kept; 3: transparent -> pruned
    assert (stats.cloned, stats.split, stats.pruned) == (2, 1, 2)  # 3 is cloned too, then both copies are pruned
    assert len(model) == 5
    m = model.means.detach()
    assert torch.sum(torch.all(m == before[0], dim=1)) == 2 and torch.sum(torch.all(m == before[2], dim=1)) == 1
    split_scales = model.scales[-2:].detach()
    torch.testing.assert_close(split_scales, before_scales[1].expand(2, 3) / 1.6)
    for group in opt.param_groups:
        p = group["params"][0]
        assert opt.state[p]["exp_avg"].shape == p.shape
    reset_opacity(model, opt)
    assert model.opacities.max() <= 0.01 + 1e-6
    assert torch.all(opt.state[model.params["opacity_logits"]]["exp_avg"] == 0)


def test_densify_cap_limits_growth():
    cfg = tiny_cfg(max_gaussians=12)
    model = GaussianModel.from_points(np.random.default_rng(0).normal(size=(10, 3)), np.full((10, 3), 0.5), 0)
    opt = make_optimizer(model, cfg, extent=1.0)
    d = Densifier(cfg, extent=100.0, n=10, device=torch.device("cpu"))  # everything counts as small -> clones
    d.update(torch.full((10, 2), 1.0), torch.full((10,), 2), RES, RES)
    d.densify_and_prune(model, opt, prune_big=False)
    assert len(model) == 12


class Interrupt(Exception):
    pass


def test_resume_from_checkpoint_is_exact(scene, tmp_path):
    pts = init_points(tmp_path / "init.ply")
    cfg = tiny_cfg(iterations=30)
    full = tmp_path / "full"
    full.mkdir()
    res = run_train_gaussians(scene, pts, cfg, full)
    assert res.iterations == 30 and res.test_psnr is not None and res.n_gaussians > 20
    outputs = ["gaussians.ply", "checkpoint.pt", "log.csv", "renders/train/000.png", "renders/test/004.png"]
    for f in outputs + ["renders/test/depth/004.npy"]:
        assert (full / f).exists(), f

    def stop_at_20(fraction: float, message: str) -> None:
        if fraction >= 20 / 30:
            raise Interrupt

    part = tmp_path / "part"
    part.mkdir()
    with pytest.raises(Interrupt):
        run_train_gaussians(scene, pts, cfg, part, progress=stop_at_20)
    assert not (part / "gaussians.ply").exists()
    assert torch.load(part / "checkpoint.pt", weights_only=False)["step"] == 20
    res2 = run_train_gaussians(scene, pts, cfg, part)
    assert res2.iterations == 30 and res2.n_gaussians == res.n_gaussians
    a, b = read_ply(full / "gaussians.ply"), read_ply(part / "gaussians.ply")
    for name in a.params:
        torch.testing.assert_close(a.params[name], b.params[name], rtol=0, atol=0)
    logs = [[line.rsplit(",", 1)[0] for line in (d / "log.csv").read_text().splitlines()] for d in (full, part)]
    assert logs[0] == logs[1] and len(logs[0]) == 1 + 30 // 5  # same rows except the wall-clock column


def test_regularizer_hook(scene):
    s = Scene.load(scene)
    calls = []

    def pull_to_origin(model: GaussianModel, step: int) -> torch.Tensor:
        calls.append(step)
        return 10.0 * model.means.norm(dim=-1).mean()

    pts = np.random.default_rng(2).uniform(-0.5, 0.5, (10, 3))
    model = GaussianModel.from_points(pts, np.full((10, 3), 0.5), sh_degree=0)
    start = model.means.detach().norm(dim=-1).mean()
    cfg = tiny_cfg(position_lr_init=1e-2)
    trainer = GaussianTrainer(
        model, s.train_views, s.background_rgb, cfg, torch.device("cpu"), regularizer=pull_to_origin
    )
    stats = [trainer.step() for _ in range(5)]
    assert calls == [1, 2, 3, 4, 5] and stats[0]["reg"] > 0
    assert trainer.model.means.detach().norm(dim=-1).mean() < start


def test_flatten_weight_thins_the_smallest_axis_only(scene):
    """``flatten_weight`` adds NeuSG's L_scale to the loss: the Gaussians' smallest scales end up far smaller than
    without it, relative to their other two scales."""
    s = Scene.load(scene)
    pts = np.random.default_rng(2).uniform(-0.5, 0.5, (10, 3))
    flatness = {}
    cfg = functools.partial(tiny_cfg, scaling_lr=0.1, densify_from_frac=0.9)  # Adam moves log-scales <= 0.1 a step
    for w in (0.0, 100.0):
        model = GaussianModel.from_points(pts, np.full((10, 3), 0.5), sh_degree=0)
        trainer = GaussianTrainer(model, s.train_views, s.background_rgb, cfg(flatten_weight=w), torch.device("cpu"))
        stats = [trainer.step() for _ in range(40)]
        assert (stats[0]["reg"] > 0) == (w > 0)
        sorted_scales = trainer.model.scales.detach().sort(dim=-1).values  # [N, 3] ascending
        flatness[w] = sorted_scales[:, 0] / sorted_scales[:, 1:].mean(dim=-1)  # [N] flatness
    assert flatness[100.0].mean() < 0.5 * flatness[0.0].mean() and flatness[100.0].max() < flatness[0.0].median()


@pytest.mark.parametrize("garbage", [b"", bytes(np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8))])
def test_corrupt_checkpoint_is_discarded_and_training_restarts(scene, tmp_path, caplog, garbage):
    pts = init_points(tmp_path / "init.ply")
    cfg = tiny_cfg(iterations=10)
    ref, out = tmp_path / "ref", tmp_path / "out"
    ref.mkdir()
    out.mkdir()
    run_train_gaussians(scene, pts, cfg, ref)
    (out / "checkpoint.pt").write_bytes(garbage)  # zero bytes, or random bytes
    assert run_train_gaussians(scene, pts, cfg, out).iterations == 10
    assert f"{out / 'checkpoint.pt'}: corrupt checkpoint" in caplog.text
    a, b = read_ply(ref / "gaussians.ply"), read_ply(out / "gaussians.ply")
    for name in a.params:  # trained from scratch: exactly the uninterrupted run
        torch.testing.assert_close(a.params[name], b.params[name], rtol=0, atol=0)
