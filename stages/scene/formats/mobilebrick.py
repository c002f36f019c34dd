"""MobileBrick layout (one sequence of the SurfaceSplat paper's main benchmark, metric units)::

    image/<stem>.jpg      RGB images (.jpg or .png), sorted order = view index
    intrinsic/<stem>.txt  3x3 K of that image (OpenCV: pixel centres on integers, so 0.5 is added here)
    pose/<stem>.txt       4x4 camera-to-world of that image, OpenCV axes (x right, y down, z forward), metres
    mask/<stem>.png       optional object masks (white = object), one per image when the folder exists
    mesh/gt_mesh.ply      optional ground-truth mesh (world coordinates, metres), scored by Evaluate
    normal[s]/<stem>.*    optional normal priors

The sequence's other files (``arkit_depth/``, ``gt_depth/``, ``cameras.npz``, ``visibility_mask.npy``) are not read
(they are still part of the scene's fingerprint, as every file of the folder is). There is no train/test split.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.common import InputError
from stages.scene.source import (
    SourceScene, SourceView, check_camera, find_normal, image_size, list_images, load_gt_mesh,
)

FOLDERS = ("image", "intrinsic", "pose")
GT_MESH = "mesh/gt_mesh.ply"


def detect(folder: Path) -> bool:
    return all((folder / d).is_dir() for d in FOLDERS)


def read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A whitespace-separated text matrix of ``shape``.

    Raises:
        InputError: the file is missing, unparsable, of another shape or not finite.
    """
    if not path.is_file():
        raise InputError(path, "missing file (every image needs its intrinsic/ and pose/ .txt)")
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise InputError(path, f"unreadable matrix ({e})") from None
    if m.shape != shape:
        raise InputError(path, f"expected a {shape[0]}x{shape[1]} matrix, got {m.shape[0]}x{m.shape[1]}")
    if not np.isfinite(m).all():
        raise InputError(path, "non-finite values (NaN or inf)")
    return m


def load(folder: Path) -> SourceScene:
    images = list_images(folder / "image")
    if not images:
        raise InputError(folder / "image", "no images (.jpg / .png)")
    views = []
    for img in images:
        K_file = folder / "intrinsic" / f"{img.stem}.txt"
        K = read_matrix(K_file, (3, 3))
        if not (np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0 and abs(K[0, 1]) <= 1e-6 * abs(K[0, 0])):
            raise InputError(K_file, "expected a pinhole K [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
        K[:2, 2] += 0.5  # OpenCV puts pixel centres on integers, we at +0.5
        pose_file = folder / "pose" / f"{img.stem}.txt"
        mask = None
        if (folder / "mask").is_dir():
            mask = folder / "mask" / f"{img.stem}.png"
            if not mask.is_file():
                raise InputError(mask, f"missing mask of {img.name} (mask/ holds one per image)")
        w, h = image_size(img)
        view = SourceView(
            name=img.stem, K=K, c2w=read_matrix(pose_file, (4, 4)), width=w, height=h, image=img, mask=mask,
            normal=find_normal(folder, Path(img.name)), camera_file=pose_file,
        )
        views.append(check_camera(view))
    return SourceScene(name=folder.name, format="mobilebrick", root=str(folder), views=views,
                       gt_mesh=load_gt_mesh(folder, GT_MESH))
