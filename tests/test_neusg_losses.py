"""NeuSG guidance losses: known values on an analytic sphere SDF, gradient routing, and the grid-SDF adapter
(values, gradients, finite differences w.r.t. the grid table, the two guidance sides)."""
import math

import numpy as np
import pytest
import torch

from stages.gaussians.model import GaussianModel
from stages.neusg.config import NeuSGConfig
from stages.neusg.guidance import Guidance, usable
from stages.sdf.query import grid_sdf
from stages.neusg.losses import align_loss, guidance_losses, scale_loss, thin_axis
from stages.sdf.color import ColorModel
from stages.sdf.grid import GridGeometry, sphere_sdf
from stages.sdf.model import SDFModel

R = 0.5


def sphere(points: torch.Tensor, with_gradient: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Analytic SDF of the sphere of radius R at the origin and its gradient."""
    norm = points.norm(dim=-1)
    return norm - R, points / norm[:, None]


def quat_z(angle: float) -> list[float]:
    """wxyz quaternion of a rotation by ``angle`` about z."""
    return [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]


def gaussians_on_x_axis(thin: int, angle: float = 0.0, radius: float = R):
    """One Gaussian at (radius, 0, 0), rotated by ``angle`` about z, thinnest along local axis ``thin``."""
    means = torch.tensor([[radius, 0.0, 0.0]], requires_grad=True)
    s = [0.05, 0.04, 0.03]
    s[thin] = 0.001
    scales = torch.tensor([s], requires_grad=True)
    quats = torch.tensor([quat_z(angle)], requires_grad=True)
    return means, scales, quats


def test_point_loss_known_values():
    dirs = torch.nn.functional.normalize(torch.randn(64, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    scales, quats = torch.full((64, 3), 0.01), torch.tensor([[1.0, 0, 0, 0]]).repeat(64, 1)
    assert guidance_losses(dirs * R, scales, quats, sphere).pt.item() == pytest.approx(0.0, abs=1e-6)
    radii = torch.linspace(0.3, 0.7, 64)
    expected = (radii - R).abs().mean().item()
    assert guidance_losses(dirs * radii[:, None], scales, quats, sphere).pt.item() == pytest.approx(expected, rel=1e-5)


def test_scale_loss_is_mean_of_min_scales():
    scales = torch.tensor([[0.1, 0.02, 0.3], [0.005, 0.5, 0.5], [0.2, 0.2, 0.07]])
    assert scale_loss(scales).item() == pytest.approx((0.02 + 0.005 + 0.07) / 3)


@pytest.mark.parametrize("thin,angle,expected", [
    (0, 0.0, 0.0),  # thin axis x = radial direction
    (1, 0.0, 1.0),  # thin axis y: tangent
    (2, 0.0, 1.0),  # thin axis z: tangent
    (1, math.pi / 2, 0.0),  # local y rotated onto x: radial again
    (0, math.pi / 4, 1 - math.cos(math.pi / 4)),  # 45 degrees
    (0, math.pi, 0.0),  # flipped normal: the sign does not matter
])  # fmt: skip
def test_align_loss_known_values(thin, angle, expected):
    means, scales, quats = gaussians_on_x_axis(thin, angle)
    assert guidance_losses(means, scales, quats, sphere).align.item() == pytest.approx(expected, abs=1e-6)


def test_thin_axis_is_rotated_smallest_axis():
    quats = torch.tensor([quat_z(math.pi / 2), [1.0, 0, 0, 0]])
    scales = torch.tensor([[0.001, 0.1, 0.1], [0.1, 0.1, 0.001]])
    axes = thin_axis(quats, scales)
    assert torch.allclose(axes, torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), atol=1e-6)


def test_gradient_routing():
    means, scales, quats = gaussians_on_x_axis(1, 0.3, radius=0.6)
    terms = guidance_losses(means, scales, quats, sphere)
    grads = lambda loss: torch.autograd.grad(loss, (means, scales, quats), allow_unused=True)  # noqa: E731
    g_means, g_scales, g_quats = grads(terms.scale)
    assert g_means is None and g_quats is None and g_scales.abs().sum() > 0
    g_means, g_scales, g_quats = grads(terms.align)
    assert g_means is None and g_scales is None and g_quats.abs().sum() > 0
    g_means, g_scales, g_quats = grads(terms.pt)
    assert g_scales is None and g_quats is None
    assert torch.allclose(g_means, torch.tensor([[1.0, 0.0, 0.0]]), atol=1e-6)  # d|f|/dp = radial for f > 0


def test_align_loss_sends_gradient_to_sdf_gradient():
    axes = torch.tensor([[1.0, 0.0, 0.0]])
    grad = torch.tensor([[1.0, 1.0, 0.0]], requires_grad=True)
    align_loss(axes, grad).backward()
    assert grad.grad.abs().sum() > 0


def test_empty_sets_give_zero():
    empty3, empty4 = torch.zeros(0, 3, requires_grad=True), torch.zeros(0, 4)
    terms = guidance_losses(empty3, empty3, empty4, sphere)
    assert terms.pt.item() == terms.scale.item() == terms.align.item() == 0.0


# -- the project's grid SDF ----------------------------------------------------------------------------------------
def sphere_model(resolution: int = 40, radius: float = R) -> SDFModel:
    geom = GridGeometry.from_bbox(np.array([[-0.8] * 3, [0.8] * 3]), resolution)
    sdf = sphere_sdf(geom, np.zeros(3), radius).reshape(-1, 1)
    return SDFModel(geom, sdf.contiguous(), torch.zeros(geom.n_points, 4), torch.ones(geom.n_points, dtype=torch.bool),
                    ColorModel("feature", 4, 8, 1, 0), inv_s=50.0)  # fmt: skip


def random_points(n: int, lo: float, hi: float, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    return d * (lo + (hi - lo) * torch.rand(n, 1, generator=g))


def test_grid_sdf_matches_analytic_sphere():
    model = sphere_model()
    p = random_points(200, 0.3, 0.7)
    f, grad = grid_sdf(model)(p)
    f_true, n_true = sphere(p)
    assert (f - f_true).abs().max() < 0.5 * model.geom.voxel_size
    f8, none = grid_sdf(model)(p, False)
    assert none is None and torch.allclose(f8, f, atol=1e-6)
    assert (torch.nn.functional.cosine_similarity(grad, n_true, dim=-1) > 0.99).all()


def test_grid_sdf_finite_difference_wrt_table():
    from stages.sdf.train import SparseGather

    model = sphere_model(24)
    p = random_points(50, 0.4, 0.6, seed=1)
    means, scales, quats = p, torch.full((50, 3), 0.01), torch.tensor([[1.0, 0, 0, 0]]).repeat(50, 1)
    gather = SparseGather(model)
    guidance_losses(means, scales, quats, grid_sdf(model, gather)).pt.backward()
    rows, grad = gather.sdf_rows, gather.sdf_leaf.grad[:, 0]
    for k in torch.argsort(grad.abs(), descending=True)[:3]:
        h = 1e-3
        vals = []
        for sign in (1, -1):
            model.sdf[rows[k]] += sign * h
            vals.append(guidance_losses(means, scales, quats, grid_sdf(model)).pt.item())
            model.sdf[rows[k]] -= sign * h
        assert grad[k].item() == pytest.approx((vals[0] - vals[1]) / (2 * h), rel=1e-2, abs=1e-6)


def gaussian_model(points: torch.Tensor, seed: int = 0) -> GaussianModel:
    g = GaussianModel.from_points(points.numpy(), np.full((len(points), 3), 0.5), sh_degree=0, init_opacity=0.5)
    g.params["quats"].data = torch.randn(len(points), 4, generator=torch.Generator().manual_seed(seed))
    return g


def test_usable_drops_points_outside_grid_hull_and_transparent():
    model = sphere_model(24)
    model.hull = model.geom.points().reshape(-1, 3)[:, 0] < 0.3  # hull: x < 0.3
    pts = torch.tensor([[0.0, 0.0, 0.5], [0.5, 0.0, 0.0], [2.0, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    g = gaussian_model(pts)
    assert usable(model, g, 0.0).tolist() == [0, 3]
    g.params["opacity_logits"].data[3] = -10.0
    assert usable(model, g, 0.1).tolist() == [0]


def test_sdf_side_gradient_pulls_surface_to_points():
    model = sphere_model(24, radius=0.45)
    g = gaussian_model(random_points(100, R, R))
    guidance = Guidance(NeuSGConfig(), lambda: g, lambda: model, torch.device("cpu"))
    rows, grad = guidance.sdf_gradient(model, 0, torch.zeros(0, dtype=torch.long), torch.zeros(0, 1))
    assert grad.shape == (len(rows), 1) and torch.isfinite(grad).all() and len(rows) == len(rows.unique())
    # the points are outside the too-small sphere (f > 0): descending the gradient lowers f there
    assert grad.sum() > 0
    assert g.params["means"].grad is None  # the Gaussians are fixed in the SDF steps
    # merged with the trainer's own sparse gradient: shared rows add up
    own_rows, own_grad = rows[:5].flip(0), torch.ones(5, 1)
    merged_rows, merged = guidance.sdf_gradient(model, 0, own_rows, own_grad)
    assert torch.equal(merged_rows, rows)
    assert torch.allclose(merged[:5], grad[:5] + 1) and torch.allclose(merged[5:], grad[5:])
    off = Guidance(NeuSGConfig(pt_to_sdf=False), lambda: g, lambda: model, torch.device("cpu"))
    assert off.sdf_gradient(model, 0, own_rows, own_grad) == (own_rows, own_grad)
    # L_align routed to the SDF: more rows (the gradient stencil) and a different gradient
    both = Guidance(NeuSGConfig(align_to_sdf=True), lambda: g, lambda: model, torch.device("cpu"))
    rows_a, grad_a = both.sdf_gradient(model, 0, torch.zeros(0, dtype=torch.long), torch.zeros(0, 1))
    assert len(rows_a) > len(rows) and torch.isfinite(grad_a).all()
    sampled = Guidance(NeuSGConfig(points_per_step=10), lambda: g, lambda: model, torch.device("cpu"))
    assert len(sampled.sdf_gradient(model, 0, torch.zeros(0, dtype=torch.long), torch.zeros(0, 1))[0]) <= 80


@pytest.mark.parametrize("routing,expect", [
    ({}, {"means": True, "quats": True, "log_scales": True}),
    ({"pt_to_gaussians": False}, {"means": False, "quats": True, "log_scales": True}),
    ({"align_to_gaussians": False}, {"means": True, "quats": False, "log_scales": True}),
    ({"scale_weight": 0.0}, {"means": True, "quats": True, "log_scales": False}),
])  # fmt: skip
def test_gaussian_side_routing(routing, expect):
    model = sphere_model(24)
    g = gaussian_model(random_points(100, 0.4, 0.6))
    guidance = Guidance(NeuSGConfig(**routing), lambda: g, lambda: model, torch.device("cpu"))
    guidance.gaussian_loss(g, 1).backward()
    assert model.sdf.grad is None
    for name, flows in expect.items():
        grad = g.params[name].grad
        assert (grad is not None and grad.abs().sum() > 0) == flows, name
    assert g.params["opacity_logits"].grad is None
