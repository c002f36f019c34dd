"""Write a prepared scene back out in each source format (DTU, MobileBrick, Blender, instant-ngp, LLFF, COLMAP).

Used for round-trip tests of the loaders and to export a scene for other tools. Cameras are written in the *world*
frame of the prepared scene (``scene.to_world`` applied); masks, normal priors and the ground-truth mesh go where the
loaders look for them (see ``stages.scene.loaders``).
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Callable, Optional

import cv2
import numpy as np
import pycolmap
import trimesh
from scipy.spatial.transform import Rotation

from stages.common import write_image
from stages.scene.model import Scene, View
from stages.scene.normalize import c2w_to_world, transform_points
from stages.scene.source import GL_TO_CV


def _world_c2w(scene: Scene, view: View) -> np.ndarray:
    return c2w_to_world(view.c2w, scene.to_world)


def _w2c(scene: Scene, view: View) -> np.ndarray:
    return np.linalg.inv(_world_c2w(scene, view))


def _write_rgb(view: View, path: Path, with_alpha: bool) -> None:
    """Copy a view's image, as RGBA (alpha = mask) when asked and the view has a mask; a prepared JPEG is decoded
    into the PNG ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    mask = view.load_mask() if with_alpha else None
    if mask is None and view.image.suffix == path.suffix:
        shutil.copyfile(view.image, path)
        return
    bgr = cv2.imread(str(view.image), cv2.IMREAD_COLOR)
    alpha = None if mask is None else cv2.imread(str(view.mask), cv2.IMREAD_GRAYSCALE)
    write_image(path, bgr if alpha is None else np.dstack([bgr, alpha]))


def _write_extras(scene: Scene, view: View, folder: Path, normal_rel: Path, mask_path: Optional[Path]) -> None:
    """Normal prior at ``folder / normals / normal_rel`` and mask (any format) at ``mask_path``."""
    if view.normal is not None:
        out = folder / "normals" / normal_rel
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(view.normal, out)
    if mask_path is not None and view.mask is not None:
        mask_path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(view.mask, mask_path)


def _write_gt_mesh(scene: Scene, folder: Path, name: str = "gt_mesh.ply") -> None:
    if scene.gt_mesh is not None:
        mesh = trimesh.load(scene.gt_mesh, force="mesh", process=False)
        mesh.vertices = transform_points(scene.to_world, np.asarray(mesh.vertices))
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        mesh.export(folder / name)


def _ordered(scene: Scene) -> list[View]:
    """Train views then test views (the order view indices refer to after writing DTU / ingp / COLMAP)."""
    return scene.train_views + scene.test_views


def write_dtu(scene: Scene, folder: Path) -> Path:
    """DTU / NeuS: ``cameras_sphere.npz`` (world_mat_i, scale_mat_i = to_world), ``image/``, ``mask/`` (RGB)."""
    folder.mkdir(parents=True, exist_ok=True)
    cams = {}
    for i, view in enumerate(_ordered(scene)):
        name = f"{i:06d}"
        K = np.asarray(view.K, np.float64).copy()
        K[:2, 2] -= 0.5  # NeuS puts pixel centres on integers
        P = np.eye(4)
        P[:3] = K @ _w2c(scene, view)[:3]
        cams[f"world_mat_{i}"] = P
        cams[f"scale_mat_{i}"] = np.asarray(scene.to_world, np.float64)
        _write_rgb(view, folder / "image" / f"{name}.png", with_alpha=False)
        mask = view.load_mask()
        if mask is not None:
            (folder / "mask").mkdir(exist_ok=True)
            write_image(folder / "mask" / f"{name}.png", np.repeat(mask[..., None].astype(np.uint8) * 255, 3, 2))
        _write_extras(scene, view, folder, Path(f"{name}.npy"), None)
    np.savez(folder / "cameras_sphere.npz", **cams)
    _write_gt_mesh(scene, folder)
    return folder


