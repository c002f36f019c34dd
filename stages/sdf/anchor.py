"""Sparse-point anchor of the SDF: the explicit SDF supervision of Geo-NeuS (Fu et al., NeurIPS 2022),
``L_sp = mean_p |f(p)|`` over the triangulated SfM points (SparsePoints) inside the visual hull.

With a handful of views the photometric loss alone leaves the surface's depth ambiguous (a colour grid can paint the
images on almost any surface inside the hull); the sparse points are where matching across views pins it down. The
term is added to the SDF trainer's sparse gradient through its ``sdf_gradient`` hook, so it shares the Gaussian blur
and the Adam update of the photometric gradient.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from stages.common import InputError
from stages.sdf.model import SDFModel
from stages.sdf.query import grid_sdf, inside_hull, merge_rows
from stages.sdf.train import SparseGather
from stages.sparse import load_points


class PointAnchor:
    """``weight * mean |f(p)|`` over the points inside the grid's visual hull, as an SDF-table gradient.

    Args:
        points: [P, 3] surface points (normalised scene coordinates).
        weight: loss weight.
    """

    def __init__(self, points: Tensor, weight: float):
        self.points = points  # [P, 3]
        self.weight = weight
        self._gather: Optional[SparseGather] = None
        self.last_loss = 0.0  # mean |f(p)| of the last step (before the weight)

    @classmethod
    def from_ply(cls, path: Path, weight: float, device: torch.device) -> "PointAnchor":
        """The points of a ``points3D.ply`` (SparsePoints); an empty file is an error (nothing to anchor to)."""
        xyz, _ = load_points(path)
        if len(xyz) == 0:
            raise InputError(path, "no sparse points to anchor the SDF to (set coarse_sdf.point_weight=0)")
        return cls(torch.as_tensor(np.asarray(xyz), dtype=torch.float32, device=device), weight)

    def _sparse_gather(self, model: SDFModel) -> SparseGather:
        if self._gather is None or self._gather.model is not model or len(self._gather.touched.mark) != len(model.sdf):
            self._gather = SparseGather(model)
        return self._gather

    def n_inside(self, model: SDFModel) -> int:
        """Points that take part (inside the grid and its visual hull)."""
        return int(inside_hull(model, self.points).sum())

    def __call__(self, model: SDFModel, it: int, rows: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
        """Add the anchor's gradient to the trainer's sparse SDF gradient ``rows [U]``, ``grad [U, 1]``."""
        pts = self.points[inside_hull(model, self.points)]
        if len(pts) == 0:
            return rows, grad
        gather = self._sparse_gather(model)
        f = grid_sdf(model, gather)(pts, False)[0]  # [P']
        loss = f.abs().mean()
        (self.weight * loss).backward()
        self.last_loss = float(loss.detach())
        return merge_rows(torch.cat([rows, gather.sdf_rows]), torch.cat([grad, gather.sdf_leaf.grad]))

