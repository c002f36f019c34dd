"""COLMAP layout::

    sparse/0/ (or sparse/)   cameras, images, points3D as .bin or .txt (read with pycolmap.Reconstruction)
    images/<name>            the images the model names (unregistered images in the folder are ignored)
    masks/<stem>.png or masks/<name>.png   optional masks (white = object)
    normal[s]/<stem>.*       optional normal priors
    gt_mesh.ply              optional ground-truth mesh (world coordinates)

PINHOLE / SIMPLE_PINHOLE are used as they are; SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV are undistorted with
OpenCV; other models (fisheye, ...) are rejected. Views are ordered by image name. COLMAP's pixel centres are at +0.5,
like ours.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import pycolmap

from stages.common import InputError
from stages.scene.source import SourceScene, SourceView, check_camera, find_mask, find_normal, load_gt_mesh, pinhole_K

CAMERA_NAMES = ("cameras.bin", "cameras.txt")
MODEL_FILES = ("cameras", "images", "points3D")  # the files of a model, each as .bin or .txt


def sparse_dir(folder: Path) -> Optional[Path]:
    """The model folder: ``sparse/0`` or ``sparse``."""
    for d in (folder / "sparse" / "0", folder / "sparse"):
        if any((d / n).is_file() for n in CAMERA_NAMES):
            return d
    return None


def detect(folder: Path) -> bool:
    return sparse_dir(folder) is not None


def camera_to_cv(cam: "pycolmap.Camera", where: Path) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """K [3, 3] and OpenCV distortion (or None) of a COLMAP camera."""
    m, p = cam.model.name, np.asarray(cam.params, np.float64)
    if m == "SIMPLE_PINHOLE":
        return pinhole_K(p[0], p[0], p[1], p[2]), None
    if m == "PINHOLE":
        return pinhole_K(*p[:4]), None
    if m == "SIMPLE_RADIAL":
        return pinhole_K(p[0], p[0], p[1], p[2]), np.array([p[3], 0.0, 0.0, 0.0])
    if m == "RADIAL":
        return pinhole_K(p[0], p[0], p[1], p[2]), np.array([p[3], p[4], 0.0, 0.0])
    if m in ("OPENCV", "FULL_OPENCV"):
        return pinhole_K(*p[:4]), p[4:].copy()
    raise InputError(where, f"camera model {m} is not supported (run colmap image_undistorter first)")


def load(folder: Path) -> SourceScene:
    model_dir = sparse_dir(folder)
    assert model_dir is not None
    cam_file = next(model_dir / n for n in CAMERA_NAMES if (model_dir / n).is_file())
    ext = cam_file.suffix
    missing = [f"{n}{ext}" for n in MODEL_FILES if not (model_dir / f"{n}{ext}").is_file()]
    if missing:
        raise InputError(model_dir, f"incomplete COLMAP model: {cam_file.name} without {' and '.join(missing)}")
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:
        raise InputError(model_dir, f"unreadable COLMAP model ({e})") from e
    image_dir = folder / "images"
    views = []
    for img in sorted(rec.images.values(), key=lambda im: im.name):
        if not img.has_pose:
            continue
        path = image_dir / img.name
        if not path.is_file():
            raise InputError(path, "missing image file (listed in the COLMAP model)")
        cam = rec.cameras[img.camera_id]
        K, dist = camera_to_cv(cam, cam_file)
        pose = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        w2c = np.eye(4)
        w2c[:3] = pose.matrix()
        view = SourceView(
            name=Path(img.name).stem, K=K, c2w=np.linalg.inv(w2c), width=int(cam.width), height=int(cam.height),
            image=path, mask=find_mask(folder, path), normal=find_normal(folder, Path(img.name)), dist=dist,
            camera_file=cam_file,
        )
        views.append(check_camera(view))
    if not views:
        raise InputError(model_dir, "the COLMAP model has no registered images")
    points = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    return SourceScene(
        name=folder.name, format="colmap", root=str(folder), views=views, points=points if len(points) else None,
        gt_mesh=load_gt_mesh(folder),
    )
