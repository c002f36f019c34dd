"""Surface metrics of a mesh against the ground truth: accuracy, completeness, Chamfer, F-score, normal consistency,
roughness (the voxel-scale bumps on the parts where the ground truth is smooth), and the completeness and Chamfer of
the part of the truth the training views observe (``stages.evaluate.observed``)."""
from __future__ import annotations

from typing import Callable, Optional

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


# Roughness: a GT point is smooth where the largest eigenvalue of the covariance of its neighbours' unit normals
# exceeds this (1 on a plane; about 0.99 on a cylinder 7 times wider than the neighbourhood; 0.5 across a
# right-angled crease).
FLATNESS = 0.95
NEIGHBOURS = 64  # at most this many neighbours (within the radius) in the local means of the roughness
MIN_ROUGHNESS_POINTS = 100  # fewer counted samples than this: no roughness


def local_mean(
    points: np.ndarray, values: np.ndarray, radius: float, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mean of ``values`` [M, D] over the ``valid`` [M] neighbours of each point [M, 3] within ``radius`` (at most
    NEIGHBOURS of them, the point itself included), and their count [M]."""
    dist, idx = cKDTree(points).query(points, k=min(NEIGHBOURS, len(points)), distance_upper_bound=radius, workers=-1)
    idx = np.where(np.isfinite(dist), idx, 0)  # [M, K]
    use = np.isfinite(dist) & valid[idx]
    count = use.sum(1)
    total = np.einsum("mk,mkd->md", use.astype(values.dtype), values[idx])
    return total / np.maximum(count, 1)[:, None], count


def roughness(
    pred: np.ndarray, gt: np.ndarray, gt_normals: np.ndarray, radius: float, match: float, n_points: int, seed: int
) -> tuple[Optional[float], float]:
    """RMS of the high-pass part of the predicted surface's offset from the ground truth, where the truth is smooth.

    A predicted sample's offset is its distance from the nearest GT sample along that sample's normal (signed). The
    mean offset of the predicted samples within ``radius`` (a wall that is misplaced but smooth) is subtracted, so
    what is left are bumps narrower than about twice ``radius``. A sample counts when it lies within ``match`` of the
    truth (a surface that was found, not the truth's missing parts) and the truth around its nearest GT sample is
    smooth (FLATNESS within ``radius``), so rounded creases and thin parts do not count as bumps.

    Args:
        pred: [N, 3] samples of the predicted surface.
        gt: [M, 3] samples of the ground truth; ``gt_normals`` [M, 3] their unit normals (consistently oriented).
        radius: the local means' radius (units of the points).
        match: largest distance to the truth of a counted sample.
        n_points: samples of each surface drawn (at random) for the local means.
        seed: seed of that draw.

    Returns:
        the roughness (None below MIN_ROUGHNESS_POINTS counted samples) and the share of the drawn predicted samples
        that count.
    """
    if min(len(pred), len(gt)) < MIN_ROUGHNESS_POINTS:
        return None, 0.0
    rng = np.random.default_rng(seed)
    g = rng.choice(len(gt), min(n_points, len(gt)), replace=False)
    q = pred[rng.choice(len(pred), min(n_points, len(pred)), replace=False)]  # [P, 3]
    outer = (gt_normals[g, :, None] * gt_normals[g, None, :]).reshape(-1, 9)
    cov, _ = local_mean(gt[g], outer, radius, np.ones(len(g), bool))
    smooth = np.linalg.eigvalsh(cov.reshape(-1, 3, 3))[:, -1] > FLATNESS  # [G]
    dist, j = nearest(q, gt)
    offset = np.einsum("pi,pi->p", q - gt[j], gt_normals[j])  # [P]
    counted = (dist < match) & smooth[nearest(q, gt[g])[1]]
    low, count = local_mean(q, offset[:, None], radius, counted)
    counted &= count >= 8  # enough counted neighbours for a local mean
    if counted.sum() < MIN_ROUGHNESS_POINTS:
        return None, float(counted.mean())
    return float(np.sqrt(np.mean((offset - low[:, 0])[counted] ** 2))), float(counted.mean())


def point_metrics(
    pred: np.ndarray,
    pred_normals: np.ndarray,
    gt: np.ndarray,
    gt_normals: np.ndarray,
    thresholds: list[float],
    max_dist: float = 0.0,
    gt_observed: Optional[np.ndarray] = None,
) -> dict:
    """Metrics between two sampled surfaces.

    Args:
        pred: [N, 3] samples of the predicted surface; ``pred_normals`` [N, 3] their unit normals.
        gt: [M, 3] samples of the ground-truth surface; ``gt_normals`` [M, 3] their unit normals.
        thresholds: F-score distance thresholds (same units as the points).
        max_dist: outlier cap of the accuracy/completeness means (0 = none).
        gt_observed: [M] bool, the GT samples the training views observe (None: not evaluated).

    Returns:
        accuracy (pred -> gt mean distance), completeness (gt -> pred), chamfer (their mean, DTU), chamfer_sum (their
        sum, MobileBrick), normal_consistency (mean |n_pred . n_gt| of nearest neighbours, both directions averaged),
        per threshold precision / recall / f1; with ``gt_observed`` also observed_share (the share of the GT samples
        observed), completeness_observed (gt -> pred over those) and chamfer_observed (the mean of accuracy and
        completeness_observed; None when nothing is observed).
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
    out = {
        "accuracy": accuracy,
        "completeness": completeness,
        "chamfer": 0.5 * (accuracy + completeness),
        "chamfer_sum": accuracy + completeness,
        "normal_consistency": float(0.5 * (nc_pred + nc_gt)),
        "fscore": fscore,
    }
    if gt_observed is not None:
        seen = capped_mean(d_gt[gt_observed], max_dist) if gt_observed.any() else None
        out["observed_share"] = float(gt_observed.mean())
        out["completeness_observed"] = seen
        out["chamfer_observed"] = None if seen is None else 0.5 * (accuracy + seen)
    return out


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
    roughness_radius_rel: float = 0.05,
    roughness_points: int = 20000,
    gt_observed: Optional[Callable[[np.ndarray, float], np.ndarray]] = None,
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
        roughness_radius_rel: radius of :func:`roughness`'s local means, a fraction of the GT bbox diagonal.
        roughness_points: samples of each surface :func:`roughness` uses.
        gt_observed: maps the GT samples [M, 3] (normalised coordinates) and a tolerance (a thousandth of their bbox
            diagonal) to the [M] bool of those the training views observe (None: no observed metrics).

    Returns:
        the metrics of ``point_metrics`` (the observed ones with ``gt_observed``) plus ``gt_diagonal``, the relative threshold of each F-score entry,
        ``roughness`` and ``roughness_share`` (:func:`roughness`, world units; the samples within the largest F-score
        threshold of the truth count, or within 2 % of the diagonal without thresholds), or None when the prediction
        has no surface inside the crop box.
    """
    p, pn = sample_surface(pred, n_samples, seed, crop_bounds)
    g, gn = sample_surface(gt, n_samples, seed + 1, crop_bounds)
    observed = None
    if gt_observed is not None and len(g):
        observed = gt_observed(g, 1e-3 * float(np.linalg.norm(g.max(0) - g.min(0))))
    if transform is not None:  # a similarity keeps the samples area-uniform
        (p, pn), (g, gn) = to_world(p, pn, transform), to_world(g, gn, transform)
    if len(p) == 0 or len(g) == 0:
        return None
    diagonal = float(np.linalg.norm(g.max(0) - g.min(0)))
    thresholds = [r * diagonal for r in thresholds_rel] + list(thresholds_abs)
    relative = list(thresholds_rel) + [None] * len(thresholds_abs)
    out = point_metrics(p, pn, g, gn, thresholds, max_dist, observed)
    for entry, rel in zip(out["fscore"], relative):
        entry["relative"] = rel
    out["gt_diagonal"] = diagonal
    out["roughness"], out["roughness_share"] = roughness(
        p, g, gn, roughness_radius_rel * diagonal, max(thresholds, default=0.02 * diagonal), roughness_points, seed
    )
    return out
