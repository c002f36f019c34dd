"""Computation of the SurfaceSplat / NeuSG stages. Importable and testable without Luigi.

Every stage is a plain function ``run_<stage>(inputs..., cfg, out_dir, progress) -> Result``.
"""
import logging

logger = logging.getLogger("stages")
