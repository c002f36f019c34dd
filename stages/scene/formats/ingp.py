"""instant-ngp / nerfstudio layout::

    transforms.json   fl_x, fl_y, cx, cy, w, h (or camera_angle_x/_y), optional k1 k2 [k3] p1 p2 (OpenCV radial +
                      tangential distortion: images are undistorted with OpenCV), optional "aabb" [[min], [max]] object
                      bounds in world coordinates, or instant-ngp's "scale" / "offset" (the object lies in the unit
                      cube [0, 1]^3 after p * scale + offset); frames[{file_path, transform_matrix (OpenGL c2w),
                      optional per-frame intrinsics overriding the top level, nerfstudio's optional mask_path
                      and depth_file_path}], nerfstudio's optional "applied_transform" (3x4 or 4x4)
    images            wherever file_path points (RGBA: alpha = mask), optional masks/<stem>.png
    normal[s]/<stem>.*   optional normal priors
    gt_mesh.ply       optional ground-truth mesh (world coordinates)

Fisheye cameras are rejected. Principal point and pixel centres follow instant-ngp (pixel centres at +0.5).

nerfstudio's extras: ``mask_path`` is the view's mask (white = object, like ``masks/``; it wins over alpha and
``masks/``); ``depth_file_path`` is copied into the prepared scene and recorded on the view (no stage reads it yet);
``applied_transform`` is nerfstudio's map from the original data's coordinates (e.g. the COLMAP model's) to the
coordinates the file's poses are saved in (``ns-process-data`` writes it), so it is undone: the world frame is the
original capture's; ``gt_mesh.ply``, results and exports are in that frame, while ``aabb`` / ``scale`` / ``offset``
are read in the saved coordinates and mapped back like the poses. nerfstudio's ``applied_scale`` is not read.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Optional

import numpy as np

from stages.common import InputError
from stages.scene.formats.nerf_json import frame_c2w, frame_file, frame_image, read_json
from stages.scene.normalize import transform_bounds
from stages.scene.source import (
    SourceScene, SourceView, check_camera, find_mask, find_normal, image_size, load_gt_mesh, pinhole_K,
)

CAMERA_FILE = "transforms.json"
DIST_KEYS = ("k1", "k2", "p1", "p2", "k3")  # OpenCV order


def detect(folder: Path) -> bool:
    return (folder / CAMERA_FILE).is_file()


def intrinsics(meta: dict[str, Any], w: int, h: int, where: Path) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """K [3, 3] and OpenCV distortion (or None) from merged top-level / frame keys."""
    try:
        return _intrinsics(meta, w, h, where)
    except (TypeError, ValueError) as e:
        raise InputError(where, f"malformed intrinsics ({e})") from None


def _intrinsics(meta: dict[str, Any], w: int, h: int, where: Path) -> tuple[np.ndarray, Optional[np.ndarray]]:
    if meta.get("is_fisheye") or "FISHEYE" in str(meta.get("camera_model", "")).upper():
        raise InputError(where, "fisheye cameras are not supported; undistort the images first")
    if "fl_x" in meta:
        fx = float(meta["fl_x"])
        fy = float(meta.get("fl_y", fx))
    elif "camera_angle_x" in meta:
        fx = 0.5 * w / math.tan(0.5 * float(meta["camera_angle_x"]))
        fy = 0.5 * h / math.tan(0.5 * float(meta["camera_angle_y"])) if "camera_angle_y" in meta else fx
    else:
        raise InputError(where, "no focal length (fl_x or camera_angle_x)")
    K = pinhole_K(fx, fy, float(meta.get("cx", 0.5 * w)), float(meta.get("cy", 0.5 * h)))
    dist = np.array([float(meta.get(k, 0.0)) for k in DIST_KEYS])
    return K, (dist if np.any(dist != 0) else None)


def object_bounds(data: dict[str, Any], where: Path) -> Optional[np.ndarray]:
    """[2, 3] world bounds from "aabb", else from instant-ngp's scale / offset, else None."""
    if "aabb" in data:
        b = np.asarray(data["aabb"], np.float64)
        if b.shape != (2, 3) or not np.isfinite(b).all() or np.any(b[1] <= b[0]):
            raise InputError(where, f"'aabb' must be [[xmin, ymin, zmin], [xmax, ymax, zmax]], got {data['aabb']}")
        return b
    if "scale" in data or "offset" in data:
        try:
            scale = float(data.get("scale", 0.33))
            offset = np.broadcast_to(np.asarray(data.get("offset", 0.5), np.float64), (3,))
        except (TypeError, ValueError) as e:
            raise InputError(where, f"'scale' must be a number and 'offset' a number or [x, y, z] ({e})") from None
        if not (math.isfinite(scale) and scale > 0):
            raise InputError(where, f"'scale' must be a positive number, got {data.get('scale')}")
        if not np.isfinite(offset).all():
            raise InputError(where, f"'offset' must be finite, got {data.get('offset')}")
        return np.stack([(0.0 - offset) / scale, (1.0 - offset) / scale])
    return None


