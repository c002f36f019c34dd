"""NeuS-style volume rendering of a dense SDF grid: RGB, depth, normals and opacity for rays or whole views.

Rays are marched with a fixed step inside the grid; samples outside the near-surface occupancy are never created.
A cheap first pass (8 corners, analytic gradient, no autograd) gives every sample's NeuS alpha and weight; samples
whose weight is below ``weight_threshold`` are dropped, and only the rest are evaluated with the full stencil
(56-point central-difference gradients, or the 8-corner analytic one), colour network and autograd. Dropped samples keep their first-pass alpha in the
transmittance, so the compositing stays exact up to the dropped weights.

Each sample stands for the ray section of one step centred on it; its opacity needs the SDF at the section's two ends.
``section: sampled`` (default) interpolates the grid there, so consecutive sections share their ends and a ray's
transmittance is exactly the NeuS integral of the interpolated grid. ``extrapolated`` (NeuS's formula) extends the
sample's value with its gradient instead: on a grid the central-difference gradient is not the derivative of the
trilinear values, the sections then overlap or leave gaps, and training drifts (see the README).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Literal, Optional

import numpy as np
import torch

from stages.scene.model import View
from stages.sdf import grid as G
from stages.sdf.model import SDFModel

# gather(idx [N, K]) -> (sdf values [N, K], feature rows of the 8 cell corners [N, 8, C]); K = 56 or 8
Gather = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
GradientMode = Literal["central", "trilinear"]
SectionMode = Literal["extrapolated", "sampled"]


@dataclass
class RenderSettings:
    """How rays are marched and composited."""

    step: float  # marching step in normalised units
    background: torch.Tensor  # [3] colour behind the object
    weight_threshold: float = 1e-4  # samples with a lower weight are skipped
    jitter: bool = False  # random offset of the first sample per ray (training) instead of half a step
    gradient: GradientMode = "central"  # SDF gradient: central differences (56-point stencil) or trilinear (8)
    section: SectionMode = "sampled"  # SDF at a section's ends: sampled from the grid | extrapolated (NeuS)


@dataclass
class Samples:
    """Packed samples, sorted by ray then depth."""

    ray_id: torch.Tensor  # [N] long
    t: torch.Tensor  # [N] distance along the (unit) ray
    points: torch.Tensor  # [N, 3]


def dense_gather(model: SDFModel) -> Gather:
    """Gather straight from the model's full tables (evaluation; differentiable if the tables require grad)."""

    def gather(idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return G.gather(model.sdf[:, 0], idx), G.gather(model.features, idx[:, :8])

    return gather


def ray_box(origins: torch.Tensor, dirs: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """Slab intersection of rays [R, 3] with the box [lo, hi]; returns t_near [R] (>= 0), t_far [R]."""
    inv = 1.0 / torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    t0, t1 = (lo - origins) * inv, (hi - origins) * inv
    t_near = torch.minimum(t0, t1).amax(-1).clamp(min=0)
    t_far = torch.maximum(t0, t1).amin(-1)
    return t_near, t_far


def march(
    model: SDFModel,
    origins: torch.Tensor,  # [R, 3]
    dirs: torch.Tensor,  # [R, 3] unit
    step: float,
    occupancy: Optional[torch.Tensor],  # [V] bool or None
    jitter: bool,
    generator: Optional[torch.Generator] = None,
) -> Samples:
    """Regular samples along the rays inside the grid, kept only where the occupancy grid is set."""
    geom = model.geom
    box = origins.new_tensor(G.margin_box(geom))
    t_near, t_far = ray_box(origins, dirs, box[0] + 1e-4 * geom.voxel_size, box[1] - 1e-4 * geom.voxel_size)
    hit = t_far > t_near
    empty = Samples(origins.new_zeros(0, dtype=torch.long), origins.new_zeros(0), origins.new_zeros(0, 3))
    if not hit.any():
        return empty
    n_steps = int(math.ceil(float((t_far - t_near)[hit].max()) / step))
    if jitter:
        offset = torch.rand(len(origins), 1, device=origins.device, generator=generator, dtype=origins.dtype)
    else:
        offset = torch.full((len(origins), 1), 0.5, device=origins.device, dtype=origins.dtype)
    t = t_near[:, None] + (torch.arange(n_steps, device=origins.device, dtype=origins.dtype) + offset) * step
    valid = (t < t_far[:, None]) & hit[:, None]  # [R, K]
    ray_id, k = valid.nonzero(as_tuple=True)
    t = t[ray_id, k]
    pts = origins[ray_id] + dirs[ray_id] * t[:, None]
    if occupancy is not None:
        g = ((pts - pts.new_tensor(geom.origin)) / geom.voxel_size).round().long()
        keep = occupancy[(g * torch.tensor(geom.strides, device=g.device)).sum(-1)]
        ray_id, t, pts = ray_id[keep], t[keep], pts[keep]
    if len(ray_id) == 0:
        return empty
    return Samples(ray_id, t, pts)


def neus_alpha(sdf: torch.Tensor, grad: torch.Tensor, dirs: torch.Tensor, step: float, inv_s: float) -> torch.Tensor:
    """NeuS discrete opacity of a section of length ``step`` centred on each sample.

    The SDF at both section ends is extrapolated along the ray with the (annealed) directional derivative
    ``-relu(-d . grad f)``, then ``alpha = (Phi(s f_prev) - Phi(s f_next)) / Phi(s f_prev)`` clipped to [0, 1].
    """
    cos = -torch.relu(-(dirs * grad).sum(-1))  # [N]
    return section_alpha(sdf - cos * step * 0.5, sdf + cos * step * 0.5, inv_s)


def section_alpha(sdf_prev: torch.Tensor, sdf_next: torch.Tensor, inv_s: float) -> torch.Tensor:
    """NeuS opacity ``(Phi(s f_prev) - Phi(s f_next)) / Phi(s f_prev)`` in [0, 1] of sections with SDF values [N] at
    their ends. With the grid's own values at the ends (``section: sampled``) consecutive sections share them, so a
    ray's transmittance telescopes to ``Phi(s f_last) / Phi(s f_first)`` wherever the SDF falls along it."""
    prev_cdf, next_cdf = torch.sigmoid(sdf_prev * inv_s), torch.sigmoid(sdf_next * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


def composite_weights(alpha: torch.Tensor, ray_id: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Front-to-back weights ``alpha_i * prod_{j<i} (1 - alpha_j)`` of packed samples sorted by ray; [N]."""
    log_t = torch.log1p(-alpha.clamp(max=1 - 1e-6)).double()  # [N]
    csum = torch.cumsum(log_t, 0)
    excl = csum - log_t  # exclusive cumulative sum over all samples
    counts = torch.bincount(ray_id, minlength=n_rays)
    first = torch.cumsum(counts, 0) - counts  # [R] index of each ray's first sample
    trans = torch.exp(excl - excl[first[ray_id]]).to(alpha.dtype)
    return alpha * trans


def _segment_sum(values: torch.Tensor, ray_id: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Per-ray sums of packed values [N, D] -> [R, D]."""
    out = values.new_zeros(n_rays, values.shape[1])
    return out.index_add(0, ray_id, values)


def render_rays(
    model: SDFModel,
    origins: torch.Tensor,  # [R, 3]
    dirs: torch.Tensor,  # [R, 3] unit
    settings: RenderSettings,
    occupancy: Optional[torch.Tensor] = None,  # [V] bool, None = every grid point
    gather: Optional[Gather] = None,
    generator: Optional[torch.Generator] = None,
) -> dict[str, torch.Tensor]:
    """Volume-render rays through the SDF model.

    Returns per ray ``rgb`` [R, 3] (over the background), ``acc`` [R] opacity, ``depth`` [R] expected distance
    along the ray (normalised by the opacity), ``normal`` [R, 3] weighted world-space normal (unnormalised),
    ``rgb_geo`` [R, 3] for the dual colour model; per evaluated sample ``grad`` [M, 3] and ``weights`` [M].
    """
    gather = gather or dense_gather(model)
    n_rays = len(origins)
    geom = model.geom
    s = march(model, origins, dirs, settings.step, occupancy, settings.jitter, generator)
    sdirs = dirs[s.ray_id]

    # pass 1: cheap alpha of every sample (no autograd), to find the ones that matter
    with torch.no_grad():
        cells = G.lookup(geom, s.points)
        idx8 = G.stencil_indices(geom, cells, with_gradient=False)
        sdf1, grad1 = G.interpolate_sdf_analytic(G.gather(model.sdf[:, 0], idx8), cells, geom.voxel_size)
        alpha1 = neus_alpha(sdf1, grad1, sdirs, settings.step, model.inv_s)
        keep = composite_weights(alpha1, s.ray_id, n_rays) > settings.weight_threshold
        kept = keep.nonzero().squeeze(1)

    # pass 2: the kept samples, full stencil, colour network, autograd
    pts, kdirs, cells = s.points[kept], sdirs[kept], cells[kept]
    central = settings.gradient == "central"
    idx = G.stencil_indices(geom, cells, with_gradient=central)  # [M, 56 | 8], the sample's cell corners first
    n_own = idx.shape[1]
    if settings.section == "sampled":  # the 8 corners of each section end's cell follow
        ends = [G.lookup(geom, pts + sign * 0.5 * settings.step * kdirs) for sign in (-1, 1)]
        idx = torch.cat([idx, *(G.stencil_indices(geom, c, with_gradient=False) for c in ends)], 1)
    sdf_vals, feat_rows = gather(idx)
    own = sdf_vals[:, :n_own]
    if central:
        sdf, grad = G.interpolate_sdf(own, cells.weights, geom.voxel_size)
    else:
        sdf, grad = G.interpolate_sdf_analytic(own, cells, geom.voxel_size)
    if settings.section == "sampled":
        f_ends = (sdf_vals[:, n_own:].view(-1, 2, 8) * torch.stack([c.weights for c in ends], 1)).sum(-1)  # [M, 2]
        alpha_kept = section_alpha(f_ends[:, 0], f_ends[:, 1], model.inv_s)
    else:
        alpha_kept = neus_alpha(sdf, grad, kdirs, settings.step, model.inv_s)
    alpha = alpha1.to(sdf.dtype).index_put((kept,), alpha_kept)
    weights = composite_weights(alpha, s.ray_id, n_rays)[kept]  # [M]
    normals = grad / grad.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    colors = model.color(pts, kdirs, sdf, normals, G.interpolate_rows(feat_rows, cells.weights))
    rid = s.ray_id[kept]
    acc = _segment_sum(weights[:, None], rid, n_rays)[:, 0]
    bg = settings.background.to(sdf.dtype) * (1 - acc)[:, None]
    out = {name: _segment_sum(weights[:, None] * c, rid, n_rays) + bg for name, c in colors.items()}
    depth = _segment_sum((weights * s.t[kept])[:, None], rid, n_rays)[:, 0]
    out.update(
        acc=acc,
        depth=depth / acc.clamp(min=1e-6),
        normal=_segment_sum(weights[:, None] * normals, rid, n_rays),
        grad=grad,
        weights=weights,
    )
    return out


@torch.no_grad()
def render_sdf(
    model: SDFModel,
    view: View,
    background: Optional[np.ndarray] = None,
    step_ratio: float = 0.5,
    band_factor: float = 12.0,
    weight_threshold: float = 1e-4,
    chunk: int = 4096,
    gradient: GradientMode = "central",
    section: SectionMode = "sampled",
    supersample: int = 1,
) -> dict[str, np.ndarray]:
    """Render a whole view (any camera) from a trained model.

    Args:
        model: the SDF model (see :func:`stages.sdf.model.load_model`).
        view: camera (K, c2w, width, height); its image is not read.
        background: [3] colour behind the object (default black).
        step_ratio: marching step in voxels.
        band_factor: empty-space skipping band (see ``SDFTrainConfig.band_factor``).
        weight_threshold: samples with a lower weight are skipped.
        chunk: rays per chunk.
        gradient: SDF gradient used for the normals and the opacity (as in training).
        section: how the opacity finds the SDF at a section's ends (as in training).
        supersample: rays per pixel side, on a regular sub-pixel grid, averaged per pixel (the box filter an
            anti-aliased render or a camera's pixel integrates; 1 = one ray through the pixel centre).

    Returns:
        ``rgb`` [H, W, 3] in [0, 1], ``acc`` [H, W], ``depth`` [H, W] camera z-depth (0 where empty),
        ``normal`` [H, W, 3] unit world-space normals, ``normal_cam`` [H, W, 3] the same in the camera frame
        (OpenCV, like ``View.load_normal``); zero where nothing was hit.
    """
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, not {supersample}")
    h, w, f = view.height, view.width, supersample
    # the same camera at f times the resolution: its pixel centres are the sub-pixel grid of ``view``'s pixels
    fine_view = view if f == 1 else replace(view, K=np.diag([f, f, 1.0]) @ np.asarray(view.K), width=w * f,
                                            height=h * f)  # fmt: skip
    device = model.device
    o, d = (torch.from_numpy(a).to(device).view(-1, 3) for a in fine_view.rays())
    bg = torch.zeros(3) if background is None else torch.as_tensor(np.asarray(background), dtype=torch.float32)
    settings = RenderSettings(
        step_ratio * model.geom.voxel_size, bg.to(device), weight_threshold, False, gradient, section
    )
    occ = model.occupancy(band_factor)
    parts = [
        {k: v for k, v in render_rays(model, oc, dc, settings, occ).items() if k in ("rgb", "acc", "depth", "normal")}
        for oc, dc in zip(o.split(chunk), d.split(chunk))
    ]
    out = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    rot = torch.as_tensor(view.c2w[:3, :3], dtype=torch.float32, device=device)
    hit = out["acc"] > 1e-3
    z = out["depth"] * (d @ rot[:, 2])  # distance along the ray -> camera z
    z = torch.where(hit, z, torch.zeros_like(z))

    def pixels(x: torch.Tensor) -> torch.Tensor:  # [H f * W f, C] -> [H, W, C]: the mean of each pixel's f x f rays
        return x.view(h, f, w, f, -1).mean((1, 3))

    hits = pixels(hit.float()[:, None])  # [H, W, 1] fraction of a pixel's rays that hit
    depth = pixels(z[:, None]) / hits.clamp(min=1 / f**2)  # the mean depth of the rays that hit
    normal = pixels(out["normal"])
    normal = normal / normal.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    return {
        "rgb": pixels(out["rgb"]).clamp(0, 1).cpu().numpy(),
        "acc": pixels(out["acc"][:, None])[..., 0].cpu().numpy(),
        "depth": depth[..., 0].cpu().numpy(),
        "normal": normal.cpu().numpy(),
        "normal_cam": (normal @ rot).cpu().numpy(),
    }
