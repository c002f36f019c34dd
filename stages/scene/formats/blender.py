"""NeRF / Blender synthetic layout::

    transforms_train.json, transforms_test.json[, transforms_val.json]
        camera_angle_x (and optionally camera_angle_y), frames[{file_path, transform_matrix (OpenGL c2w)}]
    train/, test/, val/   RGBA images (alpha = mask) or RGB
    normal[s]/<split>/<stem>.* or normal[s]/<stem>.*   optional normal priors
    gt_mesh.ply           optional ground-truth mesh (world coordinates)

View order (what indices refer to): train frames, then test frames, then val frames. The principal point is the image
centre. View names are the image stems, prefixed with the split when stems repeat across splits.
"""
from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

from stages.common import InputError
from stages.scene.formats.nerf_json import frame_c2w, frame_image, read_json
from stages.scene.source import SourceScene, SourceView, check_camera, find_normal, image_size, load_gt_mesh, pinhole_K

SPLITS = ("train", "test", "val")


def detect(folder: Path) -> bool:
    return (folder / "transforms_train.json").is_file()


def load(folder: Path) -> SourceScene:
    views = []
    for split in SPLITS:
        path = folder / f"transforms_{split}.json"
        if not path.is_file():
            continue
        data = read_json(path)
        try:
            angle_x = float(data["camera_angle_x"])
            angle_y = float(data["camera_angle_y"]) if "camera_angle_y" in data else None
        except KeyError:
            raise InputError(path, "missing camera_angle_x") from None
        except (TypeError, ValueError):
            raise InputError(path, "camera_angle_x / camera_angle_y must be numbers (radians)") from None
        for frame in data["frames"]:
            img = frame_image(folder, frame, path)
            w, h = image_size(img)
            fx = 0.5 * w / math.tan(0.5 * angle_x)
            fy = 0.5 * h / math.tan(0.5 * angle_y) if angle_y is not None else fx
            view = SourceView(
                name=img.stem, K=pinhole_K(fx, fy, 0.5 * w, 0.5 * h), c2w=frame_c2w(frame, path), width=w, height=h,
                image=img, normal=find_normal(folder, img.relative_to(folder.resolve())), split=split,
                camera_file=path,
            )
            views.append(check_camera(view))
    counts = Counter(v.name for v in views)
    for v in views:
        if counts[v.name] > 1:
            v.name = f"{v.split}_{v.name}"
    return SourceScene(name=folder.name, format="blender", root=str(folder), views=views, gt_mesh=load_gt_mesh(folder))
