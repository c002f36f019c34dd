"""NeuSG (Chen et al. 2023): joint optimisation of the project's grid SDF and 3D Gaussians with the point,
scale and alignment guidance losses. ``run_joint_sdf`` is used by the NeuSG task and by SurfaceSplat's FineSDF with
``cycle.neusg_constraints``."""
from stages.neusg.config import NeuSGConfig
from stages.neusg.losses import GuidanceLosses, align_loss, guidance_losses, point_loss, scale_loss, thin_axis
from stages.neusg.run import NeuSGResult, run_joint_sdf

__all__ = [
    "GuidanceLosses", "NeuSGConfig", "NeuSGResult", "align_loss", "guidance_losses", "point_loss", "run_joint_sdf",
    "scale_loss", "thin_axis",
]  # fmt: skip
