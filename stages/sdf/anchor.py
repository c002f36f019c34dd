"""Point anchor of the SDF: the explicit SDF supervision of Geo-NeuS (Fu et al., NeurIPS 2022),
``L_sp = mean_p |f(p)|`` over matched surface points inside the visual hull (the triangulated SfM points of
SparsePoints, or the fused multi-view-stereo depth of StereoPoints), and optionally the
free-space term of depth-supervised radiance fields: every observation of a point says that the segment from the
camera to the point crossed empty space, ``L_free = mean_x relu(voxel - f(x))`` at random points ``x`` of those
segments (stopping a few voxels before the point).

With a handful of views the photometric loss alone leaves the surface's depth ambiguous (a colour grid can paint the
images on almost any surface inside the hull, and the hull of 5 frame-filling views is a block); the matched points
are where the views pin it down. A point set larger than ``batch`` is sampled afresh every step. Both terms are added to the SDF trainer's sparse gradient through its
``sdf_gradient`` hook, so they share the Gaussian blur and the Adam update of the photometric gradient.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, get_args

import numpy as np
import torch
from torch import Tensor

from stages import logger
from stages.common import InputError
from stages.sdf.config import AnchorPoints, SDFTrainConfig
from stages.sdf.model import SDFModel
from stages.sdf.query import grid_sdf, inside_hull, merge_rows
from stages.sdf.train import SparseGather
from stages.sparse import load_observations, load_points

FREE_SAMPLES = 4  # random points per camera-to-point segment and step
FREE_MARGIN = 3.0  # the free segment stops this many voxels before the point


class PointAnchor:
    """``weight * mean |f(p)| + free_weight * mean relu(voxel - f(x))`` as an SDF-table gradient, over the points
    (and free-space samples) inside the grid's visual hull.

    Args:
        points: [P, 3] surface points (normalised scene coordinates).
        weight: weight of the point term.
        free_ends: [M, 3] observed points and ``free_origins`` [M, 3] the centres of the cameras that observed them.
        free_weight: weight of the free-space term (0 = off).
        seed: seed of the batches and free-space samples (drawn from ``seed + iteration``: a resumed run draws the
            same).
        batch: points and observations drawn per step (each set is used whole when it is no larger).
    """

    def __init__(
        self, points: Tensor, weight: float, free_ends: Optional[Tensor] = None, free_origins: Optional[Tensor] = None,
        free_weight: float = 0.0, seed: int = 0, batch: int = 8192,
    ):  # fmt: skip
        self.points = points  # [P, 3]
        self.weight = weight
        self.free_ends, self.free_origins = free_ends, free_origins  # [M, 3] each
        self.free_weight = free_weight if free_ends is not None and len(free_ends) else 0.0
        self.seed = seed
        self.batch = batch
        self._gather: Optional[SparseGather] = None
        self.last_loss = 0.0  # mean |f(p)| of the last step (before the weight)
        self.last_free = 0.0  # mean relu(voxel - f(x)) of the last step (before the weight)

    @classmethod
    def from_points(
        cls, ply: Path, weight: float, free_weight: float, device: torch.device, seed: int = 0, batch: int = 8192
    ) -> "PointAnchor":
        """The points of a SparsePoints / StereoPoints ``points3D.ply`` (and, for ``free_weight > 0``, the
        ``observations.npz`` beside it); an empty file is an error (nothing to anchor to)."""
        xyz, _ = load_points(ply)
        if len(xyz) == 0:
            raise InputError(ply, "no points to anchor the SDF to (set coarse_sdf.point_weight and "
                                  "free_space_weight to 0)")
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
        ends = origins = None
        if free_weight > 0:
            ends, origins = (t(a) for a in load_observations(Path(ply).parent / "observations.npz"))
        return cls(t(xyz), weight, ends, origins, free_weight, seed, batch)

    def draw(self, n: int, g: torch.Generator) -> Optional[Tensor]:
        """Indices of this step's batch out of ``n`` rows, drawn with replacement (None: all of them). A permutation
        of all rows would cost ~10 ms a step for DTU's ~260k stereo points, more than the batch's own loss."""
        return torch.randint(n, (self.batch,), generator=g, device=g.device) if n > self.batch else None

    def free_samples(self, model: SDFModel, g: torch.Generator) -> Tensor:
        """[S, 3] random points of (a batch of) the camera-to-point segments, short of the points, inside the hull."""
        ends, origins = self.free_ends, self.free_origins
        pick = self.draw(len(ends), g)
        if pick is not None:
            ends, origins = ends[pick], origins[pick]
        seg = ends - origins  # [M, 3]
        length = seg.norm(dim=-1, keepdim=True)  # [M, 1]
        stop = (1 - FREE_MARGIN * model.geom.voxel_size / length).clamp(min=0)  # [M, 1] fraction where free ends
        u = torch.rand(len(seg), FREE_SAMPLES, 1, generator=g, device=seg.device) * stop[:, None]  # [M, K, 1]
        x = (origins[:, None] + u * seg[:, None]).reshape(-1, 3)
        return x[inside_hull(model, x)]

    def n_inside(self, model: SDFModel) -> int:
        """Points that take part (inside the grid and its visual hull)."""
        return int(inside_hull(model, self.points).sum())

    def __call__(self, model: SDFModel, it: int, rows: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
        """Add the anchor's gradient to the trainer's sparse SDF gradient ``rows [U]``, ``grad [U, 1]``."""
        g = torch.Generator(device=self.points.device).manual_seed(self.seed + it)
        pick = self.draw(len(self.points), g)
        pts = self.points if pick is None else self.points[pick]
        pts = pts[inside_hull(model, pts)]
        free = self.free_samples(model, g) if self.free_weight else pts[:0]
        if len(pts) + len(free) == 0:
            return rows, grad
        gather = self._gather = SparseGather.for_model(self._gather, model)
        f = grid_sdf(model, gather)(torch.cat([pts, free]), False)[0]  # [P' + S]
        loss = f[: len(pts)].abs().mean() if len(pts) else f.sum() * 0
        free_loss = torch.relu(model.geom.voxel_size - f[len(pts):]).mean() if len(free) else f.sum() * 0
        (self.weight * loss + self.free_weight * free_loss).backward()
        self.last_loss, self.last_free = float(loss.detach()), float(free_loss.detach())
        return merge_rows(torch.cat([rows, gather.sdf_rows]), torch.cat([grad, gather.sdf_leaf.grad]))


def anchor_for(
    cfg: SDFTrainConfig, anchor_points: Optional[Path], model: SDFModel, device: torch.device, section: str
) -> Optional[PointAnchor]:
    """The anchor of an SDF stage's settings ``cfg`` (config section ``section``): None when both of its weights are
    0, else the points of ``anchor_points`` (a ``points3D.ply``, with ``observations.npz`` beside it for the free
    space)."""
    if cfg.anchor_points not in get_args(AnchorPoints):
        raise ValueError(f"{section}.anchor_points must be one of {get_args(AnchorPoints)}, not {cfg.anchor_points!r}")
    if cfg.point_weight <= 0 and cfg.free_space_weight <= 0:
        return None
    if anchor_points is None:
        raise ValueError(f"{section}.point_weight / free_space_weight > 0 need the anchor points (points3D.ply)")
    anchor = PointAnchor.from_points(anchor_points, cfg.point_weight, cfg.free_space_weight, device, cfg.seed,
                                     cfg.anchor_batch)  # fmt: skip
    logger.info("%s: %s-point anchor, %d of %d points inside the visual hull, weights %g (points) / %g (free space)",
                section, cfg.anchor_points, anchor.n_inside(model), len(anchor.points), cfg.point_weight,
                cfg.free_space_weight)  # fmt: skip
    return anchor
