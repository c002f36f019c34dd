"""The scene's cameras (world frame) for other tools: a nerfstudio dataset and a COLMAP text model, sharing images.

Layout of the folder (a valid nerfstudio dataset and a valid COLMAP dataset at once)::

    images/<view>.<ext>  the prepared images, in their encoding (the resolution the intrinsics refer to)
    masks/<view>.png     the prepared masks, when the scene has them
    transforms.json      nerfstudio: camera_model OPENCV (no distortion), per-frame fl_x fl_y cx cy w h,
                         transform_matrix = camera-to-world in OpenGL axes (x right, y up, z back), mask_path,
                         train_filenames / val_filenames / test_filenames (held-out views as val and test)
    sparse/0/            COLMAP text model: cameras.txt (PINHOLE), images.txt (world-to-camera qw qx qy qz tx ty tz),
                         empty points3D.txt

Pixel centres are at +0.5 in both tools, as in the prepared scene, so K is written as it is.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from stages.scene.model import Scene, View
from stages.scene.normalize import c2w_to_world
from stages.scene.source import GL_TO_CV
from stages.scene.writers import write_colmap_model


def image_path(view: View) -> str:
    """``images/<view>.<ext>``: where a view's prepared image goes, keeping its encoding (JPEG stays JPEG)."""
    return f"images/{view.name}{view.image.suffix}"


def write_nerfstudio(scene: Scene, folder: Path) -> Path:
    """``transforms.json`` (see the module docstring) naming ``images/<view>.<ext>`` and ``masks/<view>.png``."""
    views = scene.train_views + scene.test_views
    frames = []
    for v in views:
        frame = {
            "file_path": image_path(v),
            "transform_matrix": (c2w_to_world(v.c2w, scene.to_world) @ GL_TO_CV).tolist(),
            "fl_x": float(v.K[0, 0]), "fl_y": float(v.K[1, 1]), "cx": float(v.K[0, 2]), "cy": float(v.K[1, 2]),
            "w": v.width, "h": v.height,
        }  # fmt: skip
        if v.mask is not None:
            frame["mask_path"] = f"masks/{v.name}.png"
        frames.append(frame)
    data: dict = {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    if scene.test_views:
        held_out = [image_path(v) for v in scene.test_views]
        data.update(train_filenames=[image_path(v) for v in scene.train_views],
                    val_filenames=held_out, test_filenames=held_out)  # fmt: skip
    path = Path(folder) / "transforms.json"
    path.write_text(json.dumps(data, indent=1))
    return path


def write_cameras(scene: Scene, folder: Path) -> Path:
    """Images, masks, ``transforms.json`` and ``sparse/0`` of every train and test view into ``folder``."""
    folder = Path(folder)
    for v in scene.train_views + scene.test_views:
        (folder / "images").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(v.image, folder / image_path(v))
        if v.mask is not None:
            (folder / "masks").mkdir(exist_ok=True)
            shutil.copyfile(v.mask, folder / "masks" / f"{v.name}.png")
    write_nerfstudio(scene, folder)
    write_colmap_model(scene, folder / "sparse" / "0", keep_suffix=True)
    return folder
