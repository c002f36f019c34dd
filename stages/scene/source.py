"""The in-memory *source* scene every loader returns, before selection, downscaling and normalisation.

A loader only parses its format: cameras in the source's own world frame (OpenCV c2w, K in pixels with pixel centres
at +0.5), where each image / mask / normal prior lives, and whatever the format knows about the object's extent.
``stages.scene.prepare`` does the rest once for every format.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import cv2
import numpy as np
import trimesh
from PIL import Image

from stages.common import InputError

ImageRef = Union[Path, np.ndarray]  # a file, or an in-memory array (generated scenes)


@dataclass
class SourceView:
    """One calibrated view as the source describes it."""

    name: str  # unique name, becomes the prepared file stem
    K: np.ndarray  # [3, 3] pinhole intrinsics in pixels (pixel centres at +0.5)
    c2w: np.ndarray  # [4, 4] camera-to-world, OpenCV convention, source world frame
    width: int  # image width in pixels
    height: int  # image height in pixels
    image: ImageRef  # RGB(A) file, or uint8 array [H, W, 3|4]
    mask: Optional[ImageRef] = None  # mask file (any channels, > 127 = object) or uint8 array [H, W]; alpha wins if None
    normal: Optional[Path] = None  # normal prior: .npy float [H, W, 3] or 8-bit .png (n = rgb / 127.5 - 1), camera frame
    depth: Optional[Path] = None  # depth map file as the source stores it (nerfstudio depth_file_path); copied, unused
    split: Optional[str] = None  # the format's own split ("train" / "test" / "val"), None when it has none
    dist: Optional[np.ndarray] = None  # OpenCV distortion (k1, k2, p1, p2[, k3, k4, k5, k6]) to undistort, None = pinhole
    camera_file: Optional[Path] = None  # the file the camera came from (named in error messages)


@dataclass
class SourceScene:
    """Every view of a source plus what the format knows about the object's placement."""

    name: str  # scene name
    format: str  # format name (dtu / blender / ingp / colmap / demo)
    root: str  # folder (or generator name) the scene came from
    views: list[SourceView]  # all views, in the format's canonical order (the order view indices refer to)
    to_world: Optional[np.ndarray] = None  # [4, 4] normalised -> world similarity when the format defines one (DTU)
    bounds: Optional[np.ndarray] = None  # [2, 3] object bounds in world coordinates when the format gives them
    points: Optional[np.ndarray] = None  # [N, 3] sparse points in world coordinates (COLMAP)
    gt_mesh: Optional[trimesh.Trimesh] = None  # ground-truth mesh in world coordinates, if known

    @property
    def has_split(self) -> bool:
        """Whether the format carries its own train/test split."""
        return any(v.split == "test" for v in self.views)


EXIF_ORIENTATION = 0x0112  # EXIF tag: how a viewer rotates / mirrors the stored pixels for display (1 = as stored)


