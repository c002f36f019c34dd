"""GaussianMesh: TSDF fusion of 3DGS-rendered depth into a mesh, the GOF / 2DGS-style mesh of the 3DGS-only baseline.

The trained Gaussians are rendered at the training cameras (optionally plus poses spline-interpolated between them;
held-out test views are never used). Expected depth ``sum_i w_i z_i / alpha`` is kept where the accumulated opacity
exceeds a threshold, fused with the rendered colours into open3d's sparse ``VoxelBlockGrid``, and the zero level
set is extracted by marching cubes, cropped to the scene bounds and cleaned (largest connected component) like the
SDF meshes.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch
import trimesh

from stages import logger
from stages.common import InputError, ProgressFn, no_progress, track
from stages.gaussians.config import Backend
from stages.gaussians.novel import render_gaussians, resolve_backend
from stages.poses import ExpandPosesConfig, read_cameras, run_expand_poses
from stages.scene.model import Scene, View
from stages.sdf.config import MeshConfig
from stages.sdf.grid import GridGeometry
from stages.sdf.mesh import largest_component

_CPU = o3c.Device("CPU:0")
_BLOCK_RESOLUTION = 8  # voxels per block edge of the sparse grid
_INITIAL_BLOCKS = 4096  # initial hash-map capacity in blocks


@dataclass
class TSDFConfig:
    """GaussianMesh: TSDF fusion of the depth rendered by the trained Gaussians (2DGS / GOF baseline settings)."""

    resolution: int = 256  # cube root of the number of TSDF voxels in the scene bbox, as the SDF grids count theirs (the pipeline: fine_sdf.resolution unless set; 2DGS DTU's 0.004 at diag ~2 is about 290)
    sdf_trunc: float = 5.0  # truncation distance of the signed distance, in voxels (2DGS: 5)
    depth_trunc: float = 0.0  # ignore rendered depth beyond this (normalised units); 0 = farthest scene-bbox corner
    alpha_threshold: float = 0.8  # a pixel's depth is fused only where the rendered opacity exceeds this (drops rims)
    n_interpolated: int = 0  # extra poses spline-interpolated between training cameras (0 = training views only)
    crop_to_bbox: bool = True  # drop triangles with a vertex outside the scene bbox (background Gaussians)
    min_weight: float = 1.0  # mesh only voxels observed (within the truncation band) by at least this many views
    backend: Backend = "auto"  # rasterizer: auto (gsplat on CUDA if installed, else torch), torch, reference, gsplat


@dataclass
class TSDFResult:
    """Key figures of GaussianMesh."""

    n_views: int  # views fused (training + interpolated)
    voxel_length: float  # absolute TSDF voxel edge in normalised units
    mean_valid_fraction: float  # mean fraction of pixels whose depth was fused (alpha above the threshold)
    n_vertices_raw: int  # vertices of mesh_raw.ply (TSDF mesh, cropped)
    n_faces_raw: int  # faces of mesh_raw.ply
    n_vertices: int  # vertices of mesh.ply (after cleaning)
    n_faces: int  # faces of mesh.ply
    n_components: int  # connected components of mesh_raw.ply (mesh.ply keeps the largest when mesh.clean)
    wall_time_s: float  # seconds for rendering, fusion and extraction


def o3d_intrinsic(view: View) -> o3c.Tensor:
    """[3, 3] float64 intrinsics of ``view`` for the voxel block grid, unchanged: its integration kernel reads pixel
    ``floor(u)``, i.e. pixel (u, v) covers [u, u + 1), the project's pixel-centre-at-+0.5 convention."""
    return o3c.Tensor(np.asarray(view.K, np.float64))


def far_depth(view: View, bbox: np.ndarray) -> float:
    """Camera z of the farthest corner of ``bbox`` [2, 3] seen from ``view`` (the automatic depth truncation)."""
    corners = np.stack(np.meshgrid(*bbox.T, indexing="ij"), -1).reshape(-1, 3)  # [8, 3]
    _, z = view.project(corners)
    return float(max(z.max(), 1e-6))


