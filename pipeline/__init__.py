"""Luigi layer of SurfaceSplat: tasks, config loading, content-addressed artifacts, cluster submission.

``luigi --module pipeline SurfaceSplatCycle --scene demo --local-scheduler`` finds every task here.
"""
import logging
from pathlib import Path

import luigi.configuration

import stages  # noqa: F401  (first of the computation: it sets OMP_WAIT_POLICY before torch loads)

# Shipped Luigi settings (non-zero exit codes on failure, check_complete_on_run); a luigi.cfg of the user's wins.
_CFG = str(Path(__file__).with_name("luigi.cfg"))
_paths = getattr(luigi.configuration.get_config(), "_config_paths", None)
if isinstance(_paths, list) and _CFG not in _paths:
    _paths.insert(0, _CFG)  # lowest priority: /etc/luigi and ./luigi.cfg still override it
    luigi.configuration.get_config().reload()
elif _paths is None:
    luigi.configuration.add_config_path(_CFG)

from pipeline import errors  # noqa: E402
from pipeline.batch import Batch  # noqa: E402
from pipeline.neusg import NeuSG  # noqa: E402
from pipeline.tasks import (  # noqa: E402
    CoarseSDF,
    ExpandPoses,
    ExtractMesh,
    FineSDF,
    GaussianMesh,
    PrepareScene,
    RenderNovelViews,
    SamplePoints,
    SparsePoints,
    StereoPoints,
    TrainGaussians,
    VisualHull,
)
from pipeline.workflows import Ablation, Evaluate, GaussiansOnly, SDFOnly, SurfaceSplatCycle  # noqa: E402

logger = logging.getLogger("pipeline")
errors.install()  # bad input: one line on the console, exit code 2 (see pipeline/errors.py)

__all__ = [
    "Ablation", "Batch", "CoarseSDF", "Evaluate", "ExpandPoses", "ExtractMesh", "FineSDF", "GaussianMesh",
    "GaussiansOnly", "NeuSG", "PrepareScene", "RenderNovelViews", "SDFOnly", "SamplePoints", "SparsePoints",
    "StereoPoints", "SurfaceSplatCycle", "TrainGaussians", "VisualHull",
]
