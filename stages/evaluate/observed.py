"""Which parts of the ground truth the training cameras see: the observed surface of an observed Chamfer.

A method that reconstructs from photographs cannot know what no photograph shows (the inside of a cup seen from a
low ring of cameras, the underside of a statue), so a Chamfer over the whole truth mixes two things: how well the
seen surface is recovered, and what the method happens to put where nothing was seen. DTU's evaluation keeps them
apart with its observation masks; here a ground-truth sample is observed when enough training views see it: it
projects into the image, in front of the camera, and the first surface a ray from the camera centre meets on its way
there is the truth at that sample (open3d ray casting against the ground-truth mesh).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import trimesh

from stages.meshfile import raycasting_scene
from stages.scene.model import View


def view_counts(mesh: trimesh.Trimesh, points: np.ndarray, views: Sequence[View], tolerance: float) -> np.ndarray:
    """[M] int: how many of ``views`` see each of ``points`` [M, 3] on ``mesh`` (both in the views' coordinates).

    A view sees a point that projects inside its image, in front of it, with nothing of ``mesh`` on the segment
    from the camera centre to the point but the point itself (``tolerance``: how far short of the point, in the
    same units, the first hit may be; the ray cast's rounding).
    """
    import open3d as o3d

    scene = raycasting_scene(mesh)
    counts = np.zeros(len(points), np.int32)
    for view in views:
        uv, z = view.project(points)  # [M, 2] pixels, [M] depths
        in_image = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
        center = view.center
        direction = points - center
        distance = np.linalg.norm(direction, axis=1)
        rays = np.concatenate([np.broadcast_to(center, points.shape), direction / distance[:, None]], axis=1)
        first_hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()  # [M], inf: none
        counts += in_image & (first_hit >= distance - tolerance)
    return counts


def observed_mask(mesh: trimesh.Trimesh, views: Sequence[View], min_views: int, points: np.ndarray,
                  tolerance: float) -> np.ndarray:
    """[M] bool: the ``points`` [M, 3] on ``mesh`` that at least ``min_views`` of ``views`` see (:func:`view_counts`)."""
    return view_counts(mesh, points, views, tolerance) >= min_views