class TSDFFusion:
    """Sparse TSDF volume (open3d tensor ``VoxelBlockGrid``, CPU) sized from the scene bounds.

    ``integrate`` depth maps one view at a time, then ``extract`` the zero level set as a trimesh.
    (open3d 0.20's legacy ``ScalableTSDFVolume`` gave empty meshes here from float and uint16 depth alike, hence the
    tensor grid; its integration kernel reads pixel floor(u), so K needs no half-pixel shift.)

    Args:
        cfg: fusion settings.
        bbox: [2, 3] scene bounds (min, max) in normalised coordinates; sets the voxel size and the crop.
    """

    def __init__(self, cfg: TSDFConfig, bbox: np.ndarray):
        self.cfg = cfg
        self.bbox = np.asarray(bbox, np.float64)
        self.voxel = GridGeometry.from_bbox(self.bbox, cfg.resolution).voxel_size  # the SDF grids' count of voxels
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=(1, 1, 3),
            voxel_size=self.voxel,
            block_resolution=_BLOCK_RESOLUTION,
            block_count=_INITIAL_BLOCKS,  # the CPU hash map grows as needed
            device=_CPU,
        )

    def integrate(self, depth: np.ndarray, color: np.ndarray, view: View) -> None:
        """Fuse one view.

        Args:
            depth: [H, W] camera z in normalised units, 0 where invalid.
            color: [H, W, 3] RGB in [0, 1].
            view: its camera.
        """
        if depth.shape != (view.height, view.width) or color.shape[:2] != depth.shape:
            raise ValueError(f"view {view.name}: depth {depth.shape} / colour {color.shape} do not match the camera")
        trunc = self.cfg.depth_trunc if self.cfg.depth_trunc > 0 else far_depth(view, self.bbox)
        depth = np.where(np.isfinite(depth) & (depth > 0) & (depth < trunc), depth, 0.0).astype(np.float32)  # [H, W]
        if not depth.any():
            return
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth)))
        color_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(np.clip(color, 0, 1), dtype=np.float32)))
        K = o3d_intrinsic(view)
        w2c = o3c.Tensor(np.linalg.inv(view.c2w))
        try:
            blocks = self.grid.compute_unique_block_coordinates(depth_img, K, w2c, 1.0, trunc, self.cfg.sdf_trunc)
        except RuntimeError as e:  # open3d aborts when no voxel block is touched (depth outside the volume)
            if "No block is touched" not in str(e):
                raise
            logger.warning("view %s: its depth touches no voxel of the TSDF volume; skipped", view.name)
            return
        self.grid.integrate(blocks, depth_img, color_img, K, K, w2c, 1.0, trunc, self.cfg.sdf_trunc)

    def extract(self) -> trimesh.Trimesh:
        """Marching-cubes mesh of the fused volume (vertex colours), cropped to the bbox when ``cfg.crop_to_bbox``."""
        if self.grid.hashmap().size() == 0:
            return trimesh.Trimesh()
        m = self.grid.extract_triangle_mesh(weight_threshold=self.cfg.min_weight)
        if "positions" not in m.vertex or "indices" not in m.triangle:
            return trimesh.Trimesh()
        vertices = m.vertex.positions.numpy().astype(np.float64)  # [V, 3]
        faces = m.triangle.indices.numpy().astype(np.int64)  # [F, 3]
        colors = None
        if "colors" in m.vertex:
            colors = (np.clip(m.vertex.colors.numpy(), 0, 1) * 255 + 0.5).astype(np.uint8)  # [V, 3]
        mesh = trimesh.Trimesh(vertices, faces, vertex_colors=colors, process=True)  # merges block-seam duplicates
        if self.cfg.crop_to_bbox and len(faces):
            inside = np.all((vertices >= self.bbox[0]) & (vertices <= self.bbox[1]), axis=1)  # [V]
            mesh.update_faces(inside[faces].all(axis=1))
            mesh.remove_unreferenced_vertices()
        return mesh


