"""Adaptive density control of 3DGS (graphdeco): clone small / split large Gaussians with a high view-space
gradient, prune transparent and oversized ones, and reset opacities periodically.

Screen-size pruning (``max_screen_size``) tracks the largest radius since the last refinement; it is off by default
because graphdeco's own 20 px test is inert (its radii are reset just before the test) and gsplat disables it too.
The optimiser must hold one parameter group per entry of ``GaussianModel.params`` (as built by
``stages.gaussians.train.make_optimizer``); every structural change edits the parameters *and* their Adam moments.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from stages.gaussians.config import GaussiansConfig
from stages.gaussians.model import PARAM_NAMES, GaussianModel
from stages.gaussians.rasterize import quat_to_rotmat


def update_params(
    model: GaussianModel,
    optimizer: torch.optim.Optimizer,
    param_fn: Callable[[str, Tensor], Tensor],
    state_fn: Callable[[str, str, Tensor], Tensor],
    names: tuple[str, ...] = PARAM_NAMES,
) -> None:
    """Replace parameters ``names`` by ``param_fn(name, old)``, their Adam moments by ``state_fn(name, key, old)``."""
    for name in names:
        old = model.params[name]
        new = torch.nn.Parameter(param_fn(name, old.detach()))
        group = next(g for g in optimizer.param_groups if g["params"][0] is old)
        state = optimizer.state.pop(old, None)
        group["params"][0] = new
        if state:
            optimizer.state[new] = {k: v if k == "step" else state_fn(name, k, v) for k, v in state.items()}
        model.params[name] = new


def append_gaussians(model: GaussianModel, optimizer: torch.optim.Optimizer, new: dict[str, Tensor]) -> None:
    """Append Gaussians given as raw parameters ``new[name]`` [M, ...]; their Adam moments start at zero."""
    update_params(
        model,
        optimizer,
        lambda name, old: torch.cat([old, new[name].to(old)]),
        lambda name, key, v: torch.cat([v, torch.zeros_like(new[name]).to(v)]),
    )


def keep_gaussians(model: GaussianModel, optimizer: torch.optim.Optimizer, keep: Tensor) -> None:
    """Keep only the Gaussians where the bool mask ``keep`` [N] is true (parameters and Adam moments)."""
    update_params(model, optimizer, lambda name, old: old[keep], lambda name, key, v: v[keep])


def reset_opacity(model: GaussianModel, optimizer: torch.optim.Optimizer, value: float = 0.01) -> None:
    """Clamp every opacity to at most ``value`` and zero its Adam moments (graphdeco's opacity reset)."""
    cap = torch.logit(torch.tensor(value)).item()
    update_params(
        model,
        optimizer,
        lambda name, old: old.clamp(max=cap),
        lambda name, key, v: torch.zeros_like(v),
        names=("opacity_logits",),
    )


@dataclass
class DensifyStats:
    """What one densification step did."""

    cloned: int = 0
    split: int = 0
    pruned: int = 0


class Densifier:
    """Accumulates view-space gradient statistics and applies graphdeco's densify / prune / reset schedule.

    Args:
        cfg: the training configuration (thresholds and schedule).
        extent: scene extent (graphdeco: 1.1 x the largest camera distance from the cameras' mean centre).
        n: initial number of Gaussians.
        device: where the statistics live.
    """

    def __init__(self, cfg: GaussiansConfig, extent: float, n: int, device: torch.device):
        self.cfg = cfg
        self.schedule = cfg.schedule()
        self.extent = float(extent)
        self.grad_accum = torch.zeros(n, device=device)  # [N] summed NDC gradient norms
        self.count = torch.zeros(n, device=device)  # [N] number of views the Gaussian was visible in
        self.max_radii = torch.zeros(n, device=device)  # [N] largest screen radius (pixels) since the last refine

    def _reset_stats(self, n: int) -> None:
        device = self.grad_accum.device
        self.grad_accum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)
        self.max_radii = torch.zeros(n, device=device)

    def update(self, means2d_grad: Tensor, radii: Tensor, width: int, height: int) -> None:
        """Accumulate one view's statistics.

        Args:
            means2d_grad: [N, 2] gradient of the loss w.r.t. the projected centres, in pixels.
            radii: [N] screen radii in pixels (0 = not visible).
            width: image width in pixels.
            height: image height in pixels.
        """
        visible = radii > 0
        # graphdeco's threshold applies to the NDC-space gradient: d(pixel)/d(ndc) = (W/2, H/2).
        scale = torch.tensor([0.5 * width, 0.5 * height], device=means2d_grad.device)
        norm = (means2d_grad * scale).norm(dim=-1)  # [N]
        self.grad_accum[visible] += norm[visible]
        self.count[visible] += 1
        self.max_radii[visible] = torch.maximum(self.max_radii[visible], radii[visible].float())

    def step(self, model: GaussianModel, optimizer: torch.optim.Optimizer, step: int) -> DensifyStats:
        """Run the schedule after optimiser step ``step`` (1-based, as graphdeco counts)."""
        sched = self.schedule
        stats = DensifyStats()
        if sched.densify_from < step < sched.densify_until and step % sched.densify_every == 0:
            stats = self.densify_and_prune(model, optimizer, prune_big=step > sched.opacity_reset_every > 0)
        reset = sched.opacity_reset_every
        if reset > 0 and step % reset == 0 and step < sched.densify_until:
            reset_opacity(model, optimizer)
        return stats

    @torch.no_grad()
    def densify_and_prune(
        self, model: GaussianModel, optimizer: torch.optim.Optimizer, prune_big: bool
    ) -> DensifyStats:
        """Clone / split by mean NDC gradient, then prune transparent (and, if ``prune_big``, oversized) Gaussians."""
        cfg = self.cfg
        grads = self.grad_accum / self.count.clamp(min=1)  # [N]
        candidates = grads >= cfg.densify_grad_threshold
        if cfg.max_gaussians > 0:
            budget = max(cfg.max_gaussians - len(model), 0)
            if int(candidates.sum()) > budget:
                top = torch.topk(torch.where(candidates, grads, -1.0), budget).indices
                candidates = torch.zeros_like(candidates)
                candidates[top] = True
        small = model.scales.max(dim=-1).values <= cfg.percent_dense * self.extent
        clone, split = candidates & small, candidates & ~small
        n0 = len(model)

        raw = {name: p.detach() for name, p in model.params.items()}
        append_gaussians(model, optimizer, {name: t[clone] for name, t in raw.items()})

        # Split: two samples drawn from each large Gaussian, scales divided by 1.6 (graphdeco), originals removed.
        scales = torch.exp(raw["log_scales"][split])  # [S, 3]
        rot = quat_to_rotmat(torch.nn.functional.normalize(raw["quats"][split], dim=-1))  # [S, 3, 3]
        offsets = torch.einsum("sij,ksj->ksi", rot, torch.randn(2, *scales.shape, device=scales.device) * scales)
        new = {name: t[split].repeat(2, *([1] * (t.dim() - 1))) for name, t in raw.items()}
        new["means"] = (raw["means"][split][None] + offsets).reshape(-1, 3)
        new["log_scales"] = torch.log(scales / 1.6).repeat(2, 1)
        append_gaussians(model, optimizer, new)

        n1 = len(model)
        remove = torch.zeros(n1, dtype=torch.bool, device=grads.device)
        remove[:n0] = split
        remove |= model.opacities < cfg.min_opacity
        if prune_big:
            radii = torch.cat([self.max_radii, torch.zeros(n1 - n0, device=grads.device)])
            if cfg.max_screen_size > 0:
                remove |= radii > cfg.max_screen_size
            remove |= model.scales.max(dim=-1).values > cfg.max_world_size * self.extent
        keep_gaussians(model, optimizer, ~remove)
        self._reset_stats(len(model))
        return DensifyStats(cloned=int(clone.sum()), split=int(split.sum()), pruned=int(remove.sum() - split.sum()))
