"""ExpandPoses: new camera poses from the training cameras, for the 3DGS renders that augment the fine SDF.

``spline`` (default): the training cameras are ordered by azimuth around the object centre (about the average camera
up axis), a cubic spline runs through their positions (periodic when they form a closed ring) and a rotation spline
through their orientations, and the new poses are sampled *between* the originals. ``perturb``: training positions
jittered with noise relative to their distance from the centre, re-aimed at the centre with the average up vector.
``parallax``: the spline's poses swung about the object centre to other elevations, alternately up and down by
``parallax_deg`` (kept within ``max_elevation_deg`` of the horizon), so the renders see the object from directions no
training view and no spline view has: new parallax, at a bounded distance from what the 3DGS was trained on.

Across SurfaceSplat cycles (``cycle``, 1-based): ``parallax`` swings the poses of even cycles the other way (down where
cycle 1 went up), so cycle 2 renders directions cycle 1 did not; ``perturb`` draws each cycle's own noise; the
``spline`` poses (the paper's) are the same in every cycle.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from stages import logger
from stages.common import InputError, ProgressFn, no_progress
from stages.scene.model import Scene, View

ExpandMode = Literal["spline", "perturb", "parallax"]
SplineOrientation = Literal["interpolate", "look_at"]


@dataclass
class ExpandPosesConfig:
    """ExpandPoses: how many new poses and how they are made."""

    mode: ExpandMode = "spline"  # spline (between the training cameras) | perturb (jittered) | parallax (other elevations)
    n_views: int = 10  # number of new poses (paper: 10 novel renders per cycle)
    spline_orientation: SplineOrientation = "interpolate"  # interpolate = rotation spline, look_at = aim at centre
    closed_max_gap_deg: float = 90.0  # the cameras form a closed ring when no azimuth gap between them exceeds this
    perturb_sigma: float = 0.1  # std of the position noise, relative to the camera's distance from the centre
    parallax_deg: float = 10.0  # parallax: elevation change of the spline poses about the centre (alternately up, down)
    max_elevation_deg: float = 80.0  # parallax: no new camera beyond this elevation above / below the horizon
    seed: int = 0  # random seed of the perturbation


@dataclass
class ExpandPosesResult:
    """Key figures of ExpandPoses."""

    n_views: int  # new poses written
    mode: str  # mode actually used (spline falls back to perturb with a single training view)
    closed: bool  # whether the spline was periodic (closed ring of cameras)
    n_source_views: int  # distinct training poses used
    mean_nearest_distance: float  # mean distance of a new camera centre to its nearest training camera


# -- cameras.json --------------------------------------------------------------------------------------------------
def read_cameras(path: Path) -> list[View]:
    """Views (no images) from a ``cameras.json`` list of {name, K, c2w, width, height}; split is ``extra``."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "cameras file does not exist")
    try:
        views = [
            View(
                name=str(e["name"]),
                K=np.asarray(e["K"], np.float64).reshape(3, 3),
                c2w=np.asarray(e["c2w"], np.float64).reshape(4, 4),
                width=int(e["width"]),
                height=int(e["height"]),
                image=Path(f"{e['name']}.png"),
                split="extra",
            )
            for e in json.loads(path.read_text())
        ]
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"not a cameras.json list of {{name, K, c2w, width, height}}: {exc}") from exc
    for v in views:
        if not (np.isfinite(v.K).all() and np.isfinite(v.c2w).all()):
            raise InputError(path, f"camera {v.name} has a non-finite pose or intrinsics")
    if len({v.name for v in views}) != len(views):
        raise InputError(path, "camera names are not unique")
    return views


def write_cameras(path: Path, views: list[View]) -> Path:
    """Write views as a ``cameras.json`` list of {name, K, c2w, width, height}."""
    entries = [
        {
            "name": v.name,
            "K": np.asarray(v.K).tolist(),
            "c2w": np.asarray(v.c2w).tolist(),
            "width": int(v.width),
            "height": int(v.height),
        }
        for v in views
    ]
    Path(path).write_text(json.dumps(entries, indent=1))
    return Path(path)


# -- geometry ------------------------------------------------------------------------------------------------------
def average_up(c2ws: np.ndarray) -> np.ndarray:
    """[3] unit world up vector: the mean of the cameras' -y axes (OpenCV y points down)."""
    up = -c2ws[:, :3, 1].mean(axis=0)
    norm = np.linalg.norm(up)
    return up / norm if norm > 1e-8 else np.array([0.0, 0.0, 1.0])


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[4, 4] OpenCV camera-to-world at ``position`` looking at ``target`` with image-up close to ``up``."""
    z = target - position
    z = z / np.linalg.norm(z)
    down = -up - np.dot(-up, z) * z
    if np.linalg.norm(down) < 1e-6:  # looking along the up axis: any perpendicular will do
        helper = np.eye(3)[np.argmin(np.abs(z))]
        down = helper - np.dot(helper, z) * z
    y = down / np.linalg.norm(down)
    x = np.cross(y, z)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], axis=1)
    c2w[:3, 3] = position
    return c2w


def unique_poses(c2ws: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Indices of the first occurrence of each distinct pose (position and rotation within ``tol``)."""
    keep: list[int] = []
    for i, c in enumerate(c2ws):
        if not any(np.abs(c[:3, :4] - c2ws[j, :3, :4]).max() < tol for j in keep):
            keep.append(i)
    return np.asarray(keep, dtype=int)