def fuse_depth_maps(
    depths: Sequence[np.ndarray],  # each [H, W]
    colors: Sequence[np.ndarray],  # each [H, W, 3]
    views: Sequence[View],
    cfg: TSDFConfig,
    bbox: np.ndarray,  # [2, 3]
) -> trimesh.Trimesh:
    """TSDF-fuse depth maps (camera z, 0 = invalid) and colours of ``views`` into one mesh (not cleaned).

    Args:
        depths: per-view [H, W] depth in normalised units.
        colors: per-view [H, W, 3] RGB in [0, 1].
        views: cameras (K, c2w, size).
        cfg: fusion settings.
        bbox: [2, 3] scene bounds (voxel size and crop).

    Returns:
        The extracted triangle mesh with vertex colours.
    """
    fusion = TSDFFusion(cfg, bbox)
    for depth, color, view in zip(depths, colors, views, strict=True):
        fusion.integrate(depth, color, view)
    return fusion.extract()


def fusion_views(scene: Scene, scene_dir: Path, n_interpolated: int, out_dir: Path) -> list[View]:
    """Training views plus ``n_interpolated`` poses spline-interpolated between them (ExpandPoses' spline, whose
    ``cameras.json`` is kept in ``out_dir/interpolated/``). Held-out test views are never fused."""
    views = list(scene.train_views)
    if n_interpolated > 0:
        folder = out_dir / "interpolated"
        folder.mkdir(parents=True, exist_ok=True)
        run_expand_poses(scene_dir, ExpandPosesConfig(mode="spline", n_views=n_interpolated), folder)
        views += read_cameras(folder / "cameras.json")
    return views


def run_tsdf_mesh(
    gaussians: Path,
    scene_dir: Path,
    cfg: TSDFConfig,
    mesh_cfg: MeshConfig,
    out_dir: Path,
    progress: ProgressFn = no_progress,
    device: Optional[torch.device] = None,
) -> TSDFResult:
    """Render the Gaussians' depth at the training cameras, TSDF-fuse it and write ``mesh_raw.ply`` and ``mesh.ply``.

    Args:
        gaussians: ``gaussians.ply`` in the standard 3DGS layout.
        scene_dir: prepared scene folder (cameras, bbox, background).
        cfg: fusion settings.
        mesh_cfg: the SDF stage's ``MeshConfig`` (its ``clean`` flag selects largest-component cleaning).
        out_dir: output folder (exists, empty).
        progress: progress callback.
        device: torch device of the rasterizer (CPU when None).

    Returns:
        Key figures; raises ``InputError`` naming ``gaussians`` when the fused mesh is empty.
    """
    t0 = time.time()
    out_dir = Path(out_dir)
    device = device or torch.device("cpu")
    scene = Scene.load(Path(scene_dir))
    views = fusion_views(scene, Path(scene_dir), cfg.n_interpolated, out_dir)
    if not views:
        raise InputError(Path(scene_dir) / "scene.json", "scene has no training views to fuse")
    fusion = TSDFFusion(cfg, scene.bbox)
    renders = render_gaussians(
        gaussians, views, scene.background_rgb, device=device, backend=resolve_backend(cfg.backend, device)
    )
    valid_fractions = []
    for r in track(renders, total=len(views), desc="TSDF fusion", progress=progress):
        valid = r.alpha > cfg.alpha_threshold  # [H, W]
        valid_fractions.append(float(valid.mean()))
        fusion.integrate(np.where(valid, r.depth, 0.0), r.rgb, r.view)
    raw = fusion.extract()
    if len(raw.faces) == 0:
        raise InputError(gaussians, "TSDF fusion of the rendered depth gave an empty mesh (no opaque Gaussians seen)")
    cleaned, n_components = largest_component(raw)
    mesh = cleaned if mesh_cfg.clean else raw
    raw.export(out_dir / "mesh_raw.ply")
    mesh.export(out_dir / "mesh.ply")
    logger.info(
        "TSDF mesh: %d views, voxel %.4f, %d -> %d faces", len(views), fusion.voxel, len(raw.faces), len(mesh.faces)
    )
    return TSDFResult(
        n_views=len(views),
        voxel_length=round(fusion.voxel, 6),
        mean_valid_fraction=round(float(np.mean(valid_fractions)), 4),
        n_vertices_raw=len(raw.vertices),
        n_faces_raw=len(raw.faces),
        n_vertices=len(mesh.vertices),
        n_faces=len(mesh.faces),
        n_components=int(n_components),
        wall_time_s=round(time.time() - t0, 2),
    )
