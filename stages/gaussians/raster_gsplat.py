"""Optional CUDA backend: the same maps rendered by ``gsplat.rasterization`` (used only when gsplat is importable).

Colours (SH + 0.5, clamped), camera z and thin-axis normals are computed here exactly as in the torch backends and
rendered by gsplat as 7 feature channels, so depth and normal follow the same definitions. gsplat projects, culls and
composites itself: it bins Gaussians by a 3-sigma radius and clamps alpha at 0.999, so results agree with the torch
backend only approximately.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from stages.gaussians.raster_project import quat_to_rotmat, thin_axis_normals, view_colors
from stages.gaussians.rasterize import RenderOutput


def gsplat_available() -> bool:
    """True when ``import gsplat`` works and CUDA is available."""
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return torch.cuda.is_available()


def _means2d_proxy(means2d: Tensor) -> Tensor:
    """[N, 2] tensor whose ``.grad`` mirrors the gradient of gsplat's [1, N, 2] ``means2d`` after backward."""
    proxy = means2d.detach()[0]
    if means2d.requires_grad:

        def copy_grad(grad: Tensor) -> None:
            proxy.grad = grad[0].clone() if proxy.grad is None else proxy.grad + grad[0]

        means2d.register_hook(copy_grad)
    return proxy


def rasterize_gsplat(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    sh: Tensor,  # [N, K, 3]
    sh_degree: int,
    viewmat: Tensor,  # [4, 4]
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    background: Optional[Tensor],
    near: float,
    eps2d: float,
):
    """``rasterize(..., backend="gsplat")``; see ``stages.gaussians.rasterize.rasterize``."""
    if means.device.type != "cuda":
        raise ValueError("the gsplat rasterizer backend needs CUDA tensors; use backend='torch' on CPU")
    try:
        from gsplat import rasterization
    except ImportError as e:
        raise ValueError("backend='gsplat' needs the gsplat package (pip install gsplat)") from e
    viewmat, K = viewmat.to(means), K.to(means)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    cam_center = -R.T @ t
    z = (means @ R[2] + t[2])[:, None]
    normals = thin_axis_normals(quat_to_rotmat(quats), scales, means, cam_center)
    features = torch.cat([view_colors(sh, sh_degree, means, cam_center), z, normals], dim=-1)  # [N, 7]
    bg = torch.zeros(1, 7, device=means.device, dtype=means.dtype)
    if background is not None:
        bg[0, :3] = background.to(bg)
    render, alpha, meta = rasterization(
        means, quats, scales, opacities, features, viewmat[None], K[None], width, height,
        near_plane=near, eps2d=eps2d, sh_degree=None, packed=False, backgrounds=bg, render_mode="RGB",
    )
    render, alpha = render[0], alpha[0, ..., 0]  # [H, W, 7], [H, W]
    radii = meta["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5 returns per-axis radii
        radii = radii.max(dim=-1).values
    return RenderOutput(
        rgb=render[..., :3], alpha=alpha, depth=render[..., 3], normal=render[..., 4:7],
        means2d=_means2d_proxy(meta["means2d"]), radii=radii.int(),
    )
