"""Tests of the Gaussian rasterizer: finite differences, tiled == dense, analytic footprint, culling, SH."""
from __future__ import annotations

import math

import pytest
import torch

import stages.gaussians.raster_tiles as raster_tiles
from stages.gaussians.raster_gsplat import gsplat_available
from stages.gaussians.rasterize import covariance, quat_to_rotmat, rasterize
from stages.gaussians.sh import C0, RGB2SH, SH2RGB, eval_sh, sh_basis

PARAMS = ("means", "quats", "scales", "opacities", "sh")


def random_scene(n: int, seed: int, dtype=torch.float64, spread: float = 0.4, opacity=(0.3, 0.9)) -> dict:
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=dtype)  # noqa: E731
    return dict(
        means=(r(n, 3) * 2 - 1) * spread,
        quats=torch.randn(n, 4, generator=g, dtype=dtype),
        scales=r(n, 3) * 0.12 + 0.03,
        opacities=r(n) * (opacity[1] - opacity[0]) + opacity[0],
        sh=torch.randn(n, 16, 3, generator=g, dtype=dtype) * 0.3,
    )


def camera(width: int, height: int, focal: float, dtype=torch.float64, device="cpu") -> dict:
    viewmat = torch.eye(4, dtype=dtype, device=device)
    viewmat[2, 3] = 3.0
    K = torch.tensor([[focal, 0, width / 2 + 0.3], [0, focal, height / 2 - 0.2], [0, 0, 1]], dtype=dtype)
    return dict(viewmat=viewmat, K=K.to(device), width=width, height=height)


def weighted_loss(out, seed: int = 1):
    """A random linear functional of rgb, alpha, depth and normal."""
    g = torch.Generator().manual_seed(seed)
    maps = [out.rgb, out.alpha[..., None], out.depth[..., None], out.normal]
    return sum((m * torch.randn(m.shape, generator=g).to(m)).sum() for m in maps)


def grads(scene: dict, cam: dict, backend: str, sh_degree: int = 3, background=None):
    params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
    out = rasterize(**params, sh_degree=sh_degree, **cam, background=background, backend=backend)
    loss = weighted_loss(out)
    loss.backward()
    return out, {k: p.grad for k, p in params.items()}


@pytest.mark.parametrize("backend", ["reference", "torch"])
def test_gradients_match_finite_differences(backend):
    """Directional derivatives along random directions of every parameter tensor vs central differences."""
    scene = random_scene(5, seed=3)
    cam = camera(16, 16, focal=24.0)
    bg = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)
    _, analytic = grads(scene, cam, backend, background=bg)
    g = torch.Generator().manual_seed(7)
    eps = 1e-6
    for name in PARAMS:
        for _ in range(3):
            v = torch.randn(scene[name].shape, generator=g, dtype=torch.float64)
            vals = []
            for sign in (1, -1):
                pert = dict(scene, **{name: scene[name] + sign * eps * v})
                vals.append(weighted_loss(rasterize(**pert, sh_degree=3, **cam, background=bg, backend=backend)))
            numeric = (vals[0] - vals[1]) / (2 * eps)
            torch.testing.assert_close((analytic[name] * v).sum(), numeric, rtol=1e-6, atol=1e-7, msg=name)


@pytest.mark.parametrize(
    "dtype,tol,opacity",
    [(torch.float32, 1e-4, (0.05, 0.9)), (torch.float64, 1e-10, (0.5, 1.0))],  # the second one terminates and clamps
)
def test_tiled_equals_reference(dtype, tol, opacity):
    scene = random_scene(300, seed=0, dtype=dtype, opacity=opacity)
    scene["opacities"][:20] = 0.999  # alpha clamped at 0.99 near their centres
    cam = camera(37, 29, focal=40.0, dtype=dtype)
    ref, g_ref = grads(scene, cam, "reference")
    fast, g_fast = grads(scene, cam, "torch")
    if opacity[1] == 1.0:
        assert (1 - ref.alpha).min() < 2e-4  # early termination happened
    for k in ("rgb", "alpha", "depth", "normal"):
        torch.testing.assert_close(getattr(fast, k), getattr(ref, k), rtol=tol, atol=tol, msg=k)
    assert torch.equal(fast.radii, ref.radii)
    for k in PARAMS:
        scale = g_ref[k].abs().max()
        torch.testing.assert_close(g_fast[k] / scale, g_ref[k] / scale, rtol=tol, atol=tol, msg=k)