def original_from_saved(data: dict[str, Any], where: Path) -> Optional[np.ndarray]:
    """[4, 4] inverse of nerfstudio's ``applied_transform`` (original -> saved coordinates), or None without one.

    Raises:
        InputError: not a 3x4 / 4x4 finite similarity (rotation times a positive scale, plus a translation).
    """
    if "applied_transform" not in data:
        return None
    bad = "'applied_transform' must be a 3x4 or 4x4 rotation (times a scale) and translation"
    try:
        A = np.asarray(data["applied_transform"], np.float64)
    except (TypeError, ValueError):
        raise InputError(where, bad) from None
    if A.shape == (3, 4):
        A = np.vstack([A, [0.0, 0.0, 0.0, 1.0]])
    if A.shape != (4, 4) or not np.isfinite(A).all():
        raise InputError(where, f"{bad}, got shape {list(A.shape)}")
    M = A[:3, :3]
    det = float(np.linalg.det(M))
    s2 = float(np.cbrt(det)) ** 2
    if det <= 0 or np.abs(M.T @ M - s2 * np.eye(3)).max() > 1e-3 * s2 or not np.allclose(A[3], [0, 0, 0, 1]):
        raise InputError(where, f"{bad} (a mirror or shear cannot map cameras)")
    return np.linalg.inv(A)


def undo_applied(c2w: np.ndarray, T: Optional[np.ndarray]) -> np.ndarray:
    """[4, 4] OpenCV camera-to-world in the original frame from one in nerfstudio's saved frame (``T``: saved ->
    original similarity, None = the same frame); the rotation stays a rotation."""
    if T is None:
        return c2w
    out = T @ c2w
    out[:3, :3] /= np.cbrt(np.linalg.det(T[:3, :3]))
    return out


def load(folder: Path) -> SourceScene:
    path = folder / CAMERA_FILE
    data = read_json(path)
    T = original_from_saved(data, path)
    top = {k: v for k, v in data.items() if k != "frames"}
    views = []
    for frame in data["frames"]:
        img = frame_image(folder, frame, path)
        meta = {**top, **frame}
        w, h = image_size(img)
        if ("w" in meta and meta["w"] != w) or ("h" in meta and meta["h"] != h):
            raise InputError(img, f"image is {w}x{h} but {CAMERA_FILE} says {meta.get('w')}x{meta.get('h')}")
        K, dist = intrinsics(meta, w, h, path)
        mask = frame_file(folder, frame, "mask_path", path)
        view = SourceView(
            name=img.stem, K=K, c2w=undo_applied(frame_c2w(frame, path), T), width=w, height=h, image=img,
            mask=mask or find_mask(folder, img), normal=find_normal(folder, Path(img.name)),
            depth=frame_file(folder, frame, "depth_file_path", path), dist=dist, camera_file=path,
        )
        views.append(check_camera(view))
    bounds = object_bounds(data, path)
    return SourceScene(
        name=folder.name, format="ingp", root=str(folder), views=views,
        bounds=bounds if bounds is None or T is None else transform_bounds(T, bounds), gt_mesh=load_gt_mesh(folder),
    )
