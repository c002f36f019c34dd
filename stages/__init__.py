"""Computation of the SurfaceSplat / NeuSG stages. Importable and testable without Luigi.

Every stage is a plain function ``run_<stage>(inputs..., cfg, out_dir, progress) -> Result``.
"""
import logging
import os

# Busy-waiting OpenMP threads make torch ~15x slower on a loaded 2-core machine (bench/rasterizer.py); two processes
# side by side took 94 s each against 2.5 s passive (README, "Devices and threads"). libgomp reads this once, when
# torch loads it, so it is set here, before any stage module imports torch: every entry point (Luigi, the benches,
# the tests, a user's script) imports this package first.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

logger = logging.getLogger("stages")