def ring_order(
    positions: np.ndarray, center: np.ndarray, up: np.ndarray, max_gap_deg: float
) -> tuple[np.ndarray, bool]:
    """Order camera positions [N, 3] by azimuth about ``up`` through ``center``.

    Returns the order and whether the path is closed (no azimuth gap above ``max_gap_deg``); an open path starts
    right after its largest gap.
    """
    a = np.cross(up, np.eye(3)[np.argmin(np.abs(up))])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    rel = positions - center
    azimuth = np.arctan2(rel @ b, rel @ a)
    order = np.argsort(azimuth)
    sorted_az = azimuth[order]
    gaps = np.diff(np.concatenate([sorted_az, sorted_az[:1] + 2 * np.pi]))  # gap after each camera, incl. wrap
    largest = int(np.argmax(gaps))
    closed = len(positions) >= 3 and float(np.degrees(gaps[largest])) <= max_gap_deg
    if not closed:
        order = np.roll(order, -(largest + 1))
    return order, closed


class PoseSpline:
    """Cubic spline through camera positions and a rotation spline through their orientations.

    Args:
        c2ws: [N, 4, 4] ordered camera-to-world poses (N >= 2, distinct).
        closed: periodic path (the last pose connects back to the first).
        length_scale: converts rotation angle (radians) to length in the knot parametrisation.
    """

    def __init__(self, c2ws: np.ndarray, closed: bool, length_scale: float):
        self.closed = closed
        poses = np.concatenate([c2ws, c2ws[:1]]) if closed else c2ws
        rots = Rotation.from_matrix(poses[:, :3, :3])
        step_len = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        step_rot = (rots[1:] * rots[:-1].inv()).magnitude() * length_scale
        self.knots = np.concatenate([[0.0], np.cumsum(np.hypot(step_len, step_rot))])  # [N (+1)]
        self._pos = CubicSpline(self.knots, poses[:, :3, 3], bc_type="periodic" if closed else "not-a-knot")
        self._rot = RotationSpline(self.knots, rots)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """[M, 4, 4] poses at parameters ``t`` [M] in [0, knots[-1]]."""
        t = np.asarray(t, np.float64)
        out = np.tile(np.eye(4), (len(t), 1, 1))
        out[:, :3, :3] = self._rot(t).as_matrix()
        out[:, :3, 3] = self._pos(t)
        return out

    def between_knots(self, n: int) -> np.ndarray:
        """[n] parameters strictly between knots, spread over the intervals in proportion to their length."""
        lengths = np.diff(self.knots)
        share = n * lengths / lengths.sum()
        counts = np.floor(share).astype(int)
        counts[np.argsort(-(share - counts))[: n - counts.sum()]] += 1  # largest remainders
        ts = [self.knots[j] + lengths[j] * np.arange(1, c + 1) / (c + 1) for j, c in enumerate(counts) if c]
        return np.concatenate(ts) if ts else np.zeros(0)


def elevation(position: np.ndarray, center: np.ndarray, up: np.ndarray) -> float:
    """Elevation (degrees) of ``position`` above the plane through ``center`` normal to ``up``."""
    rel = position - center
    return float(np.degrees(np.arcsin(np.clip(rel @ up / np.linalg.norm(rel), -1.0, 1.0))))


def parallax_poses(c2ws: np.ndarray, center: np.ndarray, up: np.ndarray, delta_deg: float,
                   max_deg: float, first_up: bool = True) -> np.ndarray:
    """[M, 4, 4] ``c2ws`` rigidly swung about ``center`` to another elevation: +delta for even, -delta for odd
    indices (the other way round without ``first_up``; the other sign when that would pass ``max_deg``), about the
    horizontal axis through the centre."""
    out = []
    for i, c2w in enumerate(c2ws):
        rel = c2w[:3, 3] - center
        axis = np.cross(rel, up)  # horizontal, perpendicular to the camera's direction: rotating about it lifts it
        if np.linalg.norm(axis) < 1e-8:  # a camera straight above / below the centre: leave it where it is
            out.append(c2w.copy())
            continue
        el = elevation(c2w[:3, 3], center, up)
        delta = delta_deg if (i % 2 == 0) == first_up else -delta_deg
        if abs(el + delta) > max_deg:
            delta = -delta
        delta = float(np.clip(el + delta, -max_deg, max_deg) - el)
        R = Rotation.from_rotvec(np.radians(delta) * axis / np.linalg.norm(axis)).as_matrix()
        moved = np.eye(4)
        moved[:3, :3] = R @ c2w[:3, :3]
        moved[:3, 3] = center + R @ rel
        out.append(moved)
    return np.stack(out) if out else np.zeros((0, 4, 4))


