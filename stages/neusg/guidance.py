"""The guidance losses wired to the project's grid SDF and Gaussians: the SDF side (an extra sparse gradient on the
SDF grid for the SDF trainer) and the Gaussian side (a regulariser for the Gaussian trainer)."""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np
import torch
from torch import Tensor

from stages.gaussians.model import GaussianModel
from stages.neusg.config import NeuSGConfig
from stages.neusg.losses import GuidanceLosses, guidance_losses, point_loss, scale_loss
from stages.sdf.model import SDFModel
from stages.sdf.query import grid_sdf, inside_hull, merge_rows
from stages.sdf.train import SparseGather


def usable(model: SDFModel, gaussians: GaussianModel, min_opacity: float) -> Tensor:
    """[M] indices of the Gaussians that guide the SDF: centre inside the grid and the visual hull, opacity >= min."""
    ok = inside_hull(model, gaussians.means.detach())
    if min_opacity > 0:
        ok &= gaussians.opacities.detach() >= min_opacity
    return ok.nonzero().squeeze(1)


class Guidance:
    """Both sides of the NeuSG terms, with running statistics for the log.

    Args:
        cfg: NeuSG settings (weights, routing, points per step, opacity threshold).
        gaussians: returns the current Gaussian model (the Gaussian trainer replaces it when it resumes).
        sdf_model: returns the current SDF model (the SDF trainer regrids it).
        device: where the models live.
    """

    def __init__(
        self,
        cfg: NeuSGConfig,
        gaussians: Callable[[], GaussianModel],
        sdf_model: Callable[[], SDFModel],
        device: torch.device,
    ):
        self.cfg = cfg
        self.gaussians = gaussians
        self.sdf_model = sdf_model
        self.generator = torch.Generator(device=device).manual_seed(cfg.seed)
        self.windows: dict[str, list[dict[str, float]]] = {"sdf": [], "gaussian": []}  # per-step terms, per side
        self._gather: Optional[SparseGather] = None

    # -- SDF side: an extra gradient on the grid rows the Gaussian centres read ------------------------------------
    def sdf_gradient(self, model: SDFModel, it: int, rows: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
        """Add the gradient of ``w_pt L_pt + w_align L_align`` w.r.t. the SDF table (Gaussians fixed) to the SDF
        trainer's sparse gradient ``rows [U]``, ``grad [U, 1]`` of this step; returns the merged rows and gradient.

        Called by the SDF trainer once per step, before its Adam update. Only the terms routed to the SDF are
        evaluated (``L_pt`` alone reads the 8 cell corners, ``L_align`` the 56-point gradient stencil).
        """
        cfg = self.cfg
        w_pt = cfg.pt_weight if cfg.pt_to_sdf else 0.0
        w_align = cfg.align_weight if cfg.align_to_sdf else 0.0
        g = self.gaussians()
        idx = usable(model, g, cfg.point_min_opacity)
        if cfg.points_per_step and len(idx) > cfg.points_per_step:
            pick = torch.randint(len(idx), (cfg.points_per_step,), device=idx.device, generator=self.generator)
            idx = idx[pick]
        if len(idx) == 0 or not (w_pt or w_align):
            return rows, grad
        gather = self._gather = SparseGather.for_model(self._gather, model)
        means = g.means.detach()[idx]
        if w_align:
            terms = guidance_losses(means, g.scales.detach()[idx], g.params["quats"].detach()[idx],
                                    grid_sdf(model, gather))  # fmt: skip
            loss = terms.weighted(w_pt, 0.0, w_align)
        else:
            loss = w_pt * point_loss(grid_sdf(model, gather)(means, False)[0])
        loss.backward()
        self.windows["sdf"].append({"guidance": float(loss.detach())})
        return merge_rows(torch.cat([rows, gather.sdf_rows]), torch.cat([grad, gather.sdf_leaf.grad]))

    # -- Gaussian side: a regulariser for the Gaussian trainer (SDF fixed) -------------------------------------------
    def gaussian_loss(self, g: GaussianModel, step: int) -> Tensor:
        """``w_pt L_pt + w_scale L_scale + w_align L_align`` w.r.t. centres / scales / rotations (SDF fixed).

        ``L_scale`` covers every Gaussian; ``L_pt`` and ``L_align`` the usable ones (see :func:`usable`).
        """
        cfg = self.cfg
        model = self.sdf_model()
        idx = usable(model, g, cfg.point_min_opacity)
        terms = guidance_losses(g.means[idx], g.scales[idx], g.params["quats"][idx], grid_sdf(model))
        terms = GuidanceLosses(terms.pt, scale_loss(g.scales), terms.align)
        w_pt = cfg.pt_weight if cfg.pt_to_gaussians else 0.0
        w_align = cfg.align_weight if cfg.align_to_gaussians else 0.0
        loss = terms.weighted(w_pt, cfg.scale_weight, w_align)
        self.windows["gaussian"].append({**terms.floats(), "n_points": len(idx), "guidance": float(loss.detach())})
        return loss

    # -- statistics --------------------------------------------------------------------------------------------------
    def pop_window(self, side: str) -> dict[str, float]:
        """Means of the terms of ``side`` ("sdf" / "gaussian") since the last call (empty dict when none)."""
        rows, self.windows[side] = self.windows[side], []
        if not rows:
            return {}
        return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}

    @torch.no_grad()
    def evaluate(self) -> tuple[GuidanceLosses, int]:
        """The three terms over all usable Gaussians against the current SDF, and their number."""
        model, g = self.sdf_model(), self.gaussians()
        idx = usable(model, g, self.cfg.point_min_opacity)
        terms = guidance_losses(g.means[idx], g.scales[idx], g.params["quats"][idx], grid_sdf(model))
        return GuidanceLosses(terms.pt, scale_loss(g.scales), terms.align), len(idx)
