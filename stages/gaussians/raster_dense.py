"""Reference compositing: every pixel against every visible Gaussian, plain autograd (simple, slow)."""
from __future__ import annotations

import torch
from torch import Tensor

from stages.gaussians.raster_project import ALPHA_MAX, ALPHA_MIN, T_MIN


def composite_dense(
    means2d: Tensor,  # [M, 2] depth-sorted visible Gaussians
    conics: Tensor,  # [M, 3]
    opacities: Tensor,  # [M]
    features: Tensor,  # [M, C]
    width: int,
    height: int,
    max_elements: int = 1 << 22,
) -> tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of depth-sorted Gaussians, chunked over pixels to bound memory.

    Returns:
        feats [H, W, C] = sum_i w_i f_i and alpha [H, W] = sum_i w_i, with w_i = alpha_i T_i.
    """
    dev, dt = means2d.device, means2d.dtype
    ys, xs = torch.meshgrid(torch.arange(height, device=dev), torch.arange(width, device=dev), indexing="ij")
    pix = torch.stack([xs, ys], dim=-1).reshape(-1, 2).to(dt) + 0.5  # [P, 2]
    step = max(1, max_elements // max(1, means2d.shape[0]))
    feats, alphas = [], []
    for s in range(0, pix.shape[0], step):
        d = pix[s : s + step, None, :] - means2d[None]  # [p, M, 2]
        q = conics[:, 0] * d[..., 0] ** 2 + 2 * conics[:, 1] * d[..., 0] * d[..., 1] + conics[:, 2] * d[..., 1] ** 2
        a = opacities * torch.exp(-0.5 * q)  # [p, M]
        a = torch.where(a >= ALPHA_MIN, a.clamp(max=ALPHA_MAX), torch.zeros_like(a))
        keep = torch.cumprod(1 - a, dim=1).detach() >= T_MIN
        a = a * keep
        T = torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), 1 - a[:, :-1]], dim=1), dim=1)
        w = a * T  # [p, M]
        feats.append(w @ features)
        alphas.append(w.sum(dim=1))
    return torch.cat(feats).reshape(height, width, -1), torch.cat(alphas).reshape(height, width)