def write_mobilebrick(scene: Scene, folder: Path) -> Path:
    """MobileBrick: ``image/<name>.png`` (lossless; the dataset's own are .jpg), ``intrinsic/`` and ``pose/`` text
    matrices (OpenCV), ``mask/``, ``mesh/gt_mesh.ply``."""
    for view in _ordered(scene):
        for sub in ("image", "intrinsic", "pose"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        _write_rgb(view, folder / "image" / f"{view.name}.png", with_alpha=False)
        K = np.asarray(view.K, np.float64).copy()
        K[:2, 2] -= 0.5  # OpenCV puts pixel centres on integers
        np.savetxt(folder / "intrinsic" / f"{view.name}.txt", K)
        np.savetxt(folder / "pose" / f"{view.name}.txt", _world_c2w(scene, view))
        _write_extras(scene, view, folder, Path(f"{view.name}.npy"), folder / "mask" / f"{view.name}.png")
    _write_gt_mesh(scene, folder, "mesh/gt_mesh.ply")
    return folder


def write_llff(scene: Scene, folder: Path) -> Path:
    """LLFF: ``poses_bounds.npy`` (rows in image-name order, [down, right, back, t, hwf] + near / far from the unit
    sphere), ``images/``, ``masks/``.

    Raises:
        ValueError: a view's principal point is not the image centre or its focal lengths differ (LLFF has one).
    """
    rows = []
    for view in sorted(_ordered(scene), key=lambda v: v.name):
        K = view.K
        if not (np.isclose(K[0, 2], 0.5 * view.width) and np.isclose(K[1, 2], 0.5 * view.height)
                and np.isclose(K[0, 0], K[1, 1])):
            raise ValueError(f"{view.name}: LLFF needs one focal length and the principal point at the image centre")
        c2w = _world_c2w(scene, view)
        P = np.stack([c2w[:3, 1], c2w[:3, 0], -c2w[:3, 2], c2w[:3, 3], [view.height, view.width, K[0, 0]]], 1)
        dist = np.linalg.norm(view.c2w[:3, 3]) * scene.scale  # camera to the centre of the unit sphere, world units
        rows.append(np.concatenate([P.ravel(), [max(dist - scene.scale, 1e-3), dist + scene.scale]]))
        _write_rgb(view, folder / "images" / f"{view.name}.png", with_alpha=False)
        _write_extras(scene, view, folder, Path(f"{view.name}.npy"), folder / "masks" / f"{view.name}.png")
    np.save(folder / "poses_bounds.npy", np.array(rows))
    _write_gt_mesh(scene, folder)
    return folder


def write_blender(scene: Scene, folder: Path) -> Path:
    """NeRF / Blender: ``transforms_{train,test}.json`` + RGBA images in ``train/`` and ``test/``.

    Raises:
        ValueError: a view's principal point is not the image centre, or its focal lengths differ between views.
    """
    folder.mkdir(parents=True, exist_ok=True)
    for split in ("train", "test"):
        views = scene.split(split)
        if not views:
            continue
        v0 = views[0]
        angle_x = 2.0 * math.atan(0.5 * v0.width / v0.K[0, 0])
        angle_y = 2.0 * math.atan(0.5 * v0.height / v0.K[1, 1])
        frames = []
        for view in views:
            K = view.K
            if not (np.isclose(K[0, 2], 0.5 * view.width) and np.isclose(K[1, 2], 0.5 * view.height)):
                raise ValueError(f"{view.name}: the Blender format needs the principal point at the image centre")
            if not np.isclose(2.0 * math.atan(0.5 * view.width / K[0, 0]), angle_x):
                raise ValueError(f"{view.name}: the Blender format needs one field of view per split")
            _write_rgb(view, folder / split / f"{view.name}.png", with_alpha=True)
            _write_extras(scene, view, folder, Path(split) / f"{view.name}.npy", None)
            frames.append({
                "file_path": f"./{split}/{view.name}",
                "transform_matrix": (_world_c2w(scene, view) @ GL_TO_CV).tolist(),
            })
        data = {"camera_angle_x": angle_x, "frames": frames}
        if not np.isclose(angle_x, angle_y):
            data["camera_angle_y"] = angle_y
        (folder / f"transforms_{split}.json").write_text(json.dumps(data, indent=1))
    _write_gt_mesh(scene, folder)
    return folder


def write_ingp(scene: Scene, folder: Path) -> Path:
    """instant-ngp: ``transforms.json`` (top-level intrinsics of the first view, per-frame intrinsics) + RGBA images."""
    folder.mkdir(parents=True, exist_ok=True)
    views = _ordered(scene)

    def intr(v: View) -> dict:
        return {"fl_x": v.K[0, 0], "fl_y": v.K[1, 1], "cx": v.K[0, 2], "cy": v.K[1, 2], "w": v.width, "h": v.height}

    frames = []
    for view in views:
        _write_rgb(view, folder / "images" / f"{view.name}.png", with_alpha=True)
        _write_extras(scene, view, folder, Path(f"{view.name}.npy"), None)
        frames.append({
            "file_path": f"images/{view.name}.png",
            "transform_matrix": (_world_c2w(scene, view) @ GL_TO_CV).tolist(),
            **intr(view),
        })
    data = {**intr(views[0]), "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    (folder / "transforms.json").write_text(json.dumps(data, indent=1))
    _write_gt_mesh(scene, folder)
    return folder


def _nums(values) -> str:
    """Space-separated full-precision floats (COLMAP text format)."""
    return " ".join(repr(float(x)) for x in values)


def write_colmap_model(scene: Scene, model: Path, points: Optional[np.ndarray] = None,
                       keep_suffix: bool = False) -> Path:
    """COLMAP text model of the world cameras in ``model``: ``cameras.txt`` (one PINHOLE camera per view),
    ``images.txt`` (world-to-camera quaternion and translation, image ``<name>.png`` -- or with the suffix of the
    view's prepared image when ``keep_suffix`` -- no 2D points) and ``points3D.txt`` (``points`` [N, 3] in world
    coordinates, grey, without tracks; empty when None)."""
    model.mkdir(parents=True, exist_ok=True)
    cam_lines, img_lines = [], []
    for i, view in enumerate(_ordered(scene), start=1):
        K = view.K
        cam_lines.append(f"{i} PINHOLE {view.width} {view.height} {_nums([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])}")
        w2c = _w2c(scene, view)
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        t = w2c[:3, 3]
        suffix = view.image.suffix if keep_suffix else ".png"
        img_lines.append(f"{i} {_nums([qw, qx, qy, qz, *t])} {i} {view.name}{suffix}\n")
    pts_lines = [] if points is None else [f"{j + 1} {_nums(p)} 128 128 128 0.5" for j, p in enumerate(points)]
    (model / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (model / "images.txt").write_text("\n".join(img_lines) + "\n")
    (model / "points3D.txt").write_text("\n".join(pts_lines) + "\n")
    return model


def write_colmap(scene: Scene, folder: Path, binary: bool = False, n_points: int = 2000) -> Path:
    """COLMAP: ``sparse/0`` (one PINHOLE camera per view; points3D sampled on the GT mesh when known, without
    tracks), ``images/``, ``masks/<name>.png``. Text model, or binary when ``binary``."""
    for view in _ordered(scene):
        _write_rgb(view, folder / "images" / f"{view.name}.png", with_alpha=False)
        _write_extras(scene, view, folder, Path(f"{view.name}.npy"), folder / "masks" / f"{view.name}.png")
    pts = None
    if scene.gt_mesh is not None:
        mesh = trimesh.load(scene.gt_mesh, force="mesh", process=False)
        pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=0)
        pts = transform_points(scene.to_world, pts)
    model = write_colmap_model(scene, folder / "sparse" / "0", pts)
    if binary:
        rec = pycolmap.Reconstruction(str(model))
        for name in ("cameras.txt", "images.txt", "points3D.txt"):
            (model / name).unlink()
        rec.write_binary(str(model))
    _write_gt_mesh(scene, folder)
    return folder


WRITERS: dict[str, Callable[[Scene, Path], Path]] = {
    "dtu": write_dtu, "mobilebrick": write_mobilebrick, "blender": write_blender, "ingp": write_ingp,
    "llff": write_llff, "colmap": write_colmap,
}


def write_scene(scene: Scene, folder: Path, fmt: str) -> Path:
    """Write ``scene`` into ``folder`` in format ``fmt`` (a key of ``WRITERS``). Returns the folder."""
    if fmt not in WRITERS:
        raise ValueError(f"unknown format {fmt!r}: expected one of {sorted(WRITERS)}")
    return WRITERS[fmt](scene, Path(folder))