def check_orientation(path: Path, im: Image.Image) -> None:
    """Reject an image whose EXIF Orientation is not 1: its cameras may be for the stored or for the displayed pixels.

    Raises:
        InputError: the tag is present and not 1 (the message says how to fix the file).
    """
    orientation = im.getexif().get(EXIF_ORIENTATION, 1)
    if orientation != 1:
        raise InputError(path, f"EXIF orientation {orientation} (a rotated or mirrored display) is not supported: "
                               "cameras may be for the stored or the displayed pixels; store the pixels upright with "
                               "orientation 1 (e.g. `mogrify -auto-orient`) and cameras for them, or drop the tag "
                               "(`exiftool -Orientation=1 -n`) if the cameras are for the stored pixels")  # fmt: skip


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file from its header only (stored pixels; see ``check_orientation``).

    Raises:
        InputError: the file is missing, not a readable image, or has a non-identity EXIF orientation.
    """
    if not path.is_file():
        raise InputError(path, "missing image file")
    try:
        with Image.open(path) as im:
            check_orientation(path, im)
            return int(im.width), int(im.height)
    except InputError:
        raise
    except Exception as e:  # PIL raises many types for garbage files
        raise InputError(path, f"unreadable or corrupt image ({type(e).__name__})") from e


def read_rgba(ref: ImageRef) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Decode an image into uint8 RGB [H, W, 3] and its alpha [H, W] (uint8) when it has one (stored pixel order:
    a file with a non-identity EXIF orientation is rejected, ``check_orientation``)."""
    if isinstance(ref, np.ndarray):
        img = ref
    else:
        image_size(ref)
        img = cv2.imread(str(ref), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(ref, "unreadable or corrupt image")
        if img.dtype == np.uint16:
            img = (img // 257).astype(np.uint8)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if img.shape[2] == 4:
        return np.ascontiguousarray(img[..., :3]), np.ascontiguousarray(img[..., 3])
    return img, None


def read_mask(ref: ImageRef) -> np.ndarray:
    """Decode a mask into uint8 [H, W] (255 = object); colour masks use their brightest channel."""
    if isinstance(ref, np.ndarray):
        return ref
    m = cv2.imread(str(ref), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise InputError(ref, "unreadable or corrupt mask")
    if m.dtype == np.uint16:
        m = (m // 257).astype(np.uint8)
    if m.ndim == 3:
        m = m[..., 3] if m.shape[2] == 4 else np.maximum(np.maximum(m[..., 0], m[..., 1]), m[..., 2])
    return m


def read_normal(path: Path) -> np.ndarray:
    """Decode a normal prior into float32 [H, W, 3] unit vectors (camera frame, OpenCV)."""
    if path.suffix.lower() == ".npy":
        try:
            n = np.load(path).astype(np.float32)
        except Exception as e:
            raise InputError(path, f"unreadable normal map ({type(e).__name__})") from e
    else:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(path, "unreadable or corrupt normal map")
        n = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 127.5 - 1.0
    if n.ndim != 3 or n.shape[2] != 3:
        raise InputError(path, f"normal map must be [H, W, 3], got {list(n.shape)}")
    if not np.isfinite(n).all():
        raise InputError(path, "normal map has non-finite values")
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-8)


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")  # image files a folder listing picks up (any case)


def list_images(folder: Path) -> list[Path]:
    """Image files of a folder in sorted order."""
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


NORMAL_FOLDERS = ("normals", "normal")  # folders of the scene root that hold normal priors, in the order searched


def inside_folder(root: Path, path: Path, listed_in: Any) -> Path:
    """``root / path`` (``path`` relative to ``root`` or absolute), checked to be a file a scene may read: inside its
    folder and not hidden, exactly the files the source fingerprint covers (``stages.scene.fingerprint``).

    Raises:
        InputError: ``path`` is absolute outside ``root``, climbs out with ``..`` or passes through a hidden name.
    """
    full = Path(root) / path
    try:
        rel = full.relative_to(root)
    except ValueError:
        rel = None
    if rel is None or ".." in rel.parts:
        raise InputError(os.path.normpath(full), f"outside the scene folder {root} (listed in {listed_in}); a scene "
                                                 "reads only its own files")  # fmt: skip
    if any(part.startswith(".") for part in rel.parts):
        raise InputError(full, f"hidden file (listed in {listed_in}); a scene reads only its non-hidden files")
    return full


def find_normal(root: Path, relative: Path) -> Optional[Path]:
    """Normal prior of an image: ``<root>/normal[s]/<relative without suffix>.{npy,png}``, else ``.../<stem>.*``."""
    for folder in NORMAL_FOLDERS:
        base = root / folder
        if not base.is_dir():
            continue
        for stem in (relative.with_suffix(""), Path(relative.stem)):
            for ext in (".npy", ".png"):
                p = base / stem.with_name(stem.name + ext)
                if p.is_file():
                    return p
    return None


def find_mask(root: Path, image: Path) -> Optional[Path]:
    """Optional mask of an image in ``<root>/masks/``: ``<stem>.png`` or COLMAP's ``<image name>.png``."""
    for name in (image.stem + ".png", image.name + ".png"):
        p = root / "masks" / name
        if p.is_file():
            return p
    return None


FOV_RANGE = (1.0, 170.0)  # degrees: a plausible pinhole field of view (outside it the focal length is wrong)


def check_camera(view: SourceView, tol: float = 1e-3) -> SourceView:
    """Validate a view's camera and snap its rotation to the nearest exact rotation.

    Raises:
        InputError: non-finite K or pose, non-positive focal length, a field of view outside ``FOV_RANGE``, or a
            rotation that is not orthonormal with det 1.
    """
    where = view.camera_file or view.name
    K, c2w = np.asarray(view.K, np.float64), np.asarray(view.c2w, np.float64)
    if K.shape != (3, 3) or c2w.shape != (4, 4):
        raise InputError(where, f"view {view.name}: K must be 3x3 and the pose 4x4")
    if not (np.isfinite(K).all() and np.isfinite(c2w).all()):
        raise InputError(where, f"view {view.name}: non-finite camera (NaN or inf in K or pose)")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(where, f"view {view.name}: focal length must be positive, got {K[0, 0]:g}, {K[1, 1]:g}")
    for axis, focal, size in (("horizontal", K[0, 0], view.width), ("vertical", K[1, 1], view.height)):
        fov = float(np.degrees(2.0 * np.arctan2(0.5 * size, focal)))
        if not FOV_RANGE[0] <= fov <= FOV_RANGE[1]:
            raise InputError(where, f"view {view.name}: {axis} field of view {fov:.3g} degrees (focal {focal:g} px for "
                                    f"{size} px) is outside {FOV_RANGE[0]:g}..{FOV_RANGE[1]:g} degrees")
    R = c2w[:3, :3]
    ortho_err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if ortho_err > tol or abs(det - 1.0) > tol or not np.allclose(c2w[3], [0, 0, 0, 1], atol=tol):
        raise InputError(
            where, f"view {view.name}: non-rigid pose (rotation error {ortho_err:.2g}, det {det:.4g}); expected a rotation"
        )
    u, _, vt = np.linalg.svd(R)
    c2w = c2w.copy()
    c2w[:3, :3] = u @ vt
    c2w[3] = [0, 0, 0, 1]
    view.K, view.c2w = K, c2w
    return view


def check_views(scene: SourceScene) -> None:
    """Every view has its own image file and a unique name.

    Raises:
        InputError: two views read the same image file, or share a name (the prepared file stem).
    """
    first: dict[object, SourceView] = {}
    for v in scene.views:
        if isinstance(v.image, Path):
            key = v.image.resolve()
            if key in first:
                raise InputError(v.camera_file or scene.root,
                                 f"views {first[key].name} and {v.name} use the same image file {v.image}")
            first[key] = v
    names: dict[str, SourceView] = {}
    for v in scene.views:
        if v.name in names:
            raise InputError(v.camera_file or scene.root,
                             f"two views are named {v.name!r} (image stems must be unique)")
        names[v.name] = v


def pinhole_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """[3, 3] pinhole intrinsics."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips y and z: OpenGL/Blender camera axes <-> OpenCV camera axes


def load_gt_mesh(root: Path, name: str = "gt_mesh.ply") -> Optional[trimesh.Trimesh]:
    """Optional ground-truth mesh ``<root>/<name>`` (source world coordinates)."""
    path = root / name
    if not path.is_file():
        return None
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:
        raise InputError(path, f"unreadable mesh ({type(e).__name__})") from e
    if len(mesh.faces) == 0:
        raise InputError(path, "ground-truth mesh has no faces")
    return mesh
