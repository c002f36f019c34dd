"""Detect a source folder's format and parse it into a ``SourceScene`` (cameras in the source world frame).

Formats (each module's docstring gives its exact layout):

- ``dtu``: DTU / NeuS, ``cameras_sphere.npz`` + ``image/`` or ``images/`` + optional ``mask/``.
- ``blender``: NeRF synthetic, ``transforms_{train,test,val}.json`` (``camera_angle_x``, OpenGL poses, RGBA images).
- ``mobilebrick``: MobileBrick sequence, ``image/`` + ``intrinsic/`` + ``pose/`` (+ ``mask/``, ``mesh/gt_mesh.ply``).
- ``ingp``: instant-ngp / nerfstudio, ``transforms.json`` (``fl_x``/``fl_y``/``cx``/``cy``/``w``/``h``, optional
  distortion; nerfstudio's ``mask_path``, ``depth_file_path``, ``applied_transform``).
- ``llff``: ``poses_bounds.npy`` + ``images/`` (or ``images_<k>/``); read before a ``sparse/0`` beside it.
- ``colmap``: ``sparse/0`` (or ``sparse/``) binary or text model + ``images/``.

Optional extras, the same for every format:

- Normal priors: a ``normals/`` (or ``normal/``) folder in the scene root holding, per image, ``<stem>.npy``
  (float [H, W, 3]) or ``<stem>.png`` (8-bit RGB, n = rgb / 127.5 - 1), unit normals in the *camera* frame of that
  image (OpenCV: x right, y down, z forward), same size as the image. ``normals/<relative image path>.npy`` is tried
  first (e.g. ``normals/train/r_0.npy`` for Blender), then ``normals/<stem>.npy``.
- Masks for formats without their own (COLMAP, instant-ngp without alpha): ``masks/<stem>.png``, white = object.
- ``gt_mesh.ply``: ground-truth mesh in the source's world coordinates (MobileBrick: ``mesh/gt_mesh.ply``).
"""
from __future__ import annotations

from pathlib import Path
from types import ModuleType

from stages.common import InputError
from stages.scene.formats import blender, colmap, dtu, ingp, llff, mobilebrick
from stages.scene.source import SourceScene, check_views, inside_folder

# Detection order matters: a Blender folder may also hold a transforms.json, an LLFF folder a sparse/0.
FORMATS: dict[str, ModuleType] = {
    "dtu": dtu, "mobilebrick": mobilebrick, "blender": blender, "ingp": ingp, "llff": llff, "colmap": colmap,
}
SIGNATURES = ("cameras_sphere.npz (dtu), image/ + intrinsic/ + pose/ (mobilebrick), transforms_train.json (blender), "
              "transforms.json (ingp), poses_bounds.npy (llff), sparse/0 (colmap)")


def detect_format(folder: Path) -> str:
    """Name of the first format whose files the folder has.

    Raises:
        InputError: the folder does not exist or matches no format.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "scene folder does not exist")
    for name, module in FORMATS.items():
        if module.detect(folder):
            return name
    raise InputError(folder, f"unknown scene format: expected one of {SIGNATURES}")


def load_source(folder: Path, fmt: str = "auto") -> SourceScene:
    """Parse a source folder (format detected when ``fmt`` is ``auto``) and validate its cameras and file lists."""
    folder = Path(folder).resolve()
    if fmt == "auto":
        fmt = detect_format(folder)
    elif fmt not in FORMATS:
        raise InputError(folder, f"unknown scene format {fmt!r}: expected auto or one of {sorted(FORMATS)}")
    elif not FORMATS[fmt].detect(folder):
        raise InputError(folder, f"not a {fmt} scene: expected {SIGNATURES}")
    scene = FORMATS[fmt].load(folder)
    if not scene.views:
        raise InputError(folder, "the scene has no views")
    for view in scene.views:
        for path in (view.image, view.mask, view.normal, view.depth):
            if isinstance(path, Path):
                inside_folder(folder, path, view.camera_file.name if view.camera_file else view.name)
    check_views(scene)
    return scene
