"""Malformed inputs, one per case, across every scene format and config key: each exits 2 with one line on stderr
that names the file or key, before anything runs (no stage folder is written), from ``surfacesplat run`` (in-process)
and, for a few, from ``luigi --module pipeline`` (a subprocess)."""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import cv2
import numpy as np
import pycolmap
import pytest

from pipeline import errors
from pipeline.cli import main, run_tasks
from stages.common import WriteError, write_image
from stages.scene.config import DemoSceneConfig, SceneConfig
from stages.scene.model import Scene
from stages.scene.prepare import run_prepare_scene
from stages.scene.writers import write_scene

ROOT = Path(__file__).resolve().parent.parent
LUIGI = Path(sys.executable).with_name("luigi")
FORMATS = ("dtu", "mobilebrick", "blender", "ingp", "llff", "colmap")
# Folders written from the demo have no split except Blender's: hold views out so they are valid scenes.
HOLD_OUT = {**{fmt: ("--set", "scene.n_train=3") for fmt in FORMATS}, "blender": (), "demo": ()}


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A valid tiny scene folder in every format (32 px, 3 training + 2 held-out views of the demo)."""
    root = tmp_path_factory.mktemp("sources")
    run_prepare_scene("demo", SceneConfig(), DemoSceneConfig(resolution=32, n_train=3, n_test=2, seed=1),
                      root / "prepared")
    scene = Scene.load(root / "prepared")
    return {fmt: write_scene(scene, root / fmt, fmt) for fmt in FORMATS}


def edit_json(path: Path, edit: Callable[[dict], None]) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def edit_npz(path: Path, edit: Callable[[dict], None]) -> None:
    cams = dict(np.load(path))
    edit(cams)
    np.savez(path, **cams)


def frame(i: int, **changes) -> Callable[[dict], None]:
    """Edit frame ``i`` of a transforms file."""
    return lambda d: d["frames"][i].update(changes)


def pose(i: int, change: Callable[[np.ndarray], np.ndarray]) -> Callable[[dict], None]:
    def edit(d: dict) -> None:
        d["frames"][i]["transform_matrix"] = change(np.array(d["frames"][i]["transform_matrix"])).tolist()

    return edit


def scaled(m: np.ndarray) -> np.ndarray:
    m[:3, :3] *= 1.3
    return m


def mirrored(m: np.ndarray) -> np.ndarray:
    m[:3, 0] *= -1.0
    return m


def with_nan(m: np.ndarray) -> np.ndarray:
    m[1, 3] = np.nan
    return m


def world_mat(i: int, change: Callable[[np.ndarray], np.ndarray]) -> Callable[[dict], None]:
    return lambda cams: cams.__setitem__(f"world_mat_{i}", change(cams[f"world_mat_{i}"].copy()))


def narrow_rows(P: np.ndarray) -> np.ndarray:
    P[:2] *= 1e-3  # focal 1000x shorter: a field of view of ~180 degrees
    return P


def colmap_camera(line: str) -> Callable[[Path], None]:
    """Replace camera 1 of a COLMAP text model."""
    def edit(src: Path) -> None:
        path = src / "sparse" / "0" / "cameras.txt"
        lines = path.read_text().splitlines()
        lines[0] = line
        path.write_text("\n".join(lines) + "\n")

    return edit


def colmap_image_pose(values: str) -> Callable[[Path], None]:
    """Replace the pose (qw qx qy qz tx ty tz) of image 1 of a COLMAP text model."""
    def edit(src: Path) -> None:
        path = src / "sparse" / "0" / "images.txt"
        lines = path.read_text().split("\n")
        parts = lines[0].split()
        lines[0] = " ".join([parts[0], values, *parts[8:]])
        path.write_text("\n".join(lines))

    return edit


def colmap_cameras_only(src: Path) -> None:
    """A binary model of which only cameras.bin is left."""
    model = src / "sparse" / "0"
    pycolmap.Reconstruction(str(model)).write_binary(str(model))
    for p in model.iterdir():
        if p.name != "cameras.bin":
            p.unlink()


def edit_llff(change: Callable[[np.ndarray], np.ndarray]) -> Callable[[Path], None]:
    return lambda src: np.save(src / "poses_bounds.npy", change(np.load(src / "poses_bounds.npy")))


def llff_scaled_rotation(rows: np.ndarray) -> np.ndarray:
    rows[1, [0, 1, 2, 5, 6, 7, 10, 11, 12]] *= 1.3
    return rows


def llff_width(rows: np.ndarray) -> np.ndarray:
    rows[:, 9] *= 2  # hwf's width of every row (row-major 3x5: h, w, f are entries 4, 9, 14)
    return rows


def with_exif_orientation(image: Path, orientation: int, suffix: str) -> None:
    """Replace an image by one of the same stem, saved as ``suffix``, whose EXIF Orientation tag is ``orientation``."""
    from PIL import Image

    with Image.open(image) as im:
        rgb = im.convert("RGB")
    exif = Image.Exif()
    exif[0x0112] = orientation
    image.unlink()
    rgb.save(image.with_suffix(suffix), exif=exif)


def drop_focals(d: dict) -> None:
    for entry in (d, *d["frames"]):
        entry.pop("fl_x", None)
        entry.pop("fl_y", None)


def first(src: Path, pattern: str) -> Path:
    return sorted(src.glob(pattern))[0]


@dataclass
class Case:
    """One malformed input: the scene format, how the folder is broken, extra CLI args, what the line must say."""

    id: str
    fmt: str  # a format of FORMATS, or "demo" (config cases)
    needles: tuple[str, ...]  # substrings of the error line; "{src}" is the scene folder
    breaks: Optional[Callable[[Path], None]] = None  # edits the copied scene folder
    args: tuple[str, ...] = ()  # extra `surfacesplat run` arguments


def S(key_value: str) -> tuple[str, str]:
    return ("--set", key_value)


CONFIG_CASES = [
    Case("iterations-0", "demo", ("'coarse_sdf.iterations'", "must be >= 1"), args=S("coarse_sdf.iterations=0")),
    Case("fine-iterations-negative", "demo", ("'fine_sdf.iterations'", ">= 1"), args=S("fine_sdf.iterations=-5")),
    Case("gaussians-iterations-float", "demo", ("'gaussians.iterations'", "expected an integer"),
         args=S("gaussians.iterations=1.5")),
    Case("alpha-floor-1", "demo", ("'novel_views.alpha_floor'", "<= 0.99"), args=S("novel_views.alpha_floor=1")),
    Case("sh-views-negative", "demo", ("'gaussians.sh_views_per_coefficient'", ">= 0"),
         args=S("gaussians.sh_views_per_coefficient=-1")),
    Case("coarse-resolution-1", "demo", ("'coarse_sdf.resolution'", ">= 2"), args=S("coarse_sdf.resolution=1")),
    Case("fine-resolution-1", "demo", ("'fine_sdf.resolution'", ">= 2"), args=S("fine_sdf.resolution=1")),
    Case("mesh-resolution-0", "demo", ("'mesh.resolution'", ">= 2"), args=S("mesh.resolution=0")),
    Case("hull-resolution-1", "demo", ("'visual_hull.resolution'", ">= 2"), args=S("visual_hull.resolution=1")),
    Case("downscale-0", "demo", ("'scene.downscale'", ">= 1"), args=S("scene.downscale=0")),
    Case("cycles-key-0", "demo", ("'cycle.cycles'", ">= 1"), args=S("cycle.cycles=0")),
    Case("cycles-flag-0", "demo", ("--cycles", ">= 1"), args=("--cycles", "0")),
    Case("background-purple", "demo", ("'scene.background'", "one of 'white', 'black', 'none'", "'purple'"),
         args=S("scene.background=purple")),
    Case("format-xyz", "demo", ("'scene.format'", "'xyz'"), args=S("scene.format=xyz")),
    Case("init-unknown", "demo", ("'sample_points.init'", "'points'"), args=S("sample_points.init=points")),
    Case("backend-unknown", "demo", ("'gaussians.backend'", "'cuda'"), args=S("gaussians.backend=cuda")),
    Case("gradient-unknown", "demo", ("'coarse_sdf.gradient'", "'sobel'"), args=S("coarse_sdf.gradient=sobel")),
    Case("expand-mode-unknown", "demo", ("'expand_poses.mode'", "'orbit'"), args=S("expand_poses.mode=orbit")),
    Case("lpips-net-unknown", "demo", ("'evaluate.lpips_net'",), args=S("evaluate.lpips_net=resnet")),
    Case("cluster-backend-unknown", "demo", ("'cluster.backend'", "'pbs'"), args=S("cluster.backend=pbs")),
    Case("bool-as-int", "demo", ("'mesh.clean'", "true or false"), args=S("mesh.clean=1")),
    Case("view-index-not-int", "demo", ("'scene.train_views'", "expected an integer"),
         args=S("scene.train_views=[0,x]")),
    Case("views-not-a-list", "demo", ("'scene.train_views'", "list"), args=S("scene.train_views=5")),
    Case("upsample-not-a-list", "demo", ("'fine_sdf.upsample_at_frac'", "list"), args=S("fine_sdf.upsample_at_frac=0.5")),
    Case("lr-not-a-number", "demo", ("'coarse_sdf.lr_sdf'", "expected a number"), args=S("coarse_sdf.lr_sdf=fast")),
    Case("lr-zero", "demo", ("'coarse_sdf.lr_sdf'", "> 0"), args=S("coarse_sdf.lr_sdf=0")),
    Case("ratio-above-1", "demo", ("'coarse_sdf.fg_ratio'", "<= 1"), args=S("coarse_sdf.fg_ratio=1.5")),
    Case("sh-degree-7", "demo", ("'gaussians.sh_degree'", "<= 3"), args=S("gaussians.sh_degree=7")),
    Case("n-train-1", "demo", ("'scene.n_train'", ">= 2"), args=S("scene.n_train=1")),
    Case("demo-n-train-1", "demo", ("'demo.n_train'", ">= 2"), args=S("demo.n_train=1")),
    Case("device-unknown", "demo", ("'device'", "cuda:N", "'gpu'"), args=S("device=gpu")),
    Case("threads-negative", "demo", ("'threads'", ">= 0"), args=S("threads=-1")),
    Case("unknown-key", "demo", ("unknown config key 'coarse_sdf.iteratons'", "did you mean 'coarse_sdf.iterations'"),
         args=S("coarse_sdf.iteratons=3")),
    Case("override-without-value", "demo", ("--set 'coarse_sdf'", "key.path=value"), args=S("coarse_sdf")),
    Case("demo-with-forced-format", "demo", ("demo", "scene.format=dtu"), args=S("scene.format=dtu")),
]

DTU_CASES = [
    Case("dtu-non-finite-camera", "dtu", ("{src}/cameras_sphere.npz", "non-finite"),
         lambda s: edit_npz(s / "cameras_sphere.npz", world_mat(3, lambda P: np.full_like(P, np.inf)))),
    Case("dtu-zero-camera", "dtu", ("{src}/cameras_sphere.npz", "view 000001"),
         lambda s: edit_npz(s / "cameras_sphere.npz", world_mat(1, np.zeros_like))),
    Case("dtu-field-of-view", "dtu", ("{src}/cameras_sphere.npz", "field of view", "1..170"),
         lambda s: edit_npz(s / "cameras_sphere.npz", world_mat(2, narrow_rows))),
    Case("dtu-non-finite-scale-mat", "dtu", ("{src}/cameras_sphere.npz", "scale_mat_0"),
         lambda s: edit_npz(s / "cameras_sphere.npz", lambda c: c.update(scale_mat_0=c["scale_mat_0"] * np.nan))),
    Case("dtu-camera-gap", "dtu", ("{src}/cameras_sphere.npz", "expected world_mat_0 ... world_mat_"),
         lambda s: edit_npz(s / "cameras_sphere.npz", lambda c: c.pop("world_mat_2"))),
    Case("dtu-camera-file-garbage", "dtu", ("{src}/cameras_sphere.npz", "unreadable camera file"),
         lambda s: (s / "cameras_sphere.npz").write_bytes(b"not an npz")),
    Case("dtu-missing-image", "dtu", ("{src}/image", "4 images but 5 cameras"),
         lambda s: (s / "image" / "000002.png").unlink()),
    Case("dtu-corrupt-image", "dtu", ("{src}/image/000001.png", "unreadable or corrupt image"),
         lambda s: (s / "image" / "000001.png").write_bytes(b"definitely not a png" * 10)),
    Case("dtu-mask-count", "dtu", ("{src}/mask", "4 masks but 5 cameras"),
         lambda s: (s / "mask" / "000004.png").unlink()),
    Case("dtu-mask-size", "dtu", ("{src}/mask/000000.png", "mask is 12x10"),
         lambda s: cv2.imwrite(str(s / "mask" / "000000.png"), np.zeros((10, 12, 3), np.uint8))),
    Case("dtu-gt-mesh-garbage", "dtu", ("{src}/gt_mesh.ply",), lambda s: (s / "gt_mesh.ply").write_text("ply\nbroken")),
    Case("dtu-one-training-view", "dtu", ("{src}", "1 training view", "at least 2"),
         args=S("scene.train_views=[0]")),
    Case("dtu-view-out-of-range", "dtu", ("{src}", "view index 9 out of range"), args=S("scene.train_views=[0,9]")),
    Case("dtu-train-test-overlap", "dtu", ("{src}", "both"), args=(*S("scene.train_views=[0,1]"),
                                                                  *S("scene.test_views=[1,2]"))),
    Case("dtu-no-held-out-view", "dtu", ("{src}", "no held-out view"),
         args=(*S("scene.n_train=null"), *S("scene.test_views=[]"))),
    Case("dtu-format-mismatch", "dtu", ("{src}", "not a blender scene"), args=S("scene.format=blender")),
]

BLENDER = "transforms_train.json"
BLENDER_CASES = [
    Case("blender-non-finite-pose", "blender", (BLENDER, "non-finite"),
         lambda s: edit_json(s / BLENDER, pose(0, with_nan))),
    Case("blender-non-rigid-pose", "blender", (BLENDER, "non-rigid pose"),
         lambda s: edit_json(s / BLENDER, pose(1, scaled))),
    Case("blender-mirrored-pose", "blender", (BLENDER, "non-rigid pose", "det"),
         lambda s: edit_json(s / BLENDER, pose(0, mirrored))),
    Case("blender-angle-pi", "blender", (BLENDER, "field of view 180 degrees"),
         lambda s: edit_json(s / BLENDER, lambda d: d.update(camera_angle_x=float(np.pi)))),
    Case("blender-angle-tiny", "blender", (BLENDER, "field of view"),
         lambda s: edit_json(s / BLENDER, lambda d: d.update(camera_angle_x=1e-4))),
    Case("blender-angle-missing", "blender", (BLENDER, "missing camera_angle_x"),
         lambda s: edit_json(s / BLENDER, lambda d: d.pop("camera_angle_x"))),
    Case("blender-angle-string", "blender", (BLENDER, "must be numbers"),
         lambda s: edit_json(s / BLENDER, lambda d: d.update(camera_angle_x="wide"))),
    Case("blender-frames-not-a-list", "blender", (BLENDER, "'frames' list"),
         lambda s: edit_json(s / BLENDER, lambda d: d.update(frames={"a": 1}))),
    Case("blender-frame-not-an-object", "blender", (BLENDER, "must be an object"),
         lambda s: edit_json(s / BLENDER, lambda d: d["frames"].append(3))),
    Case("blender-invalid-json", "blender", (BLENDER, "unreadable JSON"),
         lambda s: (s / BLENDER).write_text("{frames: [")),
    Case("blender-missing-image", "blender", ("{src}/train/", "missing image file", BLENDER),
         lambda s: first(s, "train/*.png").unlink()),
    Case("blender-same-image-twice", "blender", (BLENDER, "use the same image file"),
         lambda s: edit_json(s / BLENDER, lambda d: d["frames"][1].update(file_path=d["frames"][0]["file_path"]))),
    Case("blender-frame-without-path", "blender", (BLENDER, "'file_path'"),
         lambda s: edit_json(s / BLENDER, lambda d: d["frames"][2].pop("file_path"))),
    Case("blender-matrix-3x3", "blender", (BLENDER, "4x4"),
         lambda s: edit_json(s / BLENDER, pose(0, lambda m: m[:3, :3]))),
    Case("blender-matrix-missing", "blender", (BLENDER, "transform_matrix"),
         lambda s: edit_json(s / BLENDER, lambda d: d["frames"][0].pop("transform_matrix"))),
    Case("blender-truncated-image", "blender", ("{src}/test/", "corrupt image"),
         lambda s: first(s, "test/*.png").write_bytes(first(s, "test/*.png").read_bytes()[:60])),
    Case("blender-normal-prior-size", "blender", ("{src}/normals/", "normal map is 5x5"),
         lambda s: (s / "normals").mkdir() or np.save(s / "normals" / (first(s, "train/*.png").stem + ".npy"),
                                                       np.ones((5, 5, 3), np.float32))),
]

INGP = "transforms.json"
INGP_CASES = [
    Case("ingp-scale-zero", "ingp", (INGP, "'scale' must be a positive number"),
         lambda s: edit_json(s / INGP, lambda d: d.update(scale=0))),
    Case("ingp-scale-negative", "ingp", (INGP, "'scale' must be a positive number"),
         lambda s: edit_json(s / INGP, lambda d: d.update(scale=-1.0))),
    Case("ingp-offset-nan", "ingp", (INGP, "'offset' must be finite"),
         lambda s: edit_json(s / INGP, lambda d: d.update(offset=[0.5, float("nan"), 0.5]))),
    Case("ingp-aabb-inverted", "ingp", (INGP, "'aabb' must be"),
         lambda s: edit_json(s / INGP, lambda d: d.update(aabb=[[1, 1, 1], [-1, -1, -1]]))),
    Case("ingp-aabb-infinite", "ingp", (INGP, "'aabb' must be"),
         lambda s: edit_json(s / INGP, lambda d: d.update(aabb=[[-1, -1, -1], [1, 1, float("inf")]]))),
    Case("ingp-focal-negative", "ingp", (INGP, "focal length must be positive"),
         lambda s: edit_json(s / INGP, frame(0, fl_x=-30.0))),
    Case("ingp-focal-huge", "ingp", (INGP, "field of view"), lambda s: edit_json(s / INGP, frame(1, fl_x=1e9))),
    Case("ingp-focal-string", "ingp", (INGP, "malformed intrinsics"),
         lambda s: edit_json(s / INGP, frame(0, fl_x="long"))),
    Case("ingp-no-focal", "ingp", (INGP, "no focal length"),
         lambda s: edit_json(s / INGP, drop_focals)),
    Case("ingp-fisheye", "ingp", (INGP, "fisheye"), lambda s: edit_json(s / INGP, lambda d: d.update(is_fisheye=True))),
    Case("ingp-size-mismatch", "ingp", ("{src}/images/", "but transforms.json says 40x32"),
         lambda s: edit_json(s / INGP, frame(0, w=40))),
    Case("ingp-same-image-twice", "ingp", (INGP, "use the same image file"),
         lambda s: edit_json(s / INGP, lambda d: d["frames"][3].update(file_path=d["frames"][0]["file_path"]))),
    Case("ingp-missing-image", "ingp", ("{src}/images/nothing.png", "missing image file"),
         lambda s: edit_json(s / INGP, frame(2, file_path="images/nothing.png"))),
    Case("ingp-non-rigid-pose", "ingp", (INGP, "non-rigid pose"), lambda s: edit_json(s / INGP, pose(4, scaled))),
    Case("ingp-format-mismatch", "ingp", ("{src}", "not a colmap scene"), args=S("scene.format=colmap")),
]

COLMAP_CASES = [
    Case("colmap-unreadable-model", "colmap", ("{src}/sparse/0", "unreadable COLMAP model"),
         colmap_camera("1 PINHOLE thirty-two")),
    Case("colmap-fisheye-camera", "colmap", ("cameras.txt", "OPENCV_FISHEYE is not supported"),
         colmap_camera("1 OPENCV_FISHEYE 32 32 40 40 16 16 0 0 0 0")),
    Case("colmap-field-of-view", "colmap", ("cameras.txt", "field of view"),
         colmap_camera("1 PINHOLE 32 32 0.1 0.1 16 16")),
    Case("colmap-non-finite-pose", "colmap", ("{src}/sparse/0", "unreadable COLMAP model"),
         colmap_image_pose("1 0 0 0 inf 0 4")),
    Case("colmap-no-registered-image", "colmap", ("{src}/sparse/0", "no registered images"),
         lambda s: (s / "sparse" / "0" / "images.txt").write_text("")),
    Case("colmap-missing-image", "colmap", ("{src}/images/", "missing image file (listed in the COLMAP model)"),
         lambda s: first(s, "images/*.png").unlink()),
    Case("colmap-truncated-image", "colmap", ("{src}/images/", "corrupt image"),
         lambda s: first(s, "images/*.png").write_bytes(first(s, "images/*.png").read_bytes()[:60])),
    Case("colmap-mask-size", "colmap", ("{src}/masks/", "mask is 3x3"),
         lambda s: cv2.imwrite(str(first(s, "masks/*.png")), np.zeros((3, 3), np.uint8))),
    Case("colmap-cameras-bin-only", "colmap", ("{src}/sparse/0", "incomplete COLMAP model",
                                               "cameras.bin without images.bin and points3D.bin"), colmap_cameras_only),
    Case("colmap-exif-orientation", "colmap", ("{src}/images/", "EXIF orientation 3"),
         lambda s: with_exif_orientation(first(s, "images/*.png"), 3, ".png")),
    Case("colmap-format-mismatch", "colmap", ("{src}", "not a dtu scene"), args=S("scene.format=dtu")),
]

MB = "{src}/pose/"
MOBILEBRICK_CASES = [
    Case("mobilebrick-missing-pose", "mobilebrick", (MB, "missing file", "intrinsic/ and pose/"),
         lambda s: first(s, "pose/*.txt").unlink()),
    Case("mobilebrick-pose-3x3", "mobilebrick", (MB, "expected a 4x4 matrix, got 3x3"),
         lambda s: np.savetxt(first(s, "pose/*.txt"), np.eye(3))),
    Case("mobilebrick-pose-non-rigid", "mobilebrick", (MB, "non-rigid pose"),
         lambda s: np.savetxt(first(s, "pose/*.txt"), np.diag([1.3, 1.3, 1.3, 1.0]))),
    Case("mobilebrick-pose-nan", "mobilebrick", (MB, "non-finite"),
         lambda s: np.savetxt(first(s, "pose/*.txt"), np.full((4, 4), np.nan))),
    Case("mobilebrick-intrinsic-garbage", "mobilebrick", ("{src}/intrinsic/", "unreadable matrix"),
         lambda s: first(s, "intrinsic/*.txt").write_text("fx 0 cx\n0 fy cy\n0 0 1\n")),
    Case("mobilebrick-intrinsic-skew", "mobilebrick", ("{src}/intrinsic/", "pinhole K"),
         lambda s: np.savetxt(first(s, "intrinsic/*.txt"), [[40, 3, 16], [0, 40, 16], [0, 0, 1]])),
    Case("mobilebrick-missing-mask", "mobilebrick", ("{src}/mask/", "missing mask of"),
         lambda s: first(s, "mask/*.png").unlink()),
    Case("mobilebrick-no-images", "mobilebrick", ("{src}/image", "no images"),
         lambda s: [p.unlink() for p in s.glob("image/*")]),
    Case("mobilebrick-gt-mesh-garbage", "mobilebrick", ("{src}/mesh/gt_mesh.ply",),
         lambda s: (s / "mesh" / "gt_mesh.ply").write_text("ply\nbroken")),
    Case("mobilebrick-exif-orientation", "mobilebrick", ("{src}/image/", ".jpg", "EXIF orientation 6"),
         lambda s: with_exif_orientation(first(s, "image/*.png"), 6, ".jpg")),
]

LLFF = "{src}/poses_bounds.npy"
LLFF_CASES = [
    Case("llff-not-17-columns", "llff", (LLFF, "N x 17", "[5, 15]"), edit_llff(lambda r: r[:, :15])),
    Case("llff-non-finite", "llff", (LLFF, "non-finite"), edit_llff(lambda r: r * np.nan)),
    Case("llff-garbage", "llff", (LLFF, "unreadable camera file"),
         lambda s: (s / "poses_bounds.npy").write_bytes(b"not numpy")),
    Case("llff-image-count", "llff", ("{src}/images", "4 images but 5 cameras"),
         lambda s: first(s, "images/*.png").unlink()),
    Case("llff-no-image-folder", "llff", ("{src}/images", "images/ or images_<k>/"),
         lambda s: shutil.rmtree(s / "images")),
    Case("llff-size-mismatch", "llff", ("{src}/images/", "says 64x32", "uniformly scaled"), edit_llff(llff_width)),
    Case("llff-non-rigid-pose", "llff", (LLFF, "non-rigid pose"), edit_llff(llff_scaled_rotation)),
    Case("llff-mask-size", "llff", ("{src}/masks/", "mask is 3x3"),
         lambda s: cv2.imwrite(str(first(s, "masks/*.png")), np.zeros((3, 3), np.uint8))),
]

NERFSTUDIO_CASES = [
    Case("nerfstudio-applied-transform-shape", "ingp", (INGP, "'applied_transform' must be", "[3, 3]"),
         lambda s: edit_json(s / INGP, lambda d: d.update(applied_transform=np.eye(3).tolist()))),
    Case("nerfstudio-applied-transform-mirror", "ingp", (INGP, "'applied_transform'", "mirror"),
         lambda s: edit_json(s / INGP, lambda d: d.update(applied_transform=np.diag([1.0, 1, -1, 1]).tolist()))),
    Case("nerfstudio-applied-transform-text", "ingp", (INGP, "'applied_transform' must be"),
         lambda s: edit_json(s / INGP, lambda d: d.update(applied_transform="identity"))),
    Case("nerfstudio-mask-path-missing", "ingp",
         ("{src}/segm/none.png", "missing file ('mask_path' in transforms.json)"),
         lambda s: edit_json(s / INGP, frame(1, mask_path="segm/none.png"))),
    Case("nerfstudio-mask-path-number", "ingp", (INGP, "'mask_path' must be a path string"),
         lambda s: edit_json(s / INGP, frame(0, mask_path=3))),
    Case("nerfstudio-depth-outside", "ingp", ("outside the scene folder", "listed in transforms.json"),
         lambda s: edit_json(s / INGP, frame(2, depth_file_path="../depth.npy"))),
    Case("nerfstudio-depth-missing", "ingp", ("{src}/depth/0.png", "'depth_file_path'"),
         lambda s: edit_json(s / INGP, frame(2, depth_file_path="depth/0.png"))),
]

FOLDER_CASES = [
    Case("unknown-format", "dtu", ("{src}", "unknown scene format"),
         lambda s: [p.unlink() for p in s.glob("cameras_sphere.npz")]),
    Case("bad-config-file-value", "demo", ("bad.yaml", "'scene.background'", "'purple'"),
         args=("--config", "{tmp}/bad.yaml")),
]

CASES = (CONFIG_CASES + DTU_CASES + MOBILEBRICK_CASES + BLENDER_CASES + INGP_CASES + NERFSTUDIO_CASES + LLFF_CASES
         + COLMAP_CASES + FOLDER_CASES)


def make_scene(case: Case, sources: dict[str, Path], tmp_path: Path) -> str:
    (tmp_path / "bad.yaml").write_text("scene:\n  background: purple\n")
    if case.fmt == "demo":
        return "demo"
    src = tmp_path / "scene"
    shutil.copytree(sources[case.fmt], src)
    if case.breaks is not None:
        case.breaks(src)
    return str(src)


def assert_one_line(err: str, needles: list[str]) -> str:
    """What a terminal shows is one error line (a progress bar cleared with "\r" overwrites nothing else)."""
    lines = [line.split("\r")[-1] for line in err.split("\n")]
    lines = [line for line in lines if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(errors.PREFIX), lines[0]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def assert_nothing_ran(workdir: Path) -> None:
    assert not list(workdir.rglob("manifest.json")), "a stage completed"
    assert not list(workdir.rglob("*.partial")), "a stage started"


def test_the_matrix_is_large() -> None:
    assert len(CASES) >= 60 and {c.fmt for c in CASES} == {*FORMATS, "demo"}
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("fmt", FORMATS)
def test_valid_sources_pass_the_checks(fmt: str, sources: dict[str, Path], tmp_path: Path,
                                       capsys: pytest.CaptureFixture) -> None:
    """The unbroken folders get through every check (the matrix's errors are its breakages)."""
    code = main(["status", "--scene", str(sources[fmt]), "--workdir", str(tmp_path / "w"), "--config", "tiny.yaml",
                 *HOLD_OUT[fmt]])
    assert code == 0, capsys.readouterr().err
    assert "PrepareScene" in capsys.readouterr().out


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_and_exit_2(case: Case, sources: dict[str, Path], tmp_path: Path,
                                          capsys: pytest.CaptureFixture) -> None:
    scene = make_scene(case, sources, tmp_path)
    workdir = tmp_path / "w"
    args = [a.format(tmp=tmp_path) for a in (*HOLD_OUT[case.fmt], *case.args)]
    with warnings.catch_warnings(record=True) as caught:  # pytest keeps them off stderr; a console would show them
        warnings.simplefilter("always")
        code = main(["run", "SurfaceSplatCycle", "--scene", scene, "--workdir", str(workdir), "--config", "tiny.yaml",
                     *args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert_one_line(err, [n.format(src=scene) for n in case.needles])
    ours = [f"{w.filename}:{w.lineno}: {w.message}" for w in caught
            if any(Path(w.filename).resolve().is_relative_to(ROOT / d) for d in ("stages", "pipeline"))]
    assert not ours, ours
    assert_nothing_ran(workdir)


LUIGI_CASES = [c for c in CASES if c.id in ("background-purple", "cycles-flag-0", "blender-angle-pi",
                                             "ingp-scale-zero", "dtu-no-held-out-view", "colmap-truncated-image")]


@pytest.mark.parametrize("case", LUIGI_CASES, ids=[c.id for c in LUIGI_CASES])
def test_luigi_entry_point_prints_one_line_and_exits_2(case: Case, sources: dict[str, Path], tmp_path: Path) -> None:
    scene = make_scene(case, sources, tmp_path)
    workdir = tmp_path / "w"
    args = [a.format(tmp=tmp_path) for a in (*HOLD_OUT[case.fmt], *case.args)]
    args = [a.replace("scene.n_train=null", "scene.n_train=") for a in args]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([str(LUIGI), "--module", "pipeline", "SurfaceSplatCycle", "--scene", scene, "--workdir",
                          str(workdir), "--config", "tiny.yaml", "--local-scheduler", *args],
                         cwd=tmp_path, env=env, capture_output=True, timeout=300)  # bytes: keep "\r" as sent
    stderr = res.stderr.decode()
    assert res.returncode == 2, stderr[-3000:]
    assert_one_line(stderr, [n.format(src=scene) for n in case.needles])
    assert not res.stdout.strip()
    assert_nothing_ran(workdir)
    assert "Traceback" in errors.log_path(workdir).read_text()  # the full traceback went to the log


def test_bad_input_found_while_running_is_one_line_and_exit_2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                               capfd: pytest.CaptureFixture) -> None:
    """An InputError raised inside a stage's run() (here a toy stage's) is reported the same way."""
    from tests.toy_tasks import ToyMesh

    monkeypatch.setenv("TOY_BAD_INPUT", "1")
    task = ToyMesh(scene="demo", workdir=str(tmp_path))
    errors.reset()
    assert run_tasks([task], argparse.Namespace(workers=1, scheduler_host=None, scheduler_port=8082)) == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err
    points = task.inp("points") / "points.txt"
    assert [line for line in err.splitlines() if errors.PREFIX in line] == [f"{errors.PREFIX}{points}: toy bad input"]
    assert not task.folder.root.exists() and not task.folder.partial.exists()


def test_verbose_prints_the_traceback_and_the_log_keeps_it(sources: dict[str, Path], tmp_path: Path,
                                                           capsys: pytest.CaptureFixture) -> None:
    case = next(c for c in CASES if c.id == "ingp-scale-zero")
    scene = make_scene(case, sources, tmp_path)
    base = ["run", "SurfaceSplatCycle", "--scene", scene, "--config", "tiny.yaml", *HOLD_OUT["ingp"]]
    assert main([*base, "--workdir", str(tmp_path / "a"), "--verbose"]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "object_bounds" in err
    assert err.strip().splitlines()[-1].startswith(errors.PREFIX)
    assert main([*base, "--workdir", str(tmp_path / "b")]) == 2
    assert "Traceback" not in capsys.readouterr().err
    log = errors.log_path(tmp_path / "b").read_text()
    assert "bad input:" in log and "object_bounds" in log


def test_failed_image_write_names_the_file(tmp_path: Path) -> None:
    target = tmp_path / "no such folder" / "x.png"
    with pytest.raises(WriteError, match="no such folder/x.png: could not be written"):
        write_image(target, np.zeros((4, 4, 3), np.uint8))


def test_failed_hdf5_write_names_the_file(tmp_path: Path) -> None:
    from stages.sdf.grid import GridGeometry
    from stages.sdf.io import SDFVolume, write_sdf_h5

    geom = GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), 4)
    vol = SDFVolume(sdf=np.zeros(geom.shape, np.float32), geom=geom)
    target = tmp_path / "missing" / "sdf.h5"
    with pytest.raises(WriteError, match="missing/sdf.h5: could not be written"):
        write_sdf_h5(target, vol, "coarse", {})
