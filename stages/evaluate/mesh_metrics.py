"""Surface metrics of a mesh against the ground truth: accuracy, completeness, Chamfer, F-score, normal consistency."""
from __future__ import annotations

from typing import Optional

import numpy as np
import trimesh
from scipy.spatial import cKDTree


def to_world(points: np.ndarray, normals: np.ndarray, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points [N, 3] and unit normals [N, 3] mapped by the [4, 4] similarity ``transform`` (normalised -> world)."""
    rotation = transform[:3, :3] / np.cbrt(np.linalg.det(transform[:3, :3]))
    return points @ transform[:3, :3].T + transform[:3, 3], normals @ rotation.T


def inside(points: np.ndarray, bounds: Optional[np.ndarray]) -> np.ndarray:
    """[N] bool: points [N, 3] inside the axis-aligned box ``bounds`` [2, 3] (all True when None)."""
    if bounds is None:
        return np.ones(len(points), bool)
    return np.all((points >= bounds[0]) & (points <= bounds[1]), axis=1)


def sample_surface(
    mesh: trimesh.Trimesh, n: int, seed: int, bounds: Optional[np.ndarray] = None, max_oversampling: float = 20.0
) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted samples of the part of ``mesh`` inside ``bounds``: points [n', 3] and face normals [n', 3].

    The crop is exact (samples are cut, not triangles): a first pass measures the fraction of the area inside the
    box and a second draws enough samples for about ``n`` of them to fall inside. Empty when nothing is inside.
    """
    points, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    keep = inside(points, bounds)
    if not keep.all() and keep.any():
        count = int(np.ceil(n / keep.mean() * 1.05))
        points, face = trimesh.sample.sample_surface(mesh, min(count, int(n * max_oversampling)), seed=seed + 7919)
        keep = inside(points, bounds)
        keep &= np.cumsum(keep) <= n
    return np.asarray(points[keep], np.float64), np.asarray(mesh.face_normals[face[keep]], np.float64)


def nearest(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance [N] from each ``source`` point [N, 3] to its nearest ``target`` point [M, 3], and that point's index."""
    dist, idx = cKDTree(target).query(source, k=1, workers=-1)
    return dist, idx


def capped_mean(dist: np.ndarray, max_dist: float) -> float:
    """Mean distance, leaving out those above ``max_dist`` when it is positive (DTU evaluation script)."""
    kept = dist[dist < max_dist] if max_dist > 0 else dist
    return float(kept.mean()) if len(kept) else float(max_dist)


def point_metrics(
    pred: np.ndarray,
    pred_normals: np.ndarray,
    gt: np.ndarray,
    gt_normals: np.ndarray,
    thresholds: list[float],
    max_dist: float = 0.0,
) -> dict:
    """Metrics between two sampled surfaces.

    Args:
        pred: [N, 3] samples of the predicted surface; ``pred_normals`` [N, 3] their unit normals.
        gt: [M, 3] samples of the ground-truth surface; ``gt_normals`` [M, 3] their unit normals.
        thresholds: F-score distance thresholds (same units as the points).
        max_dist: outlier cap of the accuracy/completeness means (0 = none).

    Returns:
        accuracy (pred -> gt mean distance), completeness (gt -> pred), chamfer (their mean, DTU), chamfer_sum (their
        sum, MobileBrick), normal_consistency (mean |n_pred . n_gt| of nearest neighbours, both directions averaged),
        and per threshold precision / recall / f1.
    """
    d_pred, i_pred = nearest(pred, gt)  # [N]
    d_gt, i_gt = nearest(gt, pred)  # [M]
    accuracy, completeness = capped_mean(d_pred, max_dist), capped_mean(d_gt, max_dist)
    nc_pred = np.abs(np.sum(pred_normals * gt_normals[i_pred], axis=1)).mean()
    nc_gt = np.abs(np.sum(gt_normals * pred_normals[i_gt], axis=1)).mean()
    fscore = []
    for t in thresholds:
        precision, recall = float((d_pred < t).mean()), float((d_gt < t).mean())
        f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
        fscore.append({"threshold": float(t), "precision": precision, "recall": recall, "f1": f1})
    return {
        "accuracy": accuracy,
        "completeness": completeness,
        "chamfer": 0.5 * (accuracy + completeness),
        "chamfer_sum": accuracy + completeness,
        "normal_consistency": float(0.5 * (nc_pred + nc_gt)),
        "fscore": fscore,
    }


def mesh_metrics(
    pred: trimesh.Trimesh,
    gt: trimesh.Trimesh,
    n_samples: int,
    thresholds_rel: tuple[float, ...],
    thresholds_abs: tuple[float, ...] = (),
    transform: Optional[np.ndarray] = None,
    crop_bounds: Optional[np.ndarray] = None,
    max_dist: float = 0.0,
    seed: int = 0,
) -> Optional[dict]:
    """Metrics of a predicted mesh against the ground truth, both given in normalised coordinates.

    Args:
        pred, gt: meshes in normalised coordinates.
        n_samples: surface samples per mesh.
        thresholds_rel: F-score thresholds as fractions of the GT bounding-box diagonal (world units).
        thresholds_abs: extra F-score thresholds in world units.
        transform: [4, 4] normalised -> world similarity (identity when None); metrics are in world units.
        crop_bounds: [2, 3] box in normalised coordinates both surfaces are cut to (None = no crop).
        max_dist: outlier cap of the means in world units (0 = none).
        seed: sampling seed.

    Returns:
        the metrics of ``point_metrics`` plus ``gt_diagonal`` and the relative threshold of each F-score entry, or
        None when the prediction has no surface inside the crop box.
    """
    p, pn = sample_surface(pred, n_samples, seed, crop_bounds)
    g, gn = sample_surface(gt, n_samples, seed + 1, crop_bounds)
    if transform is not None:  # a similarity keeps the samples area-uniform
        (p, pn), (g, gn) = to_world(p, pn, transform), to_world(g, gn, transform)
    if len(p) == 0 or len(g) == 0:
        return None
    diagonal = float(np.linalg.norm(g.max(0) - g.min(0)))
    thresholds = [r * diagonal for r in thresholds_rel] + list(thresholds_abs)
    relative = list(thresholds_rel) + [None] * len(thresholds_abs)
    out = point_metrics(p, pn, g, gn, thresholds, max_dist)
    for entry, rel in zip(out["fscore"], relative):
        entry["relative"] = rel
    out["gt_diagonal"] = diagonal
    return out
