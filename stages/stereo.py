"""StereoPoints: dense multi-view-stereo points of the training views, with their *known* cameras.

Plane sweep (Collins 1996) per training view: fronto-parallel and tilted planes (Gallup et al. 2007), uniform in
inverse depth over the scene's bounding box, each source view warped onto every plane, zero-mean normalised
cross-correlation (NCC) over a square window, averaged over the best few of the nearest source views (a source that
is occluded there or sees the surface at a grazing angle is left out, as in COLMAP's view selection). Each normal's
cost volume is aggregated by semi-global matching (Hirschmueller 2008) along the 4 image axes, so repeated texture
(roof tiles) and weak texture take the plane of their surroundings rather than a lone best match; the best plane
per pixel is refined by a parabola through its neighbours. Depths are kept where the NCC at that plane is high
enough, where the window lies inside the mask (when there is one), and where at least ``min_consistent`` other
views' depth maps agree (forward-backward reprojection, the geometric check of COLMAP's fusion). The fused points
anchor the coarse SDF (``coarse_sdf.anchor_points: stereo``) where a few hundred SfM points are too sparse to:
textured walls are matched densely, uniform areas stay empty. Pure PyTorch: runs on CPU and CUDA.

Writes into ``out_dir``::

    points3D.ply      xyz + rgb (uint8) of every kept depth pixel (possibly empty)
    observations.npz  (point, camera centre) for the reference and the agreeing views of every point
    depth/<view>.npy  [H, W] float32 depth along the camera's z axis per training view, 0 where none was kept
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from stages import logger
from stages.common import InputError, ProgressFn, no_progress, track
from stages.scene.model import Scene, View
from stages.sparse import write_observations, write_point_cloud


@dataclass
class StereoConfig:
    """StereoPoints settings (plane-sweep stereo + geometric-consistency fusion)."""

    depth_planes: int = 192  # planes per view and normal, uniform in inverse depth over the scene bbox
    slants: int = 4  # tilted plane normals swept besides the fronto-parallel one (0: fronto-parallel only)
    slant_angle: float = 40.0  # degrees between the tilted normals and the optical axis
    window: int = 7  # NCC window side in pixels (odd)
    sources: int = 4  # source views per reference view: those with the closest viewing direction
    best_sources: int = 2  # average only the best this many sources' NCC per pixel and plane (0: all of them)
    max_source_angle: float = 90.0  # degrees; views whose optical axis is further from the reference's are not used
    min_ncc: float = 0.3  # minimum mean NCC (over the best sources) at the chosen plane for a depth to be kept
    min_consistent: int = 1  # other views whose depth maps must agree with a kept depth
    max_reproj_error: float = 1.5  # forward-backward reprojection error (pixels) of an agreeing view
    max_depth_error: float = 0.01  # relative depth difference of an agreeing view
    smooth_small: float = 0.1  # semi-global matching: penalty (in 1 - NCC) for a one-plane step between neighbours
    smooth_large: float = 1.0  # ... and for a larger jump (0: no aggregation, each pixel takes its own best plane)
    plane_chunk: int = 16  # planes warped at once (memory: chunk x H x W floats per buffer)


@dataclass
class StereoResult:
    """Key figures of a StereoPoints run."""

    num_points: int  # points in points3D.ply
    num_observations: int  # (point, camera) pairs in observations.npz
    num_views: int  # training views with a depth map
    coverage: float  # mean share of the (masked) pixels of a view that kept a depth
    mean_ncc: float  # mean NCC of the kept depths
    status: str  # "ok" or why the point cloud is empty


def gray(rgb: np.ndarray, device: torch.device) -> Tensor:
    """[1, 1, H, W] grey image in [0, 1] of an RGB image [H, W, 3]."""
    rgb_t = torch.as_tensor(rgb, device=device)
    return (rgb_t @ torch.tensor([0.299, 0.587, 0.114], device=device))[None, None]


def axis_angle(a: View, b: View) -> float:
    """Angle in degrees between the optical axes of two views."""
    za, zb = a.c2w[:3, 2], b.c2w[:3, 2]
    return float(np.degrees(np.arccos(np.clip(za @ zb / np.linalg.norm(za) / np.linalg.norm(zb), -1, 1))))


def select_sources(views: list[View], r: int, cfg: StereoConfig) -> list[int]:
    """Indices of the source views of view ``r``: the ``cfg.sources`` closest viewing directions within the limit."""
    angles = {j: axis_angle(views[r], v) for j, v in enumerate(views) if j != r}
    near = sorted((a, j) for j, a in angles.items() if a <= cfg.max_source_angle)
    return [j for _, j in near[: cfg.sources]]


def depth_range(view: View, bbox: np.ndarray) -> tuple[float, float]:
    """Near and far depth of the bbox corners in front of the camera (near clamped to 1 % of far)."""
    corners = np.array(np.meshgrid(*np.asarray(bbox).T)).reshape(3, -1).T  # [8, 3]
    _, z = view.project(corners)
    far = float(z.max())
    if far <= 0:
        raise InputError(view.image, "the scene's bounding box is behind this camera")
    return max(float(z.min()), 0.01 * far), far


def window_mean(x: Tensor, window: int) -> Tensor:
    """Mean over a ``window`` x ``window`` neighbourhood of [N, 1, H, W] (border windows shrink)."""
    return F.avg_pool2d(x, window, 1, window // 2, count_include_pad=False)


def erode(mask: Tensor, window: int) -> Tensor:
    """[H, W] bool: pixels whose whole ``window`` x ``window`` neighbourhood is in ``mask`` [H, W]."""
    outside = (~mask).float()[None, None]
    return F.max_pool2d(outside, window, 1, window // 2)[0, 0] == 0


def pixel_centres(view: View, device: torch.device) -> Tensor:
    """[H * W, 2] float64 pixel-centre coordinates (x, y), row-major."""
    v, u = torch.meshgrid(torch.arange(view.height, device=device), torch.arange(view.width, device=device),
                          indexing="ij")  # fmt: skip
    return torch.stack([u, v], -1).reshape(-1, 2).double() + 0.5


def pixel_rays(view: View, device: torch.device) -> Tensor:
    """[H * W, 3] camera-frame directions through the pixel centres with z = 1."""
    pix = pixel_centres(view, device)
    pix = torch.cat([pix, torch.ones_like(pix[:, :1])], -1)
    return pix @ torch.as_tensor(np.linalg.inv(view.K), device=device).T


def project(view: View, points: Tensor) -> tuple[Tensor, Tensor]:
    """Pixels [N, 2] and depths [N] of world points [N, 3] (float64)."""
    P = torch.as_tensor(view.K @ view.w2c[:3], device=points.device)
    uvz = points @ P[:, :3].T + P[:, 3]
    return uvz[:, :2] / uvz[:, 2:].clamp(min=1e-9), uvz[:, 2]


def to_grid(xyz: Tensor, view: View) -> tuple[Tensor, Tensor]:
    """Normalised ``grid_sample`` coordinates [..., 2] of projected points [..., 3] (pixel frame, homogeneous) and
    whether each lies in the frame in front of the camera [...]."""
    z = xyz[..., 2:]
    uv = xyz[..., :2] / z.clamp(min=1e-9)
    size = torch.tensor([view.width, view.height], device=xyz.device, dtype=xyz.dtype)
    grid = 2 * uv / size - 1
    return grid, (z[..., 0] > 0) & (grid.abs() < 1).all(-1)


def sweep_normals(cfg: StereoConfig) -> Tensor:
    """[N, 3] plane normals in the reference camera frame: fronto-parallel (0, 0, 1), then ``cfg.slants``
    directions tilted by ``cfg.slant_angle`` (Gallup et al., CVPR 2007: sweeping along the surfaces' own normals
    keeps the NCC window on one plane for walls and roofs seen obliquely)."""
    normals = [[0.0, 0.0, 1.0]]
    tilt = np.radians(cfg.slant_angle)
    for phi in np.arange(cfg.slants) * 2 * np.pi / max(cfg.slants, 1):
        normals.append([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.cos(tilt)])
    return torch.tensor(normals, dtype=torch.float64)


def scanline(cost: Tensor, small: float, large: float) -> Tensor:
    """Semi-global aggregation of a cost volume [N, D, M] along its first axis (one scanline direction).

    ``L(p, d) = C(p, d) + min(L(p-1, d), L(p-1, d +- 1) + small, min_k L(p-1, k) + large) - min_k L(p-1, k)``
    (Hirschmueller, PAMI 2008), with the planes ``d`` of the sweep as the labels.
    """
    out = torch.empty_like(cost)
    prev = out[0] = cost[0]
    inf = torch.full_like(prev[:1], float("inf"))
    for i in range(1, len(cost)):
        low = prev.min(0, keepdim=True).values  # [1, M]
        step = torch.minimum(torch.cat([prev[1:], inf]), torch.cat([inf, prev[:-1]])) + small
        prev = out[i] = cost[i] + torch.minimum(torch.minimum(prev, step), low + large) - low
    return out


def semi_global(cost: Tensor, small: float, large: float) -> Tensor:
    """Cost volume [D, H, W] aggregated along the 4 image axes' scanlines (mean of the 4 paths), which favours
    neighbours on the same plane: repeated roof tiles and weak texture take the plane of their surroundings."""
    rows = cost.permute(2, 0, 1)  # [W, D, H]: scan along x
    cols = cost.permute(1, 0, 2)  # [H, D, W]: scan along y
    total = scanline(rows, small, large) + scanline(rows.flip(0), small, large).flip(0)
    total = total.permute(1, 2, 0)  # [D, H, W]
    total = total + (scanline(cols, small, large) + scanline(cols.flip(0), small, large).flip(0)).permute(1, 0, 2)
    return total / 4


def plane_sweep(views: list[View], r: int, sources: list[int], images: list[Tensor], bbox: np.ndarray,
                cfg: StereoConfig) -> tuple[Tensor, Tensor]:  # fmt: skip
    """Depth [H, W] and its mean NCC [H, W] of view ``r`` by sweeping planes through the ``sources``.

    Planes of each normal are placed where they cross the optical axis, uniform in inverse depth from the bbox's
    near to far depth; the best (normal, plane) per pixel wins.
    """
    ref, device = views[r], images[r].device
    near, far = depth_range(ref, bbox)
    inv = torch.linspace(1 / near, 1 / far, cfg.depth_planes, dtype=torch.float64, device=device)  # [D]
    h, w = ref.height, ref.width
    rays = pixel_rays(ref, device)  # [HW, 3]
    c2w = torch.as_tensor(ref.c2w, device=device)
    mean_r = window_mean(images[r], cfg.window)
    var_r = window_mean(images[r] ** 2, cfg.window) - mean_r**2
    warps = []  # per source: ray directions and origin offset in its pixel frame
    for j in sources:
        P = torch.as_tensor(views[j].K @ views[j].w2c[:3], device=device) @ c2w  # [3, 4] reference camera -> pixels
        warps.append((rays @ P[:, :3].T, P[:, 3]))
    step = (inv[1] - inv[0]) if len(inv) > 1 else inv[0] * 0  # inverse-depth spacing of the planes
    best = torch.full((h * w,), -2.0, device=device)  # score of the best plane so far
    best_ncc = torch.full((h * w,), -1.0, device=device)  # its NCC
    best_depth = torch.zeros(h * w, dtype=torch.float64, device=device)
    for normal in sweep_normals(cfg).to(device):
        facing = rays @ normal  # [HW]
        scale = torch.where(facing > 0.25 * normal[2], normal[2] / facing, torch.zeros_like(facing))  # depth / plane
        ncc = torch.full((cfg.depth_planes, h * w), -1.0, device=device)  # [D, HW] mean NCC of every plane
        for k0 in range(0, cfg.depth_planes, cfg.plane_chunk):
            depth = scale[None] / inv[k0: k0 + cfg.plane_chunk, None]  # [d, HW] depth of the planes at each pixel
            per_source = []  # [d, HW] NCC of each source
            in_range = ((depth > 0.9 * near) & (depth < 1.1 * far)).view(-1, 1, h, w)
            for j, (a, b) in zip(sources, warps):
                grid, valid = to_grid(a[None] * depth[..., None] + b, views[j])  # [d, HW, 2], [d, HW]
                src = F.grid_sample(images[j].expand(len(depth), -1, -1, -1), grid.float().view(-1, h, w, 2),
                                    align_corners=False)  # fmt: skip
                mean_s = window_mean(src, cfg.window)
                var_s = window_mean(src**2, cfg.window) - mean_s**2
                cov = window_mean(src * images[r], cfg.window) - mean_s * mean_r
                score = cov / (var_s * var_r).clamp(min=1e-10).sqrt()
                ok = valid.view(-1, 1, h, w) & in_range & (var_s > 1e-5) & (var_r > 1e-5)
                per_source.append(torch.where(ok, score, torch.full_like(score, -1.0)).view(len(depth), -1))
            stacked = torch.stack(per_source)  # [S, d, HW]
            if 0 < cfg.best_sources < len(sources):
                stacked = stacked.topk(cfg.best_sources, dim=0).values
            ncc[k0: k0 + len(depth)] = stacked.mean(0)
        score = ncc
        if cfg.smooth_large > 0:
            score = -semi_global(1 - ncc.view(-1, h, w), cfg.smooth_small, cfg.smooth_large).view_as(ncc)
        top, idx = score.max(0)
        padded = F.pad(score[None, None], (0, 0, 1, 1), mode="reflect")[0, 0]  # [D + 2, HW]: flat past the ends
        c0, c1, c2 = (padded.gather(0, (idx + o)[None])[0] for o in (0, 1, 2))  # planes i-1, i, i+1
        curve = c0 - 2 * c1 + c2
        offset = torch.where(curve < -1e-6, 0.5 * (c0 - c2) / curve, torch.zeros_like(curve)).clamp(-0.5, 0.5)
        better = (top > best) & (scale > 0)
        best = torch.where(better, top, best)
        best_ncc = torch.where(better, ncc.gather(0, idx[None])[0], best_ncc)
        best_depth = torch.where(better, scale / (inv[idx] + offset.double() * step), best_depth)
    return best_depth.float().view(h, w), best_ncc.view(h, w)


def backproject(view: View, depth: Tensor) -> Tensor:
    """[H * W, 3] world points of a depth map [H, W] (z depth at the pixel centres)."""
    rays = pixel_rays(view, depth.device) * depth.reshape(-1, 1).double()
    c2w = torch.as_tensor(view.c2w, device=depth.device)
    return rays @ c2w[:3, :3].T + c2w[:3, 3]


def agreeing_views(views: list[View], depths: list[Tensor], r: int, cfg: StereoConfig) -> Tensor:
    """[V, H * W] bool: view ``j``'s depth map agrees with view ``r``'s depth at each pixel (row ``r`` is False).

    A pixel's point is projected into view ``j``, the depth ``j`` holds there is lifted back to a point, and that
    point is projected back into view ``r``: it agrees when it lands within ``max_reproj_error`` pixels of where it
    started, at a depth within ``max_depth_error`` of the pixel's.
    """
    ref = views[r]
    ref_depth = depths[r].reshape(-1).double()  # [HW]
    points = backproject(ref, depths[r])  # [HW, 3]
    pix = pixel_centres(ref, points.device)  # [HW, 2]
    agree = torch.zeros(len(views), len(points), dtype=torch.bool, device=points.device)
    for j, view in enumerate(views):
        if j == r:
            continue
        uv, z = project(view, points)
        col, row = uv[:, 0].floor().long(), uv[:, 1].floor().long()  # the pixel the point falls in
        inside = (z > 0) & (col >= 0) & (col < view.width) & (row >= 0) & (row < view.height)
        at = row.clamp(0, view.height - 1) * view.width + col.clamp(0, view.width - 1)  # [HW] flat pixel in view j
        back_uv, back_z = project(ref, backproject(view, depths[j])[at])
        err = (back_uv - pix).norm(dim=-1)
        rel = (back_z - ref_depth).abs() / ref_depth.clamp(min=1e-9)
        seen = depths[j].reshape(-1)[at] > 0
        agree[j] = inside & seen & (err < cfg.max_reproj_error) & (rel < cfg.max_depth_error)
    return agree


def run_stereo_points(
    scene_dir: Path,
    cfg: StereoConfig,
    out_dir: Path,
    progress: ProgressFn = no_progress,
    device: Optional[torch.device] = None,
) -> StereoResult:
    """Dense stereo points of a prepared scene's training views.

    Args:
        scene_dir: prepared scene folder (``scene.json``); its training views (and masks, when present) are used.
        cfg: StereoPoints settings.
        out_dir: existing, empty output folder.
        progress: progress callback.
        device: torch device (default CPU).

    Returns:
        key figures; ``num_points == 0`` (with an empty but valid ``points3D.ply``) when nothing matched.
    """
    if cfg.window < 3 or cfg.window % 2 == 0:
        raise ValueError(f"stereo.window must be an odd number >= 3, not {cfg.window}")
    device = device or torch.device("cpu")
    scene = Scene.load(scene_dir)
    views = scene.train_views
    if len(views) < 2:
        raise InputError(Path(scene_dir) / "scene.json", f"stereo needs at least 2 training views, not {len(views)}")
    out_dir = Path(out_dir)
    (out_dir / "depth").mkdir(exist_ok=True)
    colours = [v.load_rgb() for v in views]  # [H, W, 3] each
    images = [gray(c, device) for c in colours]
    masks = [torch.as_tensor(v.load_mask(), device=device) if v.mask else None for v in views]
    depths, scores = [], []
    for r in track(range(len(views)), len(views), "plane sweep", lambda f, m: progress(0.9 * f, m), eta=True):
        sources = select_sources(views, r, cfg)
        if not sources:
            logger.warning("stereo: no source view within %g degrees of %s", cfg.max_source_angle, views[r].name)
            depths.append(torch.zeros(views[r].height, views[r].width, device=device))
            scores.append(torch.full_like(depths[-1], -1.0))
            continue
        depth, score = plane_sweep(views, r, sources, images, scene.bbox, cfg)
        keep = score >= cfg.min_ncc
        if masks[r] is not None:  # the whole window on the object: a window across the silhouette matches the
            keep &= erode(masks[r], cfg.window)  # outline, which is not a surface point on a curved object
        depths.append(torch.where(keep, depth, torch.zeros_like(depth)))
        scores.append(score)
    progress(0.9, "fusion")
    xyz, rgb, ends, centres, coverage, kept_ncc = [], [], [], [], [], []
    for r, view in enumerate(views):
        agree = agreeing_views(views, depths, r, cfg)  # [V, HW]
        keep = (depths[r].reshape(-1) > 0) & (agree.sum(0) >= cfg.min_consistent)
        final = torch.where(keep.view_as(depths[r]), depths[r], torch.zeros_like(depths[r]))
        np.save(out_dir / "depth" / f"{view.name}.npy", final.cpu().numpy().astype(np.float32))
        area = masks[r].sum() if masks[r] is not None else torch.tensor(keep.numel())
        coverage.append(float(keep.sum()) / max(float(area), 1.0))
        points = backproject(view, depths[r])[keep].cpu().numpy()  # [N, 3]
        xyz.append(points)
        rgb.append((colours[r].reshape(-1, 3)[keep.cpu().numpy()] * 255).round().astype(np.uint8))
        kept_ncc.append(scores[r].reshape(-1)[keep].cpu().numpy())
        agree[r] = True  # the reference view observed every one of its points
        for j, seen in enumerate(agree[:, keep].cpu().numpy()):
            ends.append(points[seen])
            centres.append(np.broadcast_to(views[j].center, (int(seen.sum()), 3)))
    xyz_all, ends_all = np.concatenate(xyz), np.concatenate(ends)
    write_point_cloud(out_dir / "points3D.ply", xyz_all, np.concatenate(rgb))
    write_observations(out_dir / "observations.npz", ends_all, np.concatenate(centres))
    status = "ok" if len(xyz_all) else "no depth passed the NCC and consistency checks"
    if not len(xyz_all):
        logger.warning("StereoPoints on %s: %s; writing an empty point cloud", scene.name, status)
    ncc = np.concatenate(kept_ncc)
    progress(1.0, f"{len(xyz_all)} stereo points")
    return StereoResult(
        num_points=int(len(xyz_all)),
        num_observations=int(len(ends_all)),
        num_views=len(views),
        coverage=float(np.mean(coverage)),
        mean_ncc=float(ncc.mean()) if len(ncc) else 0.0,
        status=status,
    )
