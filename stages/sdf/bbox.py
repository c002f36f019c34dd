"""Bounding box and occupancy of the object: visual-hull carving from masks, else the cameras' frustums."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import torch
from scipy import ndimage

from stages.common import InputError
from stages.scene.model import View
from stages.sdf.grid import GridGeometry, sample_volume


@dataclass
class Hull:
    """Carved occupancy on its own grid, and the padded bounding box of what is left."""

    geom: GridGeometry  # the carving grid
    occupied: np.ndarray  # [X, Y, Z] bool
    bbox: np.ndarray  # [2, 3] padded bounds of the occupied points
    from_masks: bool  # carved from masks (True) or only from the frustums (False)

    def on_grid(self, geom: GridGeometry, device: torch.device) -> torch.Tensor:
        """[V] bool occupancy on the points of another grid (a point counts when a carved neighbour is set)."""
        vol = torch.from_numpy(self.occupied.astype(np.float32)).to(device)
        return sample_volume(vol, self.geom, geom.points(device).view(-1, 3)) > 0


def visual_hull(
    views: Sequence[View], bbox: np.ndarray, resolution: int, padding: float, dilation: int, source: str
) -> Hull:
    """Carve the scene box with the views' masks (views without a mask only count for visibility).

    A grid point survives when at least one view sees it and no view with a mask puts it on background. A point in
    front of a masked camera but outside its image takes the mask value of the nearest border pixel: the object leaves
    the frame only where its mask touches the border (DTU's objects fill the frame and are cut by it), so everything
    else outside the frame is carved too. Points behind a camera are left to the other views. Without any mask the
    frustums alone decide (points seen by at least one camera). The result is dilated by one cell and its bounds
    padded by ``padding`` of the extent.

    Args:
        views: calibrated views (masks optional).
        bbox: [2, 3] initial bounds (the scene's); carving happens in it, enlarged by 10%.
        resolution: carving grid resolution.
        padding: relative padding of the returned bbox.
        dilation: pixels of mask dilation (tolerance to mask / calibration errors).
        source: file named in the error when nothing survives.
    """
    bbox = np.asarray(bbox, dtype=np.float64)
    centre, half = bbox.mean(0), (bbox[1] - bbox[0]) / 2 * 1.1
    geom = GridGeometry.from_bbox(np.stack([centre - half, centre + half]), resolution)
    pts = geom.points().view(-1, 3).double().numpy()
    seen = np.zeros(len(pts), dtype=bool)
    keep = np.ones(len(pts), dtype=bool)
    kernel = np.ones((2 * dilation + 1, 2 * dilation + 1), np.uint8)
    from_masks = False
    for v in views:
        uv, z = v.project(pts)
        ui, vi = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        in_img = (z > 1e-6) & (ui >= 0) & (ui < v.width) & (vi >= 0) & (vi < v.height)
        seen |= in_img
        mask = v.load_mask()
        if mask is None:
            continue
        from_masks = True
        if dilation > 0:
            mask = cv2.dilate(mask.astype(np.uint8), kernel) > 0
        front = z > 1e-6
        inside = np.ones(len(pts), dtype=bool)
        inside[front] = mask[np.clip(vi[front], 0, v.height - 1), np.clip(ui[front], 0, v.width - 1)]
        keep &= inside
    occupied = (seen & keep).reshape(geom.shape)
    if not occupied.any():
        raise InputError(source, "visual hull is empty: no grid point is inside all masks")
    occupied = ndimage.binary_dilation(occupied, iterations=1)
    ijk = np.argwhere(occupied)
    lo = np.array(geom.origin) + ijk.min(0) * geom.voxel_size
    hi = np.array(geom.origin) + ijk.max(0) * geom.voxel_size
    pad = padding * (hi - lo) + geom.voxel_size
    return Hull(geom, occupied, np.stack([lo - pad, hi + pad]), from_masks)
