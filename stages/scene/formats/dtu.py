"""DTU / NeuS layout::

    cameras_sphere.npz   world_mat_i (K[R|t] padded to 4x4, world -> pixels), scale_mat_i (unit sphere -> world)
    image/ or images/    RGB images, sorted order = camera index
    mask/                optional masks (RGB or grey, white = object), sorted order = camera index
    normal[s]/<stem>.*   optional normal priors (see ``stages.scene.loaders``)
    gt_mesh.ply          optional ground-truth mesh (world coordinates)

NeuS treats pixel index i as image coordinate i (pixel centres on integers); we add 0.5 to the principal point.
"""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from stages.common import InputError
from stages.scene.source import (
    SourceScene, SourceView, check_camera, find_normal, image_size, list_images, load_gt_mesh,
)

CAMERA_FILE = "cameras_sphere.npz"
SKEW_TOL = 1e-3  # |skew| / fx below which skew is dropped; above it the camera is rejected


def detect(folder: Path) -> bool:
    return (folder / CAMERA_FILE).is_file()


def decompose(P: np.ndarray, where: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Split a 3x4 projection matrix into K [3, 3] (pixel centres at +0.5) and c2w [4, 4] (OpenCV)."""
    if not np.isfinite(P).all():
        raise InputError(where, f"view {name}: non-finite camera (NaN or inf in world_mat)")
    try:
        K, R, t = cv2.decomposeProjectionMatrix(P[:3, :4].astype(np.float64))[:3]
    except cv2.error as e:
        raise InputError(where, f"view {name}: world_mat is not a valid projection matrix") from e
    if not np.isfinite(K).all() or abs(K[2, 2]) < 1e-12:  # a zero or rank-deficient world_mat
        raise InputError(where, f"view {name}: world_mat is not a valid projection matrix (degenerate intrinsics)")
    K = K / K[2, 2]
    if abs(K[0, 1]) > SKEW_TOL * abs(K[0, 0]):
        raise InputError(where, f"view {name}: skewed intrinsics (skew {K[0, 1]:.3g}) are not supported")
    K[0, 1] = 0.0
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = (t[:3] / t[3])[:, 0]
    return K, c2w


def load(folder: Path) -> SourceScene:
    cam_path = folder / CAMERA_FILE
    try:
        cams = dict(np.load(cam_path))
    except Exception as e:
        raise InputError(cam_path, f"unreadable camera file ({type(e).__name__})") from e
    idx = sorted(int(m.group(1)) for k in cams if (m := re.fullmatch(r"world_mat_(\d+)", k)))
    if not idx or idx != list(range(len(idx))):
        raise InputError(cam_path, "expected world_mat_0 ... world_mat_{n-1}")
    image_dir = next((folder / d for d in ("image", "images") if (folder / d).is_dir()), None)
    if image_dir is None:
        raise InputError(folder / "image", "missing image folder (image/ or images/)")
    images = list_images(image_dir)
    if len(images) != len(idx):
        raise InputError(image_dir, f"{len(images)} images but {len(idx)} cameras in {CAMERA_FILE}")
    masks: list = [None] * len(idx)
    if (folder / "mask").is_dir():
        masks = list_images(folder / "mask")
        if len(masks) != len(idx):
            raise InputError(folder / "mask", f"{len(masks)} masks but {len(idx)} cameras in {CAMERA_FILE}")
    if "scale_mat_0" in cams:
        to_world = np.asarray(cams["scale_mat_0"], np.float64)
        if not np.isfinite(to_world).all():
            raise InputError(cam_path, "non-finite scale_mat_0")
    else:
        to_world = None
    views = []
    for i, img, mask in zip(idx, images, masks):
        K, c2w = decompose(np.asarray(cams[f"world_mat_{i}"]), cam_path, img.stem)
        w, h = image_size(img)
        view = SourceView(
            name=img.stem, K=K, c2w=c2w, width=w, height=h, image=img, mask=mask,
            normal=find_normal(folder, img.relative_to(image_dir)), camera_file=cam_path,
        )
        views.append(check_camera(view))
    return SourceScene(
        name=folder.name, format="dtu", root=str(folder), views=views, to_world=to_world, gt_mesh=load_gt_mesh(folder)
    )
