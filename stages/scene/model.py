"""The one scene model every stage reads: a *prepared* scene folder.

Loaders (``stages.scene.loaders``) turn DTU/NeuS, NeRF-Blender, instant-ngp and COLMAP folders (and the built-in
synthetic scenes) into this canonical layout, validated once, so no other stage knows about source formats::

    scene.json          cameras, split, bounds, normalisation (this module)
    images/<name>.png   RGB, already downscaled and composited on the background where a mask exists (.jpg when
                        the source image was a JPEG: PrepareScene keeps the encoding)
    masks/<name>.png    optional, 8-bit, 255 = object
    normals/<name>.npy  optional monocular normal prior, float32 [H, W, 3], unit vectors in the *camera* frame (OpenCV)
    depths/<name>.<ext> optional depth map copied as the source stores it (nerfstudio depth_file_path): its own
                        resolution and units, not downscaled; recorded for later use, no stage reads it yet
    gt_mesh.ply         optional ground-truth mesh, in normalised coordinates
    confidence/<name>.png  optional 8-bit per-pixel loss weight (255 = 1), written by RenderNovelViews for its renders

Conventions: camera-to-world ``c2w`` in the OpenCV convention (x right, y down, z forward), pinhole ``K`` in pixels
with the pixel centre of pixel (u, v) at (u + 0.5, v + 0.5). All geometry lives in *normalised* coordinates (object
inside the unit sphere); ``to_world`` maps them back to the source's world frame (a similarity).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import cv2
import numpy as np

from stages.common import InputError

Split = Literal["train", "test", "extra"]


def read_unit_gray(path: Path, what: str) -> np.ndarray:
    """[H, W] float32 in [0, 1] of an 8-bit grey image; InputError naming ``what`` when it cannot be read."""
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(path, f"unreadable or corrupt {what}")
    return m.astype(np.float32) / 255.0


@dataclass
class View:
    """One calibrated image of a prepared scene."""

    name: str  # unique stem, e.g. "000025"
    K: np.ndarray  # [3, 3] intrinsics in pixels
    c2w: np.ndarray  # [4, 4] camera-to-world, OpenCV convention, normalised coordinates
    width: int  # image width in pixels
    height: int  # image height in pixels
    image: Path  # absolute path of the RGB image (PNG, or JPEG when the source was)
    mask: Optional[Path] = None  # absolute path of the mask PNG, if any
    normal: Optional[Path] = None  # absolute path of the normal prior .npy, if any
    split: Split = "train"  # train / test / extra (augmented views rendered by 3DGS)
    depth: Optional[Path] = None  # absolute path of the source's depth map as stored (not read by any stage yet)
    confidence: Optional[Path] = None  # absolute path of a per-pixel loss weight PNG (255 = 1; rendered views), if any

    @property
    def w2c(self) -> np.ndarray:
        """[4, 4] world-to-camera."""
        return np.linalg.inv(self.c2w)

    @property
    def center(self) -> np.ndarray:
        """[3] camera centre in normalised coordinates."""
        return self.c2w[:3, 3].copy()

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points [N, 3] to pixels [N, 2] (continuous, pixel centres at +0.5) and depths [N]."""
        w2c = self.w2c
        cam = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        uv = cam @ self.K.T
        return uv[:, :2] / uv[:, 2:3], z

    def load_rgb(self) -> np.ndarray:
        """[H, W, 3] float32 RGB in [0, 1]."""
        img = cv2.imread(str(self.image), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(self.image, "unreadable or corrupt image")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0

    def load_mask(self) -> Optional[np.ndarray]:
        """[H, W] bool object mask (coverage above one half), or None when the view has none."""
        coverage = self.load_coverage()
        return None if coverage is None else coverage > 0.5

    def load_coverage(self) -> Optional[np.ndarray]:
        """[H, W] float32 object coverage in [0, 1] (the anti-aliased mask), or None when the view has none."""
        return None if self.mask is None else read_unit_gray(self.mask, "mask")

    def load_confidence(self) -> Optional[np.ndarray]:
        """[H, W] float32 per-pixel loss weight in [0, 1], or None when the view has none (weight 1)."""
        return None if self.confidence is None else read_unit_gray(self.confidence, "confidence map")

    def load_normal(self) -> Optional[np.ndarray]:
        """[H, W, 3] float32 unit normals in the camera frame, or None."""
        if self.normal is None:
            return None
        return np.load(self.normal).astype(np.float32)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel ray origins [H, W, 3] and unit directions [H, W, 3] in normalised world coordinates."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        pix = np.stack([u, v, np.ones_like(u)], -1)  # [H, W, 3]
        d_cam = pix @ np.linalg.inv(self.K).T
        d = d_cam @ self.c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(self.c2w[:3, 3], d.shape).copy()
        return o.astype(np.float32), d.astype(np.float32)


@dataclass
class Scene:
    """A prepared scene: views, split, bounds and the normalisation to the source world frame."""

    name: str  # scene name ("demo", "dtu_scan24", ...)
    root: Path  # folder holding scene.json
    views: list[View]  # every view, any split
    bbox: np.ndarray  # [2, 3] object bounds (min, max) in normalised coordinates
    to_world: np.ndarray = field(default_factory=lambda: np.eye(4))  # [4, 4] normalised -> source world (similarity)
    background: Optional[str] = None  # "white" / "black" if images were composited on it, else None
    gt_mesh: Optional[Path] = None  # ground-truth mesh in normalised coordinates, if known
    source: str = ""  # where the scene came from (folder or generator)
    format: str = ""  # source format name
    held_out: str = ""  # why the test views are held out, e.g. "every 8th view (scene.holdout_every=8): no test split"

    def split(self, split: Split) -> list[View]:
        return [v for v in self.views if v.split == split]

    @property
    def train_views(self) -> list[View]:
        return self.split("train")

    @property
    def test_views(self) -> list[View]:
        return self.split("test")

    @property
    def scale(self) -> float:
        """Scale factor of ``to_world`` (normalised length * scale = world length)."""
        return float(np.cbrt(abs(np.linalg.det(self.to_world[:3, :3]))))

    @property
    def background_rgb(self) -> np.ndarray:
        """[3] background colour as float (black when none was composited)."""
        return np.ones(3, np.float32) if self.background == "white" else np.zeros(3, np.float32)

    # -- (de)serialisation -------------------------------------------------------------------------------------
    def save(self, root: Optional[Path] = None) -> Path:
        """Write ``scene.json`` (paths stored relative to the folder). Returns its path."""
        root = Path(root or self.root)

        def rel(p: Optional[Path]) -> Optional[str]:
            return None if p is None else str(Path(p).resolve().relative_to(root.resolve()))

        data = {
            "name": self.name,
            "source": self.source,
            "format": self.format,
            "background": self.background,
            "bbox": self.bbox.tolist(),
            "to_world": np.asarray(self.to_world).tolist(),
            "gt_mesh": rel(self.gt_mesh),
            "held_out": self.held_out,
            "views": [
                {
                    "name": v.name,
                    "split": v.split,
                    "width": v.width,
                    "height": v.height,
                    "K": np.asarray(v.K).tolist(),
                    "c2w": np.asarray(v.c2w).tolist(),
                    "image": rel(v.image),
                    "mask": rel(v.mask),
                    "normal": rel(v.normal),
                    "depth": rel(v.depth),
                    "confidence": rel(v.confidence),
                }
                for v in self.views
            ],
        }
        path = root / "scene.json"
        path.write_text(json.dumps(data, indent=1))
        return path

    @classmethod
    def load(cls, root: Path) -> "Scene":
        """Read a prepared scene folder (the output of PrepareScene or RenderNovelViews)."""
        root = Path(root)
        path = root / "scene.json"
        if not path.exists():
            raise InputError(path, "not a prepared scene (scene.json missing)")
        data = json.loads(path.read_text())

        def ab(p: Optional[str]) -> Optional[Path]:
            return None if p is None else root / p

        views = [
            View(
                name=v["name"],
                K=np.array(v["K"], dtype=np.float64),
                c2w=np.array(v["c2w"], dtype=np.float64),
                width=int(v["width"]),
                height=int(v["height"]),
                image=root / v["image"],
                mask=ab(v.get("mask")),
                normal=ab(v.get("normal")),
                split=v.get("split", "train"),
                depth=ab(v.get("depth")),
                confidence=ab(v.get("confidence")),
            )
            for v in data["views"]
        ]
        return cls(
            name=data["name"],
            root=root,
            views=views,
            bbox=np.array(data["bbox"], dtype=np.float64),
            to_world=np.array(data.get("to_world", np.eye(4).tolist()), dtype=np.float64),
            background=data.get("background"),
            gt_mesh=ab(data.get("gt_mesh")),
            source=data.get("source", ""),
            format=data.get("format", ""),
            held_out=data.get("held_out", ""),
        )
