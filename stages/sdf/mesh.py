"""ExtractMesh: marching cubes on an SDF grid (blurred, thin-plate faired) resampled to its own resolution, then
largest-component cleaning."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy import ndimage
from skimage import measure

from stages import logger
from stages.common import InputError, ProgressFn, no_progress
from stages.sdf.config import MeshConfig
from stages.sdf.grid import GridGeometry, blur_dense, gaussian_kernel, resample, thin_plate_fairing
from stages.sdf.io import SDFVolume, read_sdf_h5


@dataclass
class MeshResult:
    """Key figures of an ExtractMesh run."""

    n_vertices: int  # vertices of mesh.ply
    n_faces: int  # faces of mesh.ply
    n_vertices_raw: int  # vertices of mesh_raw.ply
    n_faces_raw: int  # faces of mesh_raw.ply
    n_components: int  # connected components of the raw mesh
    removed_components: int  # components dropped by the cleaning
    watertight: bool  # mesh.ply is closed and manifold
    grid_shape: list[int]  # marching-cubes grid points per axis
    area: float  # surface area of mesh.ply (normalised units)


def smoothed_sdf(vol: SDFVolume, cfg: MeshConfig) -> np.ndarray:
    """The SDF grid [X, Y, Z] whose zero level ExtractMesh meshes: blurred by ``cfg.smooth_sigma`` voxels and, with
    ``cfg.fairing_tau`` > 0, thin-plate faired within thickness-aware limits.

    The fairing changes the blurred field by at most the local half-thickness of the part less ``fairing_margin``
    voxels where it removes material (raises the SDF), and of the gap where it adds material: the half-thickness at a
    point is the largest |SDF| of the blurred field on that side of the surface within ``fairing_radius`` grid points.
    Walls a few voxels thick lose their bumps; a leg or a handle about as thin as the margin keeps the blurred shape
    instead of being cut through. Points outside the visual hull stay positive throughout.
    """
    voxel = vol.geom.voxel_size

    def outside_positive(field: np.ndarray) -> np.ndarray:
        return np.where(vol.hull, field, np.maximum(field, voxel))

    sdf = outside_positive(vol.sdf)
    base = sdf
    if cfg.smooth_sigma > 0:  # a linear field (a flat wall) is kept; voxel-scale undulations are damped
        table = torch.from_numpy(sdf).reshape(-1, 1)
        base = outside_positive(blur_dense(table, vol.geom, gaussian_kernel(cfg.smooth_sigma)).view(sdf.shape).numpy())
    if cfg.fairing_tau <= 0:
        return base
    base = base.astype(np.float64)
    window = 2 * cfg.fairing_radius + 1
    margin = cfg.fairing_margin * voxel
    max_raise = np.maximum(ndimage.grey_dilation(np.maximum(-base, 0), size=window) - margin, 0)
    max_lower = np.maximum(ndimage.grey_dilation(np.maximum(base, 0), size=window) - margin, 0)
    faired = base + np.clip(thin_plate_fairing(sdf, cfg.fairing_tau) - base, -max_lower, max_raise)
    return outside_positive(faired).astype(np.float32)


def marching_cubes(vol: SDFVolume, dst: GridGeometry, cfg: MeshConfig, source: Path) -> trimesh.Trimesh:
    """Zero level set of the SDF smoothed as ``cfg`` says (:func:`smoothed_sdf`) and resampled trilinearly onto the
    grid ``dst``, in world coordinates.

    Points outside the visual hull are held positive and the volume is closed by a positive border, so the surface
    is closed. Faces are oriented outward (towards positive SDF).
    """
    sdf = torch.from_numpy(smoothed_sdf(vol, cfg))
    fine = resample(sdf, vol.geom, dst, cfg.chunk).numpy()
    fine = np.pad(fine, 1, constant_values=max(dst.voxel_size, float(np.abs(fine).max())))
    if not (fine.min() < 0 < fine.max()):
        raise InputError(source, "no zero level set (the SDF does not change sign)")
    h = dst.voxel_size
    verts, faces, _, _ = measure.marching_cubes(fine, level=0.0, spacing=(h, h, h), gradient_direction="descent")
    if len(faces) == 0:
        raise InputError(source, "no zero level set (marching cubes found no surface)")
    verts = verts + np.array(dst.origin) - h  # undo the padding
    return trimesh.Trimesh(verts, faces, process=True)


def largest_component(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, int]:
    """The connected component with the most faces, and the number of components."""
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    counts = np.bincount(labels)
    out = mesh.copy()
    out.update_faces(labels == int(np.argmax(counts)))
    out.remove_unreferenced_vertices()
    return out, len(counts)


def run_extract_mesh(
    sdf_h5: Path, cfg: MeshConfig, out_dir: Path, progress: ProgressFn = no_progress
) -> MeshResult:
    """Extract ``mesh_raw.ply`` (marching cubes at level 0) and ``mesh.ply`` (cleaned) from an ``sdf.h5``.

    Args:
        sdf_h5: SDF grid written by CoarseSDF / FineSDF.
        cfg: marching-cubes resolution and cleaning switch.
        out_dir: existing folder for the two PLY files (normalised scene coordinates).
        progress: progress callback.

    Returns:
        Vertex / face counts, components, watertightness.

    Raises:
        InputError: when the SDF has no zero level set.
    """
    out_dir = Path(out_dir)
    vol = read_sdf_h5(sdf_h5)
    progress(0.0, "marching cubes")
    geom = GridGeometry.from_bbox(vol.geom.bbox, cfg.resolution)
    raw = marching_cubes(vol, geom, cfg, Path(sdf_h5))
    raw.export(out_dir / "mesh_raw.ply")
    progress(0.7, "cleaning mesh")
    cleaned, n_components = largest_component(raw)
    mesh = cleaned if cfg.clean else raw
    mesh.export(out_dir / "mesh.ply")
    progress(1.0, "mesh done")
    removed = n_components - 1 if cfg.clean else 0
    logger.info("mesh: %d faces, %d components (%d removed)", len(mesh.faces), n_components, removed)
    return MeshResult(
        n_vertices=len(mesh.vertices),
        n_faces=len(mesh.faces),
        n_vertices_raw=len(raw.vertices),
        n_faces_raw=len(raw.faces),
        n_components=n_components,
        removed_components=removed,
        watertight=bool(mesh.is_watertight),
        grid_shape=list(geom.shape),
        area=float(mesh.area),
    )
