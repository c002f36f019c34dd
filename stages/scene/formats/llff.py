"""LLFF layout (local light field fusion; NeRF's real forward-facing scenes)::

    poses_bounds.npy   float [N, 17]: per view a row-major 3x5 matrix [R | t | hwf] and the near / far depth bounds.
                       R's columns are the camera's down, right and backward axes in world coordinates, t its
                       centre, hwf = (height, width, focal length in pixels) of the full-resolution images
    images/            the N images (.jpg / .png), sorted order = row order; without it images_<k>/ (LLFF's
                       downscaled copies, the smallest k there is), the focal scaled by the actual image size
    masks/<stem>.png   optional masks (white = object)
    normal[s]/<stem>.* optional normal priors
    gt_mesh.ply        optional ground-truth mesh (world coordinates)

LLFF has one focal length and no principal point: it is the image centre (pixel centres at +0.5). The near / far
bounds must be finite but are not used (the object's extent comes from the masks or the camera rig). There is no
train/test split. Use ``scene.downscale`` rather than ``images_<k>/`` when both exist: ``images/`` is read first.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from stages.common import InputError
from stages.scene.source import (
    SourceScene, SourceView, check_camera, find_mask, find_normal, image_size, list_images, load_gt_mesh,
    pinhole_K,
)

CAMERA_FILE = "poses_bounds.npy"
SIZE_TOL = 0.02  # relative disagreement of the width and height scales of an images_<k>/ image that is accepted


def detect(folder: Path) -> bool:
    return (folder / CAMERA_FILE).is_file()


def llff_to_c2w(P: np.ndarray) -> np.ndarray:
    """[4, 4] OpenCV camera-to-world (x right, y down, z forward) from LLFF's [down | right | back | t] [3, 4]."""
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = P[:, 1], P[:, 0], -P[:, 2], P[:, 3]
    return c2w


def image_folder(folder: Path) -> Path:
    """``images/``, else the ``images_<k>/`` with the smallest k."""
    if (folder / "images").is_dir():
        return folder / "images"
    scaled = sorted((int(m.group(1)), d) for d in folder.iterdir() if d.is_dir()
                    and (m := re.fullmatch(r"images_(\d+)", d.name)))  # fmt: skip
    if not scaled:
        raise InputError(folder / "images", f"missing image folder (images/ or images_<k>/ beside {CAMERA_FILE})")
    return scaled[0][1]


def load(folder: Path) -> SourceScene:
    cam_path = folder / CAMERA_FILE
    try:
        data = np.load(cam_path, allow_pickle=False)
    except Exception as e:
        raise InputError(cam_path, f"unreadable camera file ({type(e).__name__})") from e
    if data.ndim != 2 or data.shape[1] != 17:
        raise InputError(cam_path, f"expected an N x 17 array (3x5 pose + near, far per view), got {list(data.shape)}")
    data = data.astype(np.float64)
    if not np.isfinite(data).all():
        raise InputError(cam_path, "non-finite values (NaN or inf)")
    image_dir = image_folder(folder)
    images = list_images(image_dir)
    if len(images) != len(data):
        raise InputError(image_dir, f"{len(images)} images but {len(data)} cameras in {CAMERA_FILE}")
    views = []
    for row, img in zip(data, images):
        P = row[:15].reshape(3, 5)
        H, W, f = P[:, 4]
        w, h = image_size(img)
        sx, sy = w / W if W > 0 else 0.0, h / H if H > 0 else 0.0
        if min(sx, sy) <= 0 or abs(sx - sy) > SIZE_TOL * max(sx, sy):
            raise InputError(img, f"image is {w}x{h} but {CAMERA_FILE} says {W:g}x{H:g} (width x height), not a "
                                  "uniformly scaled copy")  # fmt: skip
        view = SourceView(
            name=img.stem, K=pinhole_K(f * sx, f * sy, 0.5 * w, 0.5 * h), c2w=llff_to_c2w(P[:, :4]), width=w,
            height=h, image=img, mask=find_mask(folder, img), normal=find_normal(folder, Path(img.name)),
            camera_file=cam_path,
        )
        views.append(check_camera(view))
    return SourceScene(name=folder.name, format="llff", root=str(folder), views=views, gt_mesh=load_gt_mesh(folder))