@pytest.mark.parametrize("keep,depth_chunk", [(0, 256), (1 << 25, 16), (0, 16)])
def test_tiled_chunking_paths(monkeypatch, keep, depth_chunk):
    """Recomputing in backward and walking lists in short depth slices give the same result."""
    monkeypatch.setattr(raster_tiles, "KEEP_ELEMENTS", keep)
    monkeypatch.setattr(raster_tiles, "DEPTH_CHUNK", depth_chunk)
    monkeypatch.setattr(raster_tiles, "MIN_CHUNK_ELEMENTS", 1)
    monkeypatch.setattr(raster_tiles, "CHUNK_ELEMENTS", 4096)
    scene = random_scene(200, seed=1, opacity=(0.5, 1.0))
    cam = camera(24, 20, focal=30.0)
    ref, g_ref = grads(scene, cam, "reference")
    fast, g_fast = grads(scene, cam, "torch")
    for k in ("rgb", "alpha", "depth", "normal"):
        torch.testing.assert_close(getattr(fast, k), getattr(ref, k), rtol=1e-10, atol=1e-10)
    for k in PARAMS:
        torch.testing.assert_close(g_fast[k], g_ref[k], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("backend", ["reference", "torch"])
def test_isotropic_gaussian_footprint(backend):
    z, s, f, o, W = 2.0, 0.05, 50.0, 0.8, 24
    color = torch.tensor([0.2, 0.6, 0.9], dtype=torch.float64)
    sh = torch.zeros(1, 1, 3, dtype=torch.float64)
    sh[0, 0] = RGB2SH(color)
    viewmat = torch.eye(4, dtype=torch.float64)
    K = torch.tensor([[f, 0, W / 2], [0, f, W / 2], [0, 0, 1]], dtype=torch.float64)
    out = rasterize(
        torch.tensor([[0.0, 0.0, z]], dtype=torch.float64), torch.tensor([[0.3, -0.1, 0.5, 0.2]], dtype=torch.float64),
        torch.full((1, 3), s, dtype=torch.float64), torch.tensor([o], dtype=torch.float64), sh, 0, viewmat, K, W, W,
        backend=backend, eps2d=0.3,
    )
    sigma2 = (f * s / z) ** 2 + 0.3
    uv = torch.arange(W, dtype=torch.float64) + 0.5 - W / 2
    r2 = uv[None, :] ** 2 + uv[:, None] ** 2
    alpha = o * torch.exp(-r2 / (2 * sigma2))
    alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))
    torch.testing.assert_close(out.alpha, alpha, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out.rgb, alpha[..., None] * color, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out.depth, alpha * z, rtol=1e-10, atol=1e-12)
    assert out.radii.tolist() == [math.ceil(3 * math.sqrt(sigma2))]
    torch.testing.assert_close(out.means2d.detach(), torch.tensor([[W / 2, W / 2]], dtype=torch.float64))


@pytest.mark.parametrize("backend", ["reference", "torch"])
def test_culling_and_background(backend):
    scene = random_scene(3, seed=2)
    scene["means"] = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -3.5], [50.0, 0.0, 0.0]], dtype=torch.float64)
    cam = camera(16, 16, focal=24.0)
    bg = torch.tensor([0.3, 0.2, 0.7], dtype=torch.float64)
    out, g = grads(scene, cam, backend, background=bg)
    assert out.radii[0] > 0 and out.radii[1] == 0 and out.radii[2] == 0  # behind the camera / off screen
    assert torch.all(g["means"][1:] == 0) and torch.all(g["sh"][1:] == 0)
    black = rasterize(**scene, sh_degree=3, **cam, backend=backend)
    torch.testing.assert_close(out.rgb, black.rgb + (1 - black.alpha)[..., None] * bg)
    only_culled = {k: v[1:] for k, v in scene.items()}
    empty = rasterize(**only_culled, sh_degree=3, **cam, background=bg, backend=backend)
    torch.testing.assert_close(empty.rgb, bg.expand(16, 16, 3))
    assert torch.all(empty.alpha == 0)


@pytest.mark.parametrize("backend", ["reference", "torch"])
@pytest.mark.parametrize("flip", [False, True])
def test_normal_of_flat_gaussian(backend, flip):
    angle = 0.4 + (math.pi if flip else 0.0)  # rotation about x; flip turns the thin axis away from the camera
    quats = torch.tensor([[math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0]], dtype=torch.float64)
    scene = dict(
        means=torch.zeros(1, 3, dtype=torch.float64), quats=quats,
        scales=torch.tensor([[0.3, 0.25, 0.002]], dtype=torch.float64),
        opacities=torch.tensor([0.9], dtype=torch.float64), sh=torch.zeros(1, 1, 3, dtype=torch.float64),
    )
    cam = camera(16, 16, focal=24.0)
    out = rasterize(**scene, sh_degree=0, **cam, backend=backend)
    thin = quat_to_rotmat(quats)[0, :, 2]
    toward_camera = torch.tensor([0.0, 0.0, -3.0], dtype=torch.float64)  # camera centre - mean
    expected = thin if thin @ toward_camera > 0 else -thin
    mask = out.alpha > 0.05
    assert mask.sum() > 20
    torch.testing.assert_close(out.normal[mask] / out.alpha[mask, None], expected.expand(int(mask.sum()), 3))


