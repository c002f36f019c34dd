"""Shared parsing of NeRF-style ``transforms*.json`` files (Blender and instant-ngp)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import numpy as np

from stages.common import InputError
from stages.scene.source import GL_TO_CV, IMAGE_SUFFIXES, inside_folder


def read_json(path: Path) -> dict[str, Any]:
    """Parse a transforms file, insisting on a ``frames`` list."""
    try:
        data = json.loads(path.read_text())
    except Exception as e:
        raise InputError(path, f"unreadable JSON ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise InputError(path, "expected an object with a 'frames' list")
    if not all(isinstance(f, dict) for f in data["frames"]):
        raise InputError(path, "every entry of 'frames' must be an object")
    return data


def frame_image(root: Path, frame: dict[str, Any], where: Path) -> Path:
    """Image file of a frame; NeRF files often omit the extension (``./train/r_0``)."""
    if not isinstance(frame.get("file_path"), str):
        raise InputError(where, "frame without a 'file_path' string")
    path = inside_folder(root, Path(frame["file_path"]), where.name)
    if path.is_file():
        return path
    for ext in IMAGE_SUFFIXES:
        cand = path.with_name(path.name + ext)
        if cand.is_file():
            return cand
    raise InputError(path, f"missing image file (listed in {where.name})")


def frame_file(root: Path, frame: dict[str, Any], key: str, where: Path) -> Optional[Path]:
    """The file a frame's optional ``key`` (nerfstudio's ``mask_path``, ``depth_file_path``) names, or None."""
    if key not in frame:
        return None
    if not isinstance(frame[key], str):
        raise InputError(where, f"frame {frame.get('file_path')}: '{key}' must be a path string")
    path = inside_folder(root, Path(frame[key]), where.name)
    if not path.is_file():
        raise InputError(path, f"missing file ('{key}' in {where.name})")
    return path


def frame_c2w(frame: dict[str, Any], where: Path) -> np.ndarray:
    """[4, 4] OpenCV camera-to-world from a frame's OpenGL ``transform_matrix``."""
    try:
        m = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(where, f"frame {frame.get('file_path')}: missing or malformed transform_matrix") from e
    if m.shape == (3, 4):
        m = np.vstack([m, [0, 0, 0, 1]])
    if m.shape != (4, 4):
        raise InputError(where, f"frame {frame.get('file_path')}: transform_matrix must be 4x4")
    return m @ GL_TO_CV
