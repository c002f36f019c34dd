"""Reading a triangle mesh file (PLY / OBJ / GLB / ...) as the stages and the report expect it."""
from __future__ import annotations

from pathlib import Path

import trimesh

from stages.common import InputError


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
