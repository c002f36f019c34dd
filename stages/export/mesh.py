"""The exported mesh: optional quadric decimation, per-vertex colours from the SDF's colour network, PLY/OBJ/GLB."""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import open3d as o3d
import torch
import trimesh

from stages.sdf import grid as G
from stages.sdf.model import SDFModel
from stages.sdf.render import dense_gather

MeshFormat = Literal["ply", "obj", "glb"]
MESH_FORMATS: tuple[MeshFormat, ...] = ("ply", "obj", "glb")


def decimate(mesh: trimesh.Trimesh, target_faces: int) -> trimesh.Trimesh:
    """Quadric-error decimation (open3d, Garland-Heckbert) to about ``target_faces`` faces, per-vertex colours
    carried along; unchanged when the mesh already has no more."""
    if len(mesh.faces) <= target_faces:
        return mesh
    o3 = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
    )
    colored = mesh.visual.kind == "vertex"
    if colored:
        o3.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0)
    out = o3.simplify_quadric_decimation(int(target_faces))
    out.remove_unreferenced_vertices()
    small = trimesh.Trimesh(np.asarray(out.vertices), np.asarray(out.triangles), process=False)
    return with_colors(small, np.clip(np.asarray(out.vertex_colors), 0, 1)) if colored else small


@torch.no_grad()
def vertex_colors(model: SDFModel, vertices: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """[V, 3] float RGB in [0, 1] of the colour network at mesh vertices [V, 3] (normalised frame).

    The colour is the one seen looking straight at the surface: view direction = -normal, normal = the SDF's
    gradient (as the renderer computes it). A network trained with ``view_dependent: false`` ignores the direction,
    so this is its whole colour; a view-dependent one gives its head-on colour.
    """
    gather = dense_gather(model)
    out = []
    for start in range(0, len(vertices), chunk):
        pts = torch.from_numpy(np.asarray(vertices[start:start + chunk], np.float32)).to(model.device)
        cells = G.lookup(model.geom, pts)
        sdf_vals, feat_rows = gather(G.stencil_indices(model.geom, cells, with_gradient=True))
        sdf, grad = G.interpolate_sdf(sdf_vals, cells.weights, model.geom.voxel_size)
        normals = torch.nn.functional.normalize(grad, dim=-1)
        feats = G.interpolate_rows(feat_rows, cells.weights)
        out.append(model.color(pts, -normals, sdf, normals, feats)["rgb"].clamp(0, 1).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, 3), np.float32)


def with_colors(mesh: trimesh.Trimesh, rgb: np.ndarray) -> trimesh.Trimesh:
    """A copy of ``mesh`` carrying per-vertex colours ``rgb`` [V, 3] in [0, 1] (stored as RGBA uint8)."""
    out = mesh.copy()
    rgba = np.concatenate([np.round(np.asarray(rgb) * 255), np.full((len(rgb), 1), 255)], axis=1).astype(np.uint8)
    out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=rgba)
    return out


def write_mesh(mesh: trimesh.Trimesh, stem: Path, formats: Sequence[MeshFormat] = MESH_FORMATS) -> list[Path]:
    """Write ``mesh`` as ``<stem>.ply`` (binary, vertex normals and colours), ``.obj`` (``v x y z r g b`` and
    ``vn``) and ``.glb`` (glTF 2.0 binary, COLOR_0). Returns the files written."""
    paths = []
    for fmt in formats:
        path = Path(stem).with_suffix(f".{fmt}")
        if fmt == "ply":
            data = trimesh.exchange.ply.export_ply(mesh, vertex_normal=True)
        elif fmt == "obj":
            data = trimesh.exchange.obj.export_obj(mesh, include_normals=True, include_color=True).encode()
        elif fmt == "glb":
            data = trimesh.exchange.gltf.export_glb(trimesh.Scene(mesh), include_normals=True)
        else:
            raise ValueError(f"unknown mesh format {fmt!r}; choose from {MESH_FORMATS}")
        path.write_bytes(data)
        paths.append(path)
    return paths
