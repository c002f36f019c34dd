"""World-frame results (``result/``) and the ``export`` command's files, from a finished workflow's stage files.

``write_results`` maps the final mesh and Gaussians to the source's world frame and writes ``transform.json``;
``run_export`` writes everything a user takes into other tools (see ``ExportResult`` for the file names).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import trimesh

from stages import logger
from stages.common import InputError, ProgressFn, no_progress
from stages.export.cameras import write_cameras
from stages.export.mesh import MESH_FORMATS, MeshFormat, decimate, vertex_colors, with_colors, write_mesh
from stages.export.splat import write_splat
from stages.export.world import gaussians_to_world, mesh_to_world, write_transform_json
from stages.gaussians.ply import read_ply, write_ply
from stages.meshfile import load_mesh
from stages.scene.model import Scene
from stages.sdf.model import load_model


@dataclass
class ExportInputs:
    """Stage files of a finished workflow (normalised frame)."""

    scene_dir: Path  # prepared scene folder (scene.json: to_world, cameras)
    mesh: Path  # final mesh.ply
    gaussians: Optional[Path] = None  # final gaussians.ply, if the workflow has Gaussians
    sdf_h5: Optional[Path] = None  # the SDF the mesh was extracted from (with color.pt beside it), for colours


@dataclass
class ExportConfig:
    """What ``run_export`` writes."""

    mesh_formats: tuple[MeshFormat, ...] = MESH_FORMATS  # mesh files: any of ply, obj, glb
    decimate: Optional[int] = None  # target face count of the exported mesh (open3d quadric decimation); None = all
    colors: bool = True  # per-vertex colours from the SDF's colour network (needs sdf_h5 and its color.pt)


@dataclass
class ExportResult:
    """Files written by ``run_export`` (paths relative to its folder) and key figures."""

    files: list[str] = field(default_factory=list)  # every file written, relative to the export folder
    n_vertices: int = 0  # exported mesh vertices
    n_faces: int = 0  # exported mesh faces
    n_gaussians: int = 0  # exported Gaussians
    scale: float = 1.0  # world length of one normalised unit


def write_results(inputs: ExportInputs, out_dir: Path) -> list[Path]:
    """``mesh.ply``, ``gaussians.ply`` (when there are Gaussians) and ``transform.json`` in the world frame."""
    scene = Scene.load(inputs.scene_dir)
    out_dir = Path(out_dir)
    written = write_mesh(mesh_to_world(load_mesh(inputs.mesh), scene.to_world), out_dir / "mesh", ("ply",))
    if inputs.gaussians is not None:
        written.append(write_ply(out_dir / "gaussians.ply", gaussians_to_world(read_ply(inputs.gaussians),
                                                                                scene.to_world)))  # fmt: skip
    written.append(write_transform_json(out_dir / "transform.json", scene))
    return written


def export_mesh(inputs: ExportInputs, cfg: ExportConfig, to_world: np.ndarray, device: torch.device) -> trimesh.Trimesh:
    """The final mesh, decimated when asked, coloured by the SDF's colour net, in the world frame."""
    mesh = load_mesh(inputs.mesh)
    if cfg.decimate is not None:
        mesh = decimate(mesh, cfg.decimate)
    if cfg.colors:
        if inputs.sdf_h5 is None:
            raise InputError(inputs.mesh, "no SDF beside this mesh to colour it (export without colours)")
        model = load_model(inputs.sdf_h5, Path(inputs.sdf_h5).with_name("color.pt"), device)
        mesh = with_colors(mesh, vertex_colors(model, np.asarray(mesh.vertices)))
    return mesh_to_world(mesh, to_world)


def run_export(
    inputs: ExportInputs,
    cfg: ExportConfig,
    out_dir: Path,
    device: Optional[torch.device] = None,
    progress: ProgressFn = no_progress,
) -> ExportResult:
    """Write the export folder, everything in the source's world frame and units.

    Args:
        inputs: the workflow's stage files.
        cfg: mesh formats, decimation, colours.
        out_dir: folder (created) that receives ``mesh.{ply,obj,glb}``, ``splat.ply`` (graphdeco 3DGS layout),
            ``splat.splat`` (antimatter15 web format), ``cameras/`` (nerfstudio ``transforms.json``, COLMAP
            ``sparse/0``, ``images/``, ``masks/``) and ``transform.json`` (to_world and the world cameras).
        device: where the colour network runs (default CPU).
        progress: progress callback.

    Returns:
        The files written and key figures.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scene = Scene.load(inputs.scene_dir)
    device = device or torch.device("cpu")
    progress(0.0, "mesh")
    mesh = export_mesh(inputs, cfg, scene.to_world, device)
    written = write_mesh(mesh, out_dir / "mesh", cfg.mesh_formats)
    result = ExportResult(n_vertices=len(mesh.vertices), n_faces=len(mesh.faces), scale=scene.scale)
    if inputs.gaussians is not None:
        progress(0.4, "splats")
        gaussians = gaussians_to_world(read_ply(inputs.gaussians), scene.to_world)
        written += [write_ply(out_dir / "splat.ply", gaussians), write_splat(out_dir / "splat.splat", gaussians)]
        result.n_gaussians = len(gaussians)
    progress(0.7, "cameras")
    cameras = write_cameras(scene, out_dir / "cameras")
    written += sorted(p for p in cameras.rglob("*") if p.is_file())
    written.append(write_transform_json(out_dir / "transform.json", scene))
    result.files = [str(p.relative_to(out_dir)) for p in written]
    logger.info("export: %d files in %s (mesh %d faces, %d Gaussians, world scale %.4g)", len(result.files),
                out_dir, result.n_faces, result.n_gaussians, result.scale)  # fmt: skip
    progress(1.0, "done")
    return result
