"""SDF stages in the manner of Voxurf: dense SDF + feature grids, NeuS volume rendering, marching cubes.

``run_coarse_sdf`` (CoarseSDF), ``run_extract_mesh`` (ExtractMesh), ``run_fine_sdf`` (FineSDF) and ``render_sdf``
(render any view from a trained model, see ``load_model``).
"""
from stages.sdf.coarse import CoarseSDFResult, run_coarse_sdf
from stages.sdf.config import CoarseSDFConfig, FineSDFConfig, MeshConfig
from stages.sdf.fine import FineSDFResult, run_fine_sdf
from stages.sdf.mesh import MeshResult, run_extract_mesh
from stages.sdf.model import SDFModel, load_model
from stages.sdf.render import render_sdf

__all__ = [
    "CoarseSDFConfig", "CoarseSDFResult", "FineSDFConfig", "FineSDFResult", "MeshConfig", "MeshResult", "SDFModel",
    "load_model", "render_sdf", "run_coarse_sdf", "run_extract_mesh", "run_fine_sdf",
]  # fmt: skip
