"""Pictures the benches write beside their tables: meshes from the report's 4 preview directions, held-out renders."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stages.report import load_mesh_or_none, preview_cameras, shade_mesh
from stages.scene.model import Scene


def _label(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` [H, W, 3] uint8 RGB with ``text`` written at its top left (black on white box)."""
    out = np.ascontiguousarray(image)
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    cv2.rectangle(out, (2, 4), (10 + w, 10 + h), (255, 255, 255), -1)
    cv2.putText(out, text, (6, 6 + h), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def mesh_strips(scene_root: Path, meshes: list[tuple[str, Path]]) -> list[np.ndarray]:
    """One labelled [H, 4W, 3] uint8 strip per mesh (ground truth first when the scene has one), 4 preview directions."""
    scene = Scene.load(scene_root)
    rows = ([("ground truth", scene.gt_mesh)] if scene.gt_mesh is not None else []) + meshes
    loaded = [(label, load_mesh_or_none(path)) for label, path in rows]
    loaded = [(label, m) for label, m in loaded if m is not None]
    if not loaded:
        return []
    box = np.clip(loaded[0][1].bounds, scene.bbox[0], scene.bbox[1])
    cams = preview_cameras(scene, box if np.all(box[1] > box[0]) else scene.bbox)
    return [_label(np.concatenate(shade_mesh(mesh, cams), 1), label) for label, mesh in loaded]


def render_strip(images: list[tuple[str, Path]], height: int) -> np.ndarray:
    """The images (label, PNG path) side by side at ``height`` pixels, each labelled: [height, W, 3] uint8 RGB."""
    tiles = []
    for label, path in images:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise OSError(f"{path}: could not read the render")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        width = round(rgb.shape[1] * height / rgb.shape[0])
        tiles.append(_label(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA), label))
    return np.concatenate(tiles, 1)


def write_picture(strips: list[np.ndarray], out: Path) -> None:
    """Stack the strips (padded white to the widest) into one JPEG at ``out``."""
    width = max(s.shape[1] for s in strips)
    padded = [np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0)), constant_values=255) for s in strips]
    out.parent.mkdir(parents=True, exist_ok=True)
    image = cv2.cvtColor(np.concatenate(padded, 0), cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(out), image, [cv2.IMWRITE_JPEG_QUALITY, 88]):
        raise OSError(f"{out}: could not write the picture")
