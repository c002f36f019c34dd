"""Differentiable 3D Gaussian rasterizer (pure PyTorch, CPU and CUDA), graphdeco 3DGS semantics.

``rasterize`` projects Gaussians with EWA splatting (low-pass dilation ``eps2d``), culls them (z > near, footprint on
screen), sorts them by depth and alpha-composites them front to back:
``alpha_i = min(0.99, o_i exp(-d^T S_i^-1 d / 2))``, alphas below 1/255 skipped, stop before T < 1e-4.
Backends: ``torch`` (tiled, custom backward, default), ``reference`` (dense, plain autograd), ``gsplat`` (CUDA).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import torch
from torch import Tensor

from stages.gaussians.raster_dense import composite_dense
from stages.gaussians.raster_project import covariance, project, quat_to_rotmat, thin_axis_normals, view_colors
from stages.gaussians.raster_tiles import composite_tiled

__all__ = ["RenderOutput", "rasterize", "quat_to_rotmat", "covariance", "Backend"]

Backend = Literal["torch", "reference", "gsplat"]


@dataclass
class RenderOutput:
    """Rendered maps of one camera."""

    rgb: Tensor  # [H, W, 3] composited over the background
    alpha: Tensor  # [H, W] accumulated opacity
    depth: Tensor  # [H, W] sum_i w_i z_i (camera z), NOT divided by alpha
    normal: Tensor  # [H, W, 3] sum_i w_i n_i, n_i = thin-axis world normal facing the camera
    means2d: Tensor  # [N, 2] projected centres; retain_grad() called, .grad = screen-space positional gradient
    radii: Tensor  # [N] int32 3-sigma screen radius in pixels, 0 = culled


def rasterize(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz, unnormalised ok
    scales: Tensor,  # [N, 3] positive (activated)
    opacities: Tensor,  # [N] in (0, 1) (activated)
    sh: Tensor,  # [N, K, 3]
    sh_degree: int,
    viewmat: Tensor,  # [4, 4] world -> camera, OpenCV
    K: Tensor,  # [3, 3] pixels
    width: int,
    height: int,
    background: Optional[Tensor] = None,  # [3]
    backend: Backend = "torch",
    near: float = 0.01,
    eps2d: float = 0.3,
) -> RenderOutput:
    """Render RGB, alpha, depth and normal maps of 3D Gaussians.

    Args:
        means: [N, 3] world centres.
        quats: [N, 4] rotations, wxyz.
        scales: [N, 3] standard deviations.
        opacities: [N] opacities.
        sh: [N, K, 3] SH coefficients, K = (max_degree + 1)^2; colour = SH(view dir) + 0.5, clamped at 0.
        sh_degree: degree evaluated (<= max_degree).
        viewmat: [4, 4] world-to-camera (OpenCV: x right, y down, z forward).
        K: [3, 3] intrinsics; pixel (u, v) has its centre at (u + 0.5, v + 0.5).
        width, height: image size in pixels.
        background: [3] colour behind the Gaussians (None = black).
        backend: "torch" (tiled, fast), "reference" (dense), "gsplat" (CUDA tensors + gsplat installed).
        near: near plane on camera z.
        eps2d: low-pass dilation added to the 2D covariance diagonal (pixels^2).

    Returns:
        RenderOutput with [H, W] maps, means2d [N, 2] (grad retained) and radii [N].
    """
    _check_shapes(means, quats, scales, opacities, sh, sh_degree, viewmat, K)
    if backend == "gsplat":
        from stages.gaussians.raster_gsplat import rasterize_gsplat

        return rasterize_gsplat(
            means, quats, scales, opacities, sh, sh_degree, viewmat, K, width, height, background, near, eps2d
        )
    if backend not in ("torch", "reference"):
        raise ValueError(f"unknown rasterizer backend {backend!r}; use 'torch', 'reference' or 'gsplat'")
    viewmat, K = viewmat.to(means), K.to(means)
    proj = project(means, quats, scales, opacities, viewmat, K, width, height, near, eps2d)
    idx = torch.nonzero(proj.visible).squeeze(-1)
    idx = idx[torch.argsort(proj.depths.detach()[idx], stable=True)]  # front to back
    sel = lambda x: x.index_select(0, idx)  # noqa: E731
    m = sel(means)
    features = torch.cat(
        [
            view_colors(sel(sh), sh_degree, m, proj.cam_center),
            sel(proj.depths)[:, None],
            thin_axis_normals(sel(proj.rotmats), sel(scales), m, proj.cam_center),
        ],
        dim=-1,
    )  # [M, 7]
    if backend == "reference":
        feats, alpha = composite_dense(sel(proj.means2d), sel(proj.conics), sel(opacities), features, width, height)
    else:
        feats, alpha = composite_tiled(
            sel(proj.means2d), sel(proj.conics), sel(opacities), features, sel(proj.extent), width, height
        )
    rgb = feats[..., :3]
    if background is not None:
        rgb = rgb + (1.0 - alpha)[..., None] * background.to(rgb)
    return RenderOutput(rgb, alpha, feats[..., 3], feats[..., 4:7], proj.means2d, proj.radii)


def _check_shapes(means, quats, scales, opacities, sh, sh_degree, viewmat, K) -> None:
    """Raise ValueError naming the first argument whose shape does not match the API."""
    n = means.shape[0]
    expected = {
        "means": (means, (n, 3)),
        "quats": (quats, (n, 4)),
        "scales": (scales, (n, 3)),
        "opacities": (opacities, (n,)),
        "viewmat": (viewmat, (4, 4)),
        "K": (K, (3, 3)),
    }
    for name, (x, shape) in expected.items():
        if tuple(x.shape) != shape:
            raise ValueError(f"rasterize: {name} must have shape {list(shape)}, got {list(x.shape)}")
    if sh.dim() != 3 or sh.shape[0] != n or sh.shape[2] != 3 or sh.shape[1] < (sh_degree + 1) ** 2:
        raise ValueError(f"rasterize: sh must be [N, >= (sh_degree + 1)^2, 3], got {list(sh.shape)}")
