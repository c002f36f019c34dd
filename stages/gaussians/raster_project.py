"""Per-Gaussian part of the rasterizer: 3D covariances, EWA projection, culling, view colours, normals."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from stages.gaussians.sh import eval_sh

ALPHA_MIN = 1.0 / 255.0  # alphas below this are skipped (as in graphdeco 3DGS)
ALPHA_MAX = 0.99  # alpha clamp
T_MIN = 1e-4  # compositing stops before transmittance would fall below this


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices of (unnormalised) quaternions.

    Args:
        quats: [N, 4] quaternions, wxyz order, any non-zero norm.

    Returns:
        [N, 3, 3] rotation matrices.
    """
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=0,
    ).T.reshape(-1, 3, 3)


def covariance(scales: Tensor, quats: Tensor) -> Tensor:
    """World-frame 3D covariances R S S^T R^T.

    Args:
        scales: [N, 3] positive standard deviations along the local axes.
        quats: [N, 4] wxyz rotations.

    Returns:
        [N, 3, 3] covariance matrices.
    """
    M = quat_to_rotmat(quats) * scales.unsqueeze(-2)  # [N, 3, 3] = R S
    return M @ M.transpose(-1, -2)


def thin_axis_normals(rotmats: Tensor, scales: Tensor, means: Tensor, cam_center: Tensor) -> Tensor:
    """Unit direction of each Gaussian's smallest-scale axis, flipped to face the camera.

    Args:
        rotmats: [N, 3, 3] rotations (columns = local axes); scales: [N, 3]; means: [N, 3]; cam_center: [3].

    Returns:
        [N, 3] world-frame unit normals n with n . (cam_center - mean) >= 0.
    """
    k = scales.argmin(dim=-1)  # [N]
    n = torch.take_along_dim(rotmats, k[:, None, None].expand(-1, 3, 1), dim=2).squeeze(-1)  # [N, 3]
    sign = torch.where(((cam_center - means) * n).sum(-1, keepdim=True).detach() < 0, -1.0, 1.0)
    return n * sign.to(n.dtype)


def view_colors(sh: Tensor, sh_degree: int, means: Tensor, cam_center: Tensor) -> Tensor:
    """3DGS colours: SH evaluated in the direction camera -> Gaussian, + 0.5, clamped at 0.

    Args:
        sh: [N, K, 3]; means: [N, 3]; cam_center: [3].

    Returns:
        [N, 3] colours.
    """
    dirs = torch.nn.functional.normalize(means - cam_center, dim=-1)
    return (eval_sh(sh_degree, sh, dirs) + 0.5).clamp(min=0)


@dataclass
class Projection:
    """Screen-space Gaussians of one camera (all N, culled ones included)."""

    means2d: Tensor  # [N, 2] pixel coordinates of the projected centres
    conics: Tensor  # [N, 3] (a, b, c) of the inverse 2D covariance [[a, b], [b, c]]
    depths: Tensor  # [N] camera-space z
    rotmats: Tensor  # [N, 3, 3] world rotations of the Gaussians
    cam_center: Tensor  # [3] camera centre in world coordinates
    extent: Tensor  # [N, 2] half sizes (x, y) in pixels of the footprint where alpha can reach 1/255 (no grad)
    radii: Tensor  # [N] int32 3-sigma screen radius, 0 = culled
    visible: Tensor  # [N] bool, inside the frustum and touching at least one pixel centre


def pixel_range(means2d: Tensor, extent: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """Inclusive integer pixel ranges whose centres (u + 0.5) can lie inside each footprint.

    Returns:
        lo, hi: [N, 2] first / last pixel index (x, y), clamped to the image; empty where lo > hi.
    """
    size = torch.tensor([width - 1, height - 1], device=means2d.device)
    lo = torch.ceil(means2d - extent - 0.5).clamp(min=0).long()
    lo = torch.minimum(lo, size + 1)
    hi = torch.floor(means2d + extent - 0.5).clamp(min=-1).long()
    hi = torch.minimum(hi, size)
    return lo, hi


def project(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    viewmat: Tensor,  # [4, 4]
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    near: float,
    eps2d: float,
) -> Projection:
    """EWA-project Gaussians into a pinhole camera (graphdeco / gsplat conventions).

    The 2D covariance is J W Sigma W^T J^T + eps2d I (low-pass dilation), with the Jacobian's x/z and y/z clamped
    to 1.3x the field of view as in 3DGS. A Gaussian is visible when z > near and its footprint -- the ellipse where
    o * exp(-q / 2) >= 1/255, i.e. q <= 2 ln(255 o) -- covers at least one pixel centre. Every pixel outside that
    ellipse gets alpha < 1/255 and is skipped anyway, so tiled and dense compositing agree exactly.
    """
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    p = means @ R.T + t  # [N, 3] camera frame
    z = p[:, 2]
    in_front = z > near
    zs = torch.where(in_front, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    means2d = torch.stack([fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy], dim=-1)  # [N, 2]
    if means2d.requires_grad:
        means2d.retain_grad()

    # Jacobian of the perspective map, with the x/z, y/z clamp of 3DGS
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = zs * torch.clamp(p[:, 0] / zs, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = zs * torch.clamp(p[:, 1] / zs, -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / zs**2, zero, fy / zs, -fy * ty / zs**2]).T.reshape(-1, 2, 3)
    rotmats = quat_to_rotmat(quats)
    M = (J @ R) @ (rotmats * scales.unsqueeze(-2))  # [N, 2, 3] = J W R S
    sa = (M[:, 0] * M[:, 0]).sum(-1) + eps2d  # 2D covariance J W Sigma W^T J^T + eps2d I
    sb = (M[:, 0] * M[:, 1]).sum(-1)
    sc = (M[:, 1] * M[:, 1]).sum(-1) + eps2d
    det = sa * sc - sb * sb
    conics = torch.stack([sc / det, -sb / det, sa / det], dim=-1)  # [N, 3]

    with torch.no_grad():
        tau = 2.0 * torch.log(255.0 * opacities.clamp(min=1e-12))  # footprint q <= tau
        tau = tau.clamp(min=0)
        extent = torch.stack([torch.sqrt(tau * sa), torch.sqrt(tau * sc)], dim=-1)  # [N, 2]
        lo, hi = pixel_range(means2d.detach(), extent, width, height)
        visible = in_front & (opacities > ALPHA_MIN) & (lo <= hi).all(dim=-1)
        lam = 0.5 * (sa + sc) + torch.sqrt((0.25 * (sa - sc) ** 2 + sb * sb).clamp(min=0))
        radii = torch.where(visible, torch.ceil(3.0 * torch.sqrt(lam)), torch.zeros_like(lam)).int()

    return Projection(means2d, conics, z, rotmats, -R.T @ t, extent, radii, visible)