@pytest.mark.parametrize("backend", ["reference", "torch"])
def test_means2d_grad(backend):
    scene = random_scene(20, seed=4)
    scene["means"][0] = torch.tensor([0.0, 0.0, -5.0], dtype=torch.float64)  # culled
    params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
    out = rasterize(**params, sh_degree=3, **camera(16, 16, 24.0), backend=backend)
    weighted_loss(out).backward()
    g = out.means2d.grad
    assert g is not None and g.shape == (20, 2) and torch.isfinite(g).all()
    assert torch.all(g[0] == 0)
    visible = out.radii > 0
    assert (g[visible].abs().sum(-1) > 0).float().mean() > 0.8


def test_bad_shapes_raise():
    scene = random_scene(4, seed=5)
    scene["opacities"] = scene["opacities"][:, None]
    with pytest.raises(ValueError, match="opacities"):
        rasterize(**scene, sh_degree=3, **camera(16, 16, 24.0))
    with pytest.raises(ValueError, match="backend"):
        rasterize(**random_scene(4, seed=5), sh_degree=3, **camera(16, 16, 24.0), backend="nope")


def test_geometry_helpers():
    q = torch.randn(10, 4, dtype=torch.float64)
    R = quat_to_rotmat(q * 3.0)
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(10, 3, 3))
    torch.testing.assert_close(torch.det(R), torch.ones(10, dtype=torch.float64))
    s = torch.rand(10, 3, dtype=torch.float64) + 0.1
    torch.testing.assert_close(covariance(s, q), R @ torch.diag_embed(s**2) @ R.transpose(1, 2))


def test_sh_orthonormal_and_helpers():
    n = 40000  # Fibonacci sphere quadrature
    i = torch.arange(n, dtype=torch.float64) + 0.5
    zc = 1 - 2 * i / n
    phi = math.pi * (1 + 5**0.5) * i
    dirs = torch.stack([torch.sqrt(1 - zc**2) * torch.cos(phi), torch.sqrt(1 - zc**2) * torch.sin(phi), zc], -1)
    B = sh_basis(3, dirs)
    gram = 4 * math.pi * B.T @ B / n
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=2e-3, rtol=0)
    sh = torch.randn(n, 16, 3, dtype=torch.float64)
    torch.testing.assert_close(eval_sh(0, sh, dirs), C0 * sh[:, 0])
    torch.testing.assert_close(eval_sh(2, sh, dirs), (B[:, :9, None] * sh[:, :9]).sum(1))
    rgb = torch.rand(5, 3)
    torch.testing.assert_close(SH2RGB(RGB2SH(rgb)), rgb)


def test_cuda_matches_cpu():
    if not torch.cuda.is_available():
        pytest.skip("CUDA not available")
    scene = random_scene(300, seed=0, dtype=torch.float32)
    cam = camera(37, 29, focal=40.0, dtype=torch.float32)
    cpu, g_cpu = grads(scene, cam, "torch")
    cuda_scene = {k: v.cuda() for k, v in scene.items()}
    cuda_cam = {k: v.cuda() if torch.is_tensor(v) else v for k, v in cam.items()}
    gpu, g_gpu = grads(cuda_scene, cuda_cam, "torch")
    torch.testing.assert_close(gpu.rgb.cpu(), cpu.rgb, rtol=1e-4, atol=1e-4)
    for k in PARAMS:
        scale = g_cpu[k].abs().max()
        torch.testing.assert_close(g_gpu[k].cpu() / scale, g_cpu[k] / scale, rtol=1e-3, atol=1e-3)


def test_gsplat_parity():
    if not gsplat_available():
        pytest.skip("CUDA / gsplat not available")
    scene = {k: v.cuda() for k, v in random_scene(300, seed=0, dtype=torch.float32, opacity=(0.05, 0.9)).items()}
    cam = {k: v.cuda() if torch.is_tensor(v) else v for k, v in camera(64, 48, focal=60.0, dtype=torch.float32).items()}
    bg = torch.tensor([0.2, 0.3, 0.4], device="cuda")
    ref = rasterize(**scene, sh_degree=3, **cam, background=bg, backend="torch")
    gs = rasterize(**scene, sh_degree=3, **cam, background=bg, backend="gsplat")
    for k in ("rgb", "alpha", "depth", "normal"):
        a, b = getattr(gs, k), getattr(ref, k)
        assert (a - b).abs().mean() < 2e-3, k  # gsplat bins by 3 sigma and clamps alpha at 0.999
    assert ((gs.radii > 0) == (ref.radii > 0)).float().mean() > 0.95
