"""Real spherical harmonics up to degree 3, in the convention of graphdeco 3DGS (``utils/sh_utils.py``)."""
from __future__ import annotations

import torch
from torch import Tensor

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)
MAX_SH_DEGREE = 3


def num_sh_bases(degree: int) -> int:
    """Number of SH coefficients per colour channel for ``degree``: (degree + 1)^2."""
    return (degree + 1) ** 2


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """SH basis functions evaluated at unit directions.

    Args:
        degree: SH degree in [0, 3].
        dirs: [N, 3] unit directions.

    Returns:
        [N, (degree + 1)^2] basis values (graphdeco sign convention).
    """
    if not 0 <= degree <= MAX_SH_DEGREE:
        raise ValueError(f"SH degree must be in [0, {MAX_SH_DEGREE}], got {degree}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree > 0:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree > 1:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        out += [
            C2[0] * xy,
            C2[1] * yz,
            C2[2] * (2.0 * zz - xx - yy),
            C2[3] * xz,
            C2[4] * (xx - yy),
        ]
    if degree > 2:
        out += [
            C3[0] * y * (3.0 * xx - yy),
            C3[1] * xy * z,
            C3[2] * y * (4.0 * zz - xx - yy),
            C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            C3[4] * x * (4.0 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3.0 * yy),
        ]
    return torch.stack(out, dim=0).T  # stacking along dim 0 is much faster than along -1 on CPU


def eval_sh(degree: int, sh: Tensor, dirs: Tensor) -> Tensor:
    """Evaluate SH colours (the raw sum, without the +0.5 offset of 3DGS).

    Args:
        degree: SH degree to evaluate, at most the degree stored in ``sh``.
        sh: [N, K, 3] coefficients, K >= (degree + 1)^2; higher bands are ignored.
        dirs: [N, 3] unit viewing directions.

    Returns:
        [N, 3] sum_k basis_k(dirs) * sh[:, k].
    """
    nb = num_sh_bases(degree)
    if sh.shape[-2] < nb:
        raise ValueError(f"SH degree {degree} needs {nb} coefficients, got {sh.shape[-2]}")
    return _Contract.apply(sh_basis(degree, dirs), sh[:, :nb])


class _Contract(torch.autograd.Function):
    """sum_k basis[n, k] sh[n, k, c] with a backward that avoids autograd's slow tiny-bmm transposes."""

    @staticmethod
    def forward(ctx, basis: Tensor, sh: Tensor) -> Tensor:  # [N, B], [N, B, 3] -> [N, 3]
        ctx.save_for_backward(basis, sh)
        return torch.bmm(basis.unsqueeze(1), sh).squeeze(1)

    @staticmethod
    def backward(ctx, grad: Tensor):
        basis, sh = ctx.saved_tensors
        d_basis = torch.bmm(sh, grad.unsqueeze(-1)).squeeze(-1) if ctx.needs_input_grad[0] else None
        d_sh = basis.unsqueeze(-1) * grad.unsqueeze(1) if ctx.needs_input_grad[1] else None
        return d_basis, d_sh


def RGB2SH(rgb: Tensor) -> Tensor:
    """DC coefficient whose colour (C0 * sh + 0.5) equals ``rgb``."""
    return (rgb - 0.5) / C0


def SH2RGB(sh: Tensor) -> Tensor:
    """Colour of a DC coefficient: C0 * sh + 0.5."""
    return sh * C0 + 0.5
