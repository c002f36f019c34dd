"""NeuSG's three guidance losses between 3D Gaussians and an SDF (pure, vectorised PyTorch).

``L_pt = mean_i |f(p_i)|`` pulls the centres onto the zero level set, ``L_scale = mean_i |min_k s_ik|`` flattens
the Gaussians, ``L_align = mean_i |1 - |n_i . grad f(p_i) / |grad f(p_i)|||`` turns each Gaussian's thinnest axis
``n_i = R(q_i) e_argmin(s_i)`` along the SDF normal.

Gradient routing follows from what requires grad: ``L_pt`` reaches the centres and the SDF; ``L_scale`` only the
scales; ``L_align`` the rotations and the SDF (never the centres, which are detached for it, nor the scales, which
only pick the axis). Callers choose the receiving side by detaching the other (see :mod:`stages.neusg.run`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from stages.gaussians.model import flatness_loss as scale_loss  # L_scale from the activated scales [N, 3]
from stages.gaussians.rasterize import quat_to_rotmat
from stages.sdf.query import SDFFn


def _mean(x: Tensor) -> Tensor:
    """Mean that is 0 (and keeps the graph) for an empty tensor."""
    return x.sum() / max(x.numel(), 1)


def point_loss(sdf: Tensor) -> Tensor:
    """``L_pt`` from the SDF values [N] at the Gaussian centres."""
    return _mean(sdf.abs())


def thin_axis(quats: Tensor, scales: Tensor) -> Tensor:
    """[N, 3] world direction of each Gaussian's smallest-scale axis, ``R(q) e_argmin(s)`` (no gradient to ``s``)."""
    k = scales.detach().argmin(dim=-1)  # [N]
    rot = quat_to_rotmat(quats)  # [N, 3, 3], columns = local axes
    return torch.take_along_dim(rot, k[:, None, None].expand(-1, 3, 1), dim=2)[..., 0]


def align_loss(axes: Tensor, sdf_grad: Tensor) -> Tensor:
    """``L_align`` from unit thin axes [N, 3] and SDF gradients [N, 3] at the centres."""
    normal = sdf_grad / sdf_grad.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    return _mean((1 - (axes * normal).sum(-1).abs()).abs())


@dataclass
class GuidanceLosses:
    """The three unweighted loss terms (scalar tensors)."""

    pt: Tensor
    scale: Tensor
    align: Tensor

    def weighted(self, w_pt: float, w_scale: float, w_align: float) -> Tensor:
        """``w_pt L_pt + w_scale L_scale + w_align L_align`` (terms with weight 0 are left out)."""
        total = self.pt.new_zeros(())
        for w, term in ((w_pt, self.pt), (w_scale, self.scale), (w_align, self.align)):
            if w:
                total = total + w * term
        return total

    def floats(self) -> dict[str, float]:
        return {name: float(getattr(self, name).detach()) for name in ("pt", "scale", "align")}


def guidance_losses(means: Tensor, scales: Tensor, quats: Tensor, sdf_fn: SDFFn) -> GuidanceLosses:
    """``L_pt``, ``L_scale`` and ``L_align`` of Gaussians against an SDF.

    Args:
        means: [N, 3] centres.
        scales: [N, 3] activated (positive) scales.
        quats: [N, 4] rotations, wxyz (any non-zero norm).
        sdf_fn: the SDF (and its gradient) at points. When the centres require grad it is called for the value at
            ``means`` and for the gradient at the detached centres (so ``L_align`` sends them no gradient), else
            once for both.

    Returns:
        The three terms; ``L_pt`` is differentiable w.r.t. the centres and whatever ``sdf_fn`` reads, ``L_scale``
        w.r.t. the scales, ``L_align`` w.r.t. the rotations and the SDF gradient.
    """
    if means.requires_grad:
        f, _ = sdf_fn(means, False)
        _, grad = sdf_fn(means.detach(), True)
    else:
        f, grad = sdf_fn(means, True)
    return GuidanceLosses(point_loss(f), scale_loss(scales), align_loss(thin_axis(quats, scales), grad))
