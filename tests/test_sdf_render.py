"""SDF rendering: gradients vs finite differences, unbiased sphere depth, regulariser and optimiser identities."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.scene.model import View
from stages.sdf import grid as G
from stages.sdf.color import ColorModel
from stages.sdf.model import SDFModel
from stages.sdf.optim import SparseAdam
from stages.sdf.render import RenderSettings, composite_weights, render_rays, render_sdf
from stages.sdf.synthetic import look_at, ray_sphere
from stages.sdf.train import SparseGather


def sphere_model(res: int, radius: float, centre, inv_s: float, dtype=torch.float32, channels: int = 2) -> SDFModel:
    geom = G.GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), res)
    sdf = G.sphere_sdf(geom, np.array(centre), radius).to(dtype).view(-1, 1)
    torch.manual_seed(0)
    color = ColorModel("feature", channels, 8, 1, 1).to(dtype)
    for p in color.parameters():  # non-zero last layer so that every input matters
        torch.nn.init.normal_(p, std=0.5)
    return SDFModel(
        geom=geom,
        sdf=sdf,
        features=torch.randn(geom.n_points, channels, dtype=dtype),
        hull=torch.ones(geom.n_points, dtype=torch.bool),
        color=color,
        inv_s=inv_s,
    )


def test_composite_weights_match_cumprod():
    alpha = torch.rand(3, 7, dtype=torch.float64) * 0.9
    ray_id = torch.arange(3).repeat_interleave(7)
    trans = torch.cumprod(torch.cat([torch.ones(3, 1, dtype=alpha.dtype), 1 - alpha[:, :-1]], 1), 1)
    assert torch.allclose(composite_weights(alpha.view(-1), ray_id, 3), (alpha * trans).view(-1))


@pytest.mark.parametrize("gradient, section", [("central", "extrapolated"), ("trilinear", "extrapolated"),
                                               ("central", "sampled")])  # fmt: skip
def test_rendering_gradient_matches_finite_differences(gradient, section):
    model = sphere_model(9, 0.45, (0.05, -0.02, 0.03), inv_s=8.0, dtype=torch.float64)
    model.sdf += 0.02 * torch.randn_like(model.sdf)
    o = torch.tensor([[2.0, 0.1, 0.05], [0.1, 2.0, -0.1], [-0.05, 0.2, 2.0]], dtype=torch.float64)
    d = -o / o.norm(dim=-1, keepdim=True)
    settings = RenderSettings(0.09, torch.tensor([1.0, 0.5, 0.0]), 0.0, False, gradient, section)
    coef = {k: torch.randn(3, n, dtype=torch.float64) for k, n in [("rgb", 3), ("normal", 3), ("depth", 1), ("acc", 1)]}

    def loss(out) -> torch.Tensor:
        return sum((out[k].view(3, -1) * c).sum() for k, c in coef.items())

    gather = SparseGather(model)
    loss(render_rays(model, o, d, settings, None, gather)).backward()
    dense = torch.zeros(model.geom.n_points, dtype=torch.float64)
    dense[gather.sdf_rows] = gather.sdf_leaf.grad[:, 0]
    feat_dense = torch.zeros_like(model.features)
    feat_dense[gather.feat_rows] = gather.feat_leaf.grad

    gen = torch.Generator().manual_seed(1)
    touched = gather.sdf_rows[torch.randperm(len(gather.sdf_rows), generator=gen)[:25]]
    untouched = torch.randperm(model.geom.n_points, generator=gen)[:5]
    eps = 1e-6
    for i in torch.cat([touched, untouched]).tolist():
        base = model.sdf[i, 0].item()
        model.sdf[i, 0] = base + eps
        up = loss(render_rays(model, o, d, settings)).item()
        model.sdf[i, 0] = base - eps
        down = loss(render_rays(model, o, d, settings)).item()
        model.sdf[i, 0] = base
        fd = (up - down) / (2 * eps)
        assert abs(fd - dense[i].item()) < 1e-5 * max(1.0, abs(fd)), (i, fd, dense[i].item())
    for i in gather.feat_rows[:5].tolist():
        base = model.features[i, 0].item()
        model.features[i, 0] = base + eps
        up = loss(render_rays(model, o, d, settings)).item()
        model.features[i, 0] = base - eps
        down = loss(render_rays(model, o, d, settings)).item()
        model.features[i, 0] = base
        assert abs((up - down) / (2 * eps) - feat_dense[i, 0].item()) < 1e-5


@pytest.mark.parametrize("section", ["extrapolated", "sampled"])
def test_sampled_sections_telescope_the_transmittance(section):
    """Sampled section ends: a ray's opacity is 1 - Phi(s f_min) / Phi(s f_entry) over the SDF at the section ends
    (as the NeuS integral of the interpolated grid); extrapolated ends miss it where |grad f| varies."""
    model = sphere_model(16, 0.6, (0.0, 0.0, 0.0), inv_s=6.0, dtype=torch.float64)
    o = torch.tensor([[1.5, 0.25, -0.1]], dtype=torch.float64)
    d = torch.nn.functional.normalize(-o + torch.tensor([[0.0, 0.3, 0.0]], dtype=torch.float64), dim=-1)
    step = 0.05
    out = render_rays(model, o, d, RenderSettings(step, torch.zeros(3), 0.0, False, "central", section))
    box = torch.as_tensor(G.margin_box(model.geom))
    t0 = (box[1, 0] - 1e-4 * model.geom.voxel_size - o[0, 0]) / d[0, 0]  # the ray enters through the +x face
    ends = o + d * (t0 + step * torch.arange(80, dtype=torch.float64))[:, None]
    f = G.sample_volume(model.sdf.view(*model.geom.shape), model.geom, ends)  # falls to the centre, then rises
    phi = lambda x: torch.sigmoid(x * model.inv_s) + 1e-5  # noqa: E731
    expected = 1 - phi(f.min()) / phi(f[0])
    error = abs(float(out["acc"][0] - expected))
    assert error < 2e-4 if section == "sampled" else error > 2e-3


def test_sphere_depth_matches_ray_sphere_hit():
    centre, radius = np.array([0.1, -0.05, 0.0]), 0.5
    model = sphere_model(64, radius, centre, inv_s=400.0)
    w = 24
    K = np.array([[26.0, 0, w / 2], [0, 26.0, w / 2], [0, 0, 1]])
    view = View("v", K, look_at(np.array([2.2, 1.0, 0.8]), np.zeros(3)), w, w, image=None)  # type: ignore[arg-type]
    out = render_sdf(model, view, step_ratio=0.5)
    o, d = view.rays()
    t = ray_sphere(o.astype(np.float64), d.astype(np.float64), centre, radius)
    hit = np.isfinite(t)
    z = t * (d @ view.c2w[:3, 2])
    inner = hit & (out["acc"] > 0.99)
    assert inner.sum() > 0.8 * hit.sum()
    assert np.abs(out["depth"][inner] - z[inner]).max() < model.geom.voxel_size
    assert out["acc"][~hit].max() < 0.5
    n_true = (o + d * np.where(hit, t, 0)[..., None] - centre) / radius
    assert np.median((out["normal"][inner] * n_true[inner]).sum(-1)) > 0.99
    # camera-frame normals are the world normals rotated by R^T
    assert np.allclose(out["normal_cam"], out["normal"] @ view.c2w[:3, :3], atol=1e-5)


def test_supersampled_render_averages_the_sub_pixel_rays_and_covers_the_silhouette():
    centre, radius = np.zeros(3), 0.5
    model = sphere_model(64, radius, centre, inv_s=2000.0)
    w, f = 16, 3
    K = np.array([[14.0, 0, w / 2], [0, 14.0, w / 2], [0, 0, 1]])
    view = View("v", K, look_at(np.array([2.2, 1.0, 0.8]), np.zeros(3)), w, w, image=None)  # type: ignore[arg-type]
    out = render_sdf(model, view, np.ones(3), supersample=f)
    big = View("v", np.diag([f, f, 1.0]) @ K, view.c2w, w * f, w * f, image=None)  # type: ignore[arg-type]
    ref = render_sdf(model, big, np.ones(3))
    assert np.allclose(out["rgb"], ref["rgb"].reshape(w, f, w, f, 3).mean((1, 3)), atol=1e-6)
    assert np.allclose(out["acc"], ref["acc"].reshape(w, f, w, f).mean((1, 3)), atol=1e-6)
    # the opacity of an edge pixel is the covered fraction: their sum is the silhouette's area, sampled f^2 finer
    o, d = big.rays()
    covered = np.isfinite(ray_sphere(o.astype(np.float64), d.astype(np.float64), centre, radius))
    assert abs(out["acc"].sum() - covered.sum() / f**2) < 0.5
    edge = (out["acc"] > 0.05) & (out["acc"] < 0.95)
    assert edge.sum() > 10  # fractional opacities where one ray through the centre gives 0 or 1
    one = render_sdf(model, view, np.ones(3))
    assert ((one["acc"] > 0.05) & (one["acc"] < 0.95)).sum() < edge.sum() / 3
    with pytest.raises(ValueError, match="supersample"):
        render_sdf(model, view, supersample=0)


def test_tv_gradient_matches_autograd():
    geom = G.GridGeometry((0.0, 0.0, 0.0), 0.1, (9, 8, 10))
    v = torch.randn(geom.n_points, 1, dtype=torch.float64, requires_grad=True)
    vol = v.view(*geom.shape)
    w_tv, w_gtv = 0.3, 0.7
    d = [torch.diff(vol, dim=a) for a in range(3)]
    e1 = sum((x**2).sum() for x in d)
    e2 = sum((torch.diff(x, dim=b) ** 2).sum() for x in d for b in range(3))
    pts = torch.stack(torch.meshgrid(*[torch.arange(2, n - 2) for n in geom.shape], indexing="ij"), -1).view(-1, 3)
    idx = (pts * torch.tensor(geom.strides)).sum(-1)
    (w_tv * e1 + w_gtv * e2).backward()
    grad, _ = G.tv_gradient(v.detach(), geom, idx, w_tv, w_gtv)
    assert torch.allclose(grad * len(idx) / 2, v.grad[idx] / 2, atol=1e-9)


def test_sparse_adam_equals_adam_on_touched_rows():
    torch.manual_seed(0)
    table = torch.randn(50, 3)
    ref = torch.nn.Parameter(table.clone())
    opt = torch.optim.Adam([ref], lr=0.01, betas=(0.9, 0.99), eps=1e-15)
    sparse = SparseAdam(table, lr=0.01)
    rows = torch.arange(50)
    for _ in range(4):
        g = torch.randn(50, 3)
        ref.grad = g.clone()
        opt.step()
        sparse.step(rows, g)
    assert torch.allclose(ref.detach(), table, atol=1e-6)
    before = table.clone()
    sparse.step(torch.tensor([3, 7]), torch.ones(2, 3))
    changed = (table != before).any(-1).nonzero().squeeze(1)
    assert changed.tolist() == [3, 7]


def test_shared_second_moment_keeps_the_shape_of_the_gradient():
    """Per entry, Adam's first step is lr * sign(g) (a smooth gradient gives a flat step); shared, it is lr * g / RMS;
    blend, lr * g / (|g| + RMS)."""
    g = torch.linspace(0.1, 1.0, 20)[:, None]  # [20, 1] a smooth ramp
    rows = torch.arange(20)
    per_entry, shared = torch.zeros(20, 1), torch.zeros(20, 1)
    SparseAdam(per_entry, lr=0.01).step(rows, g)
    SparseAdam(shared, lr=0.01, second_moment="shared").step(rows, g)
    assert torch.allclose(per_entry, torch.full_like(per_entry, -0.01))
    assert torch.allclose(shared, -0.01 * g / g.pow(2).mean().sqrt(), atol=1e-6)
    blend = torch.zeros(20, 1)  # first step: lr * g / (|g| + RMS): below lr, and growing with |g|
    SparseAdam(blend, lr=0.01, second_moment="blend").step(rows, g)
    assert torch.allclose(blend, -0.01 * g / (g.abs() + g.pow(2).mean().sqrt()), atol=1e-6)


def test_resample_is_exact_for_linear_fields():
    src = G.GridGeometry.from_bbox(np.array([[-1.0, -0.5, -0.8], [1.0, 0.7, 0.9]]), 12)
    dst = G.GridGeometry.from_bbox(np.array([[-0.9, -0.4, -0.7], [0.9, 0.6, 0.8]]), 20)
    lin = lambda p: 0.3 * p[..., 0] - 0.7 * p[..., 1] + 0.2 * p[..., 2] + 0.1  # noqa: E731
    out = G.resample(lin(src.points()), src, dst)
    assert torch.allclose(out, lin(dst.points()), atol=1e-5)


def test_smooth_sparse_is_a_symmetric_mass_preserving_blur():
    geom = G.GridGeometry((0.0, 0.0, 0.0), 1.0, (9, 10, 11))
    kernel = G.gaussian_kernel(0.8)
    assert len(kernel) == 5 and abs(float(kernel.sum()) - 1) < 1e-6
    gen = torch.Generator().manual_seed(0)
    inner = torch.zeros(geom.shape, dtype=torch.bool)
    inner[2:-2, 2:-2, 2:-2] = True  # blur support stays inside the grid: the mass is preserved
    cand = inner.view(-1).nonzero().squeeze(1)
    a_rows, b_rows = (cand[torch.randperm(len(cand), generator=gen)[:30]].sort().values for _ in range(2))
    a, b = torch.randn(30, 1, generator=gen), torch.randn(30, 1, generator=gen)
    ra, sa = G.smooth_sparse(geom, a_rows, a, kernel)
    rb, sb = G.smooth_sparse(geom, b_rows, b, kernel)
    assert abs(float(sa.sum() - a.sum())) < 1e-4
    dense = lambda rows, v: torch.zeros(geom.n_points).index_add_(0, rows, v[:, 0])  # noqa: E731
    # <blur a, b> == <a, blur b>: the blurred gradient is the gradient through a blurred grid
    assert torch.allclose((dense(ra, sa) * dense(b_rows, b)).sum(), (dense(a_rows, a) * dense(rb, sb)).sum(), atol=1e-4)
    # separable blur == the 3D Gaussian
    one = torch.tensor([geom.flat_offsets(torch.tensor([4, 5, 5]))])
    rows, vals = G.smooth_sparse(geom, one, torch.ones(1, 1), kernel)
    k3 = kernel[:, None, None] * kernel[None, :, None] * kernel[None, None, :]
    assert torch.allclose(dense(rows, vals).view(geom.shape)[2:7, 3:8, 3:8], k3, atol=1e-6)


@pytest.mark.parametrize("kind", ["feature", "dual"])
def test_colour_reads_normal_and_view_direction_as_configured(kind):
    """normal_input=False ignores the normal; normal_grad=False reads it (the same colours) but passes no gradient;
    view_dependent=False gives every view direction the same colour."""
    torch.manual_seed(0)
    n = 16
    pts, dirs = torch.randn(n, 3), torch.nn.functional.normalize(torch.randn(n, 3), dim=-1)
    sdf, feats = torch.randn(n), torch.randn(n, 4)
    normals = torch.nn.functional.normalize(torch.randn(n, 3), dim=-1, eps=1e-6).requires_grad_(True)
    rgb = {}
    for normal_input, normal_grad, view_dependent in (
        (True, True, True), (True, False, True), (False, True, True), (True, False, False)
    ):  # fmt: skip
        torch.manual_seed(1)
        color = ColorModel(kind, 4, 8, 1, 2, position_freqs=1, normal_input=normal_input, normal_grad=normal_grad,
                           view_dependent=view_dependent)  # fmt: skip
        for layer in color.modules():  # non-zero last layers, so that the output depends on its inputs
            if isinstance(layer, torch.nn.Linear):
                torch.nn.init.normal_(layer.weight)
        out = color(pts, dirs, sdf, normals, feats)
        base = rgb[normal_input, normal_grad, view_dependent] = out["rgb"].detach()
        (grad,) = torch.autograd.grad(sum(v.sum() for v in out.values()), normals, allow_unused=True)
        assert (grad is not None and grad.abs().max() > 1e-4) == (normal_input and normal_grad)
        flipped = color(pts, dirs, sdf, -normals, feats)["rgb"].detach()
        assert ((flipped - base).abs().max() > 1e-3) == normal_input
        turned = color(pts, -dirs, sdf, normals, feats)["rgb"].detach()
        assert ((turned - base).abs().max() > 1e-3) == view_dependent
    assert torch.equal(rgb[True, True, True], rgb[True, False, True])