def perturbed_poses(
    c2ws: np.ndarray, center: np.ndarray, up: np.ndarray, n: int, sigma: float, rng: np.random.Generator
) -> np.ndarray:
    """[n, 4, 4] training positions (cycled) + Gaussian noise of std ``sigma`` x their distance, aimed at ``center``."""
    out = []
    for i in range(n):
        pos = c2ws[i % len(c2ws), :3, 3]
        dist = np.linalg.norm(pos - center)
        out.append(look_at(pos + rng.normal(0.0, sigma * dist, 3), center, up))
    return np.stack(out) if out else np.zeros((0, 4, 4))


def cycle_variant(cfg: ExpandPosesConfig, cycle: int) -> int:
    """What of the SurfaceSplat ``cycle`` (1-based) changes the poses: 0 for ``spline`` (the same poses in every
    cycle), the parity for ``parallax`` (even cycles swing the other way), ``cycle - 1`` for ``perturb`` (a seed
    offset). Equal variants give equal poses, so the stage's cache signature carries this, not the cycle."""
    if cycle < 1:
        raise InputError("cycle", f"must be >= 1, got {cycle}")
    if cfg.mode == "parallax":
        return (cycle - 1) % 2
    return cycle - 1 if cfg.mode == "perturb" else 0


def run_expand_poses(
    scene_dir: Path, cfg: ExpandPosesConfig, out_dir: Path, progress: ProgressFn = no_progress, cycle: int = 1
) -> ExpandPosesResult:
    """Make ``cfg.n_views`` new poses from the scene's training cameras and write ``cameras.json``.

    Each new camera takes the intrinsics and image size of its nearest training camera. ``cycle`` is the SurfaceSplat
    cycle the poses are for (:func:`cycle_variant`).
    """
    variant = cycle_variant(cfg, cycle)
    scene = Scene.load(Path(scene_dir))
    train = scene.train_views
    if not train:
        raise InputError(Path(scene_dir) / "scene.json", "scene has no training views")
    all_c2ws = np.stack([v.c2w for v in train])
    keep = unique_poses(all_c2ws)
    train = [train[i] for i in keep]
    c2ws = all_c2ws[keep]
    center = scene.bbox.mean(axis=0)
    up = average_up(c2ws)
    positions = c2ws[:, :3, 3]
    mode, closed = cfg.mode, False
    if mode in ("spline", "parallax") and len(train) < 2:
        logger.warning("ExpandPoses: a single distinct training pose, falling back to perturbation")
        mode = "perturb"
    if mode in ("spline", "parallax"):
        order, closed = ring_order(positions, center, up, cfg.closed_max_gap_deg)
        length_scale = float(np.linalg.norm(positions - center, axis=1).mean())
        spline = PoseSpline(c2ws[order], closed, length_scale)
        new = spline(spline.between_knots(cfg.n_views))
        if cfg.spline_orientation == "look_at":
            new = np.stack([look_at(p[:3, 3], center, up) for p in new]) if len(new) else new
        if mode == "parallax":
            new = parallax_poses(new, center, up, cfg.parallax_deg, cfg.max_elevation_deg, first_up=variant == 0)
    else:
        rng = np.random.default_rng(cfg.seed + variant)
        new = perturbed_poses(c2ws, center, up, cfg.n_views, cfg.perturb_sigma, rng)
    progress(0.5, f"expand poses: {len(new)} {mode} poses")

    views, nearest_d = [], []
    for i, c2w in enumerate(new):
        d = np.linalg.norm(positions - c2w[:3, 3], axis=1)
        src = train[int(np.argmin(d))]
        nearest_d.append(float(d.min()))
        name = f"novel_{i:03d}"
        views.append(
            replace(src, name=name, K=src.K.copy(), c2w=c2w, image=Path(f"{name}.png"), mask=None, normal=None,
                    split="extra")
        )
    write_cameras(Path(out_dir) / "cameras.json", views)
    progress(1.0, "expand poses: done")
    return ExpandPosesResult(
        n_views=len(views),
        mode=mode,
        closed=bool(closed),
        n_source_views=len(train),
        mean_nearest_distance=float(np.mean(nearest_d)) if nearest_d else 0.0,
    )
