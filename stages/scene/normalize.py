"""Where the object is: visual hulls from masks, bounds from sparse points or camera rigs, and the similarity that maps
the object into the unit sphere."""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np


def matvec(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v @ M.T`` for many small vectors v [..., k] and a small matrix M [m, k] (einsum: much faster than BLAS here)."""
    return np.einsum("ij,...j->...i", M, v)


def similarity(scale: float, center: np.ndarray) -> np.ndarray:
    """[4, 4] normalised -> world map ``x_world = scale * x + center``."""
    T = np.eye(4)
    T[:3, :3] *= scale
    T[:3, 3] = center
    return T


def split_similarity(T: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R [3, 3] and translation t [3] of ``T = [[s R, t], [0, 1]]``."""
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    return s, T[:3, :3] / s, T[:3, 3].copy()


def c2w_to_normalised(c2w: np.ndarray, to_world: np.ndarray) -> np.ndarray:
    """[4, 4] camera-to-world in normalised coordinates from one in world coordinates (rotation stays rigid)."""
    s, R, t = split_similarity(to_world)
    out = np.eye(4)
    out[:3, :3] = R.T @ c2w[:3, :3]
    out[:3, 3] = R.T @ (c2w[:3, 3] - t) / s
    return out


def c2w_to_world(c2w: np.ndarray, to_world: np.ndarray) -> np.ndarray:
    """Inverse of ``c2w_to_normalised``: [4, 4] camera-to-world in world coordinates."""
    s, R, t = split_similarity(to_world)
    out = np.eye(4)
    out[:3, :3] = R @ c2w[:3, :3]
    out[:3, 3] = s * R @ c2w[:3, 3] + t
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a [4, 4] affine map to points [N, 3]."""
    return matvec(T[:3, :3], points) + T[:3, 3]


def transform_bounds(T: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """[2, 3] axis-aligned bounds of the image of the box ``bounds`` [2, 3] under T."""
    corners = np.array([[bounds[i, 0], bounds[j, 1], bounds[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    p = transform_points(T, corners)
    return np.stack([p.min(0), p.max(0)])


def sphere_from_bounds(bounds: np.ndarray, padding: float) -> np.ndarray:
    """[4, 4] normalised -> world similarity whose unit sphere circumscribes the box padded by ``padding`` per axis."""
    center = 0.5 * (bounds[0] + bounds[1])
    radius = 0.5 * float(np.linalg.norm(bounds[1] - bounds[0])) * (1.0 + 2.0 * padding)
    return similarity(max(radius, 1e-9), center)


def pad_bounds(bounds: np.ndarray, padding: float, limit: float = 1.0) -> np.ndarray:
    """Bounds grown by ``padding`` times their extent on each side, clipped to ``[-limit, limit]^3``."""
    ext = bounds[1] - bounds[0]
    return np.clip(np.stack([bounds[0] - padding * ext, bounds[1] + padding * ext]), -limit, limit)


def project(points: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [N, 2] and depths [N] of world points [N, 3] in a camera."""
    R, c = c2w[:3, :3], c2w[:3, 3]
    cam = matvec(R.T, points - c)
    uvw = matvec(K, cam)
    z = cam[:, 2]
    return uvw[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None], z


def look_at_point(c2ws: Sequence[np.ndarray]) -> np.ndarray:
    """[3] least-squares point closest to every optical axis (the point an object-centric rig looks at)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c2w in c2ws:
        d = c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c2w[:3, 3]
    if np.linalg.cond(A) > 1e6:  # (nearly) parallel axes: a forward-facing capture
        centers = np.array([c[:3, 3] for c in c2ws])
        fwd = np.mean([c[:3, 2] for c in c2ws], axis=0)
        return centers.mean(0) + fwd / np.linalg.norm(fwd) * max(np.ptp(centers, axis=0).max(), 1e-3)
    return np.linalg.solve(A, b)


def bounds_from_cameras(Ks: Sequence[np.ndarray], c2ws: Sequence[np.ndarray], sizes: Sequence[tuple[int, int]]) -> np.ndarray:
    """[2, 3] guess of the object's bounds from the rig alone: the sphere around the look-at point that fills the
    narrowest field of view at the median camera distance."""
    center = look_at_point(c2ws)
    dist = float(np.median([np.linalg.norm(c[:3, 3] - center) for c in c2ws]))
    half_fov = min(min(np.arctan(0.5 * w / K[0, 0]), np.arctan(0.5 * h / K[1, 1])) for K, (w, h) in zip(Ks, sizes))
    r = dist * float(np.sin(half_fov))
    return np.stack([center - r, center + r])


def bounds_from_points(
    points: np.ndarray, Ks: Sequence[np.ndarray], c2ws: Sequence[np.ndarray], sizes: Sequence[tuple[int, int]]
) -> Optional[np.ndarray]:
    """[2, 3] robust bounds of the sparse points seen by at least 80 % of the cameras (the object, not the room)."""
    if points is None or len(points) < 8:
        return None
    seen = np.zeros(len(points), np.int64)
    for K, c2w, (w, h) in zip(Ks, c2ws, sizes):
        uv, z = project(points, K, c2w)
        seen += (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    inner = points[seen >= 0.8 * len(c2ws)]
    use, q = (inner, 1.0) if len(inner) >= 20 else (points, 5.0)
    return np.stack([np.percentile(use, q, axis=0), np.percentile(use, 100 - q, axis=0)])


def visual_hull_bounds(
    masks: Sequence[np.ndarray],
    Ks: Sequence[np.ndarray],
    c2ws: Sequence[np.ndarray],
    region: np.ndarray,
    resolution: int = 64,
) -> Optional[np.ndarray]:
    """[2, 3] bounds of the visual hull of binary masks inside ``region`` [2, 3], or None when it is empty.

    A voxel survives when every camera that sees it (in front, inside the frame) sees it inside the mask, and at least
    half of the cameras (and two when there are several) see it. Carved twice: coarse on ``region``, fine on the
    coarse hull. Conservative: with few views the hull, hence the bounds, can be much larger than the object.
    """
    need = max(min(2, len(masks)), (len(masks) + 1) // 2)
    for res in (resolution * 3 // 4, resolution):
        axes = [np.linspace(region[0, i], region[1, i], res) for i in range(3)]
        step = (region[1] - region[0]) / max(res - 1, 1)
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)  # [res^3, 3]
        keep = np.ones(len(pts), bool)
        seen = np.zeros(len(pts), np.int64)
        for m, K, c2w in zip(masks, Ks, c2ws):
            h, w = m.shape
            uv, z = project(pts, K, c2w)
            u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
            inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            hit = np.zeros(len(pts), bool)
            hit[inside] = m[v[inside], u[inside]]
            keep &= hit | ~inside
            seen += inside
        keep &= seen >= need
        if not keep.any():
            return None
        kept = pts[keep]
        region = np.stack([kept.min(0) - step, kept.max(0) + step])
    return np.stack([region[0] + 0.5 * step, region[1] - 0.5 * step])
