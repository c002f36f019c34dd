"""The SDF model as a function of arbitrary points (value and gradient, as the renderer evaluates them), and merging
of sparse table gradients, for losses defined on points rather than on rays (NeuSG guidance, sparse-point anchor)."""
from __future__ import annotations

from typing import Callable, Optional

import torch
from torch import Tensor

from stages.sdf import grid as G
from stages.sdf.model import SDFModel
from stages.sdf.render import Gather, dense_gather

# (points [N, 3], with_gradient) -> (f(p) [N], grad f(p) [N, 3], or None when with_gradient is False)
SDFFn = Callable[[Tensor, bool], tuple[Tensor, Optional[Tensor]]]


def grid_sdf(model: SDFModel, gather: Optional[Gather] = None) -> SDFFn:
    """The SDF model's own trilinear value (8 corners) and central-difference gradient (56-point stencil) at points
    inside the grid, as the renderer evaluates them.

    Args:
        model: the SDF model.
        gather: how grid values are read (default: straight from the table, no gradient to it); a
            :class:`stages.sdf.train.SparseGather` makes the result differentiable w.r.t. the rows it reads.
    """
    gather = gather or dense_gather(model)

    def fn(points: Tensor, with_gradient: bool = True) -> tuple[Tensor, Optional[Tensor]]:
        cells = G.lookup(model.geom, points)
        values, _ = gather(G.stencil_indices(model.geom, cells, with_gradient))
        if with_gradient:
            return G.interpolate_sdf(values, cells.weights, model.geom.voxel_size)
        return (values * cells.weights).sum(-1), None

    return fn


def merge_rows(rows: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    """Sum the gradients [N, D] of repeated table rows [N] -> unique rows [U], gradient [U, D]."""
    uniq, inv = torch.unique(rows, return_inverse=True)
    return uniq, grad.new_zeros(len(uniq), grad.shape[1]).index_add_(0, inv, grad)


def inside_hull(model: SDFModel, points: Tensor) -> Tensor:
    """[N] bool: points [N, 3] inside the grid's stencil margin and on a visual-hull grid point (nearest)."""
    geom = model.geom
    box = points.new_tensor(G.margin_box(geom))  # [2, 3] where the grid's stencils are defined
    ok = ((points >= box[0]) & (points <= box[1])).all(-1)
    nearest = ((points - points.new_tensor(geom.origin)) / geom.voxel_size).round().long()
    hi = torch.tensor(geom.shape, device=points.device) - 1
    flat = (torch.minimum(nearest.clamp(min=0), hi) * torch.tensor(geom.strides, device=points.device)).sum(-1)
    return ok & model.hull[flat]
