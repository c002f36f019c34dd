"""Reading a triangle mesh file (PLY / OBJ / GLB / ...) as the stages and the report expect it, and ray casting it."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from stages.common import InputError

if TYPE_CHECKING:
    import open3d as o3d


def load_mesh(path: Path) -> trimesh.Trimesh:
    """The triangles of ``path`` as stored (a multi-part file concatenated, nothing merged or reordered).

    Raises:
        InputError: naming the file when it is missing, unreadable or has no triangles.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "mesh does not exist")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on corrupt files
        raise InputError(path, f"unreadable mesh: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(path, "empty mesh (no triangles)")
    return mesh


def raycasting_scene(mesh: trimesh.Trimesh) -> "o3d.t.geometry.RaycastingScene":
    """An open3d raycasting scene holding ``mesh`` (open3d is imported here: reading a mesh does not need it)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    return scene
