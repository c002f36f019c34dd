"""Typed configuration of the 3DGS stages: SamplePoints, TrainGaussians, RenderNovelViews.

Defaults are the paper settings at full size (SurfaceSplat: ~5k mesh samples per view, 3DGS 7k iterations with
graphdeco's learning rates, densification from 500 every 100, opacity reset at 3k). The 3DGS schedule is given as
fractions of ``iterations`` (``*_frac``) so that it follows the budget; at 7k iterations it is graphdeco's in steps.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from stages.common import steps_of

InitMode = Literal["colmap", "mesh", "mesh+colmap", "random"]
Backend = Literal["auto", "torch", "reference", "gsplat"]


@dataclass
class SamplePointsConfig:
    """SamplePoints: surface points from mesh depth in every training view (+ sparse background points)."""

    init: InitMode = "mesh+colmap"  # colmap = sparse points only, mesh = mesh samples only, mesh+colmap = both, random = n_random points in the bbox (no geometry)
    points_per_view: int = 5000  # mesh depth pixels sampled per training view (paper: ~5k per view)
    use_mask: bool = True  # keep only depth pixels inside the view's object mask when it has one
    background_margin: float = 0.02  # sparse points count as background when farther than this from the mesh
    n_random: int = 10000  # random points inside the bbox: init=random, or init=colmap finding no sparse points
    seed: int = 0  # random seed of the pixel / random-point sampling


@dataclass
class GaussiansConfig:
    """TrainGaussians: the standard 3DGS optimisation (graphdeco schedule, learning rates and densification)."""

    iterations: int = 7000  # optimisation steps, one training view each
    sh_degree: int = 3  # maximum spherical-harmonics degree
    sh_increase_every_frac: float = 0.142857  # SH degree +1 every this fraction of the run (7k: 1000; 0 = full at once)
    sh_views_per_coefficient: float = 2.0  # the active SH degree l is capped at (l + 1)^2 <= training views / this: 5 views -> 0, 10 -> 1, 18 -> 2, 32 -> 3 (a few views cannot pin down view dependence; the PLY keeps sh_degree's layout, higher bands zero); 0 = no cap
    init_opacity: float = 0.1  # opacity of freshly initialised Gaussians
    position_lr_init: float = 1.6e-4  # position learning rate at step 0 (times the scene extent)
    position_lr_final: float = 1.6e-6  # position learning rate at the last step (times the scene extent)
    feature_lr: float = 2.5e-3  # learning rate of the SH DC colour (higher orders use feature_lr / 20)
    opacity_lr: float = 0.05  # learning rate of the opacity logits
    scaling_lr: float = 5e-3  # learning rate of the log scales
    rotation_lr: float = 1e-3  # learning rate of the raw quaternions
    lambda_dssim: float = 0.2  # weight of D-SSIM in (1 - l) * L1 + l * D-SSIM
    flatten_weight: float = 0.0  # > 0: add this x mean_i min_k s_ik / extent (NeuSG's L_scale in scene units) to every step's loss: flat, surfel-like Gaussians (0 = graphdeco's loss)
    densify_from_frac: float = 0.0714286  # densification starts after this fraction of the run (7k: step 500)
    densify_until_frac: float = 0.5  # ... and stops at this fraction of the run (7k: step 3500)
    densify_every_frac: float = 0.0142857  # densify / prune period, a fraction of the run (7k: every 100 steps)
    densify_grad_threshold: float = 2e-4  # mean NDC-space gradient norm above which a Gaussian is cloned or split
    percent_dense: float = 0.01  # clone if max scale <= percent_dense * extent, else split
    opacity_reset_every_frac: float = 0.428571  # opacities -> min(o, 0.01) every this fraction (7k: 3000; 0 = never)
    min_opacity: float = 0.005  # prune Gaussians more transparent than this
    max_screen_size: float = 0.0  # after the first reset, prune Gaussians with a screen radius above this (px; 0 = off)
    max_world_size: float = 0.1  # after the first opacity reset, prune Gaussians larger than this times the extent
    max_gaussians: int = 0  # stop cloning/splitting once the model holds this many Gaussians (0 = no cap)
    backend: Backend = "auto"  # rasterizer: auto (gsplat on CUDA if installed, else torch), torch, reference, gsplat
    checkpoint_every: int = 0  # write checkpoint.pt every this many steps (0 = auto: ~5 per run)
    log_every: int = 0  # append a row to log.csv every this many steps (0 = auto: ~100 rows per run)
    seed: int = 0  # random seed

    def schedule(self) -> GaussianSchedule:
        """The schedule in steps of this run: each fraction times ``iterations``, rounded, >= 1 (0 stays 0)."""
        steps = lambda frac: steps_of(frac, self.iterations) if frac > 0 else 0  # noqa: E731
        return GaussianSchedule(
            sh_increase_every=steps(self.sh_increase_every_frac),
            densify_from=steps(self.densify_from_frac),
            densify_until=steps(self.densify_until_frac),
            densify_every=steps_of(self.densify_every_frac, self.iterations),
            opacity_reset_every=steps(self.opacity_reset_every_frac),
        )


@dataclass(frozen=True)
class GaussianSchedule:
    """The 3DGS schedule of one run in steps (graphdeco's quantities, from :meth:`GaussiansConfig.schedule`)."""

    sh_increase_every: int  # raise the active SH degree by one every this many steps (0 = full degree at once)
    densify_from: int  # densify after this step ...
    densify_until: int  # ... and before this one (gradient statistics are gathered before it too)
    densify_every: int  # densify / prune period
    opacity_reset_every: int  # opacity reset period before densify_until (0 = never)


@dataclass
class NovelViewsConfig:
    """RenderNovelViews: render the expanded poses with the trained Gaussians into an extra-view scene folder."""

    alpha_threshold: float = 0.5  # pixels with rendered alpha above this are object (masks/<name>.png with mask_coverage 0; the confidence terms' object pixels)
    write_masks: bool = True  # also write masks/ (FineSDF can then use the rendered views with a mask loss)
    mask_coverage: float = 0.02  # > 0: masks/ hold the alpha as the object's coverage (FineSDF's edge_rays fit the fractional pixels to it), 0 below this and 1 above 1 - this; 0: alpha > alpha_threshold as 0 / 1 (bench/quality.py: 0.02 better in cycles 1 and 2, see the README)
    alpha_floor: float = 0.7  # with mask_coverage > 0, the coverage is (alpha - this) / (1 - this): at new poses the Gaussians' tails fatten the outline (at the training views their alpha matches the masks), so this much alpha counts as none (bench/quality.py, 5 views, 1 cycle / SDF-only 0.847x against 0.881x at 0, lower on every scene; 0.85 lower still but rougher, 0.95 worse: README); 0 = the alpha itself
    max_translucent: float = 0.25  # with mask_coverage > 0, a view whose render is see-through where it should be solid (more than this share of the pixels over 2 px inside the outline of alpha > alpha_threshold below 1 - mask_coverage) gets alpha > alpha_threshold instead: taken as coverage that alpha asks the fine SDF for holes (5 views: 0.42-0.53 per view on DTU scan24, 0.00-0.10 on the synthetic shapes); 1 = never
    # Per-pixel confidence of the renders (confidence/<name>.png, FineSDF's per-ray loss weight): the product of the
    # terms switched on; all off = every pixel weighs 1 (the paper's plain use of the renders; 5-view bench: the photo
    # term as configured makes 1 cycle / SDF-only 0.994x on average against 0.998x, see the README).
    confidence_alpha: bool = False  # weigh by the alpha's certainty |2 alpha - 1| (half-transparent edges count less)
    confidence_depth: float = 0.0  # > 0: weigh by exp(-(dz / this)^2 / 2), dz = 3DGS depth - the cycle's mesh depth (normalised units); object in only one of them = 0
    confidence_angle_deg: float = 0.0  # > 0: weigh by exp(-(theta / this)^2 / 2), theta = angle at the rendered point between the ray and the nearest training camera's
    confidence_photo: float = 0.05  # > 0: weigh object pixels by exp(-(e / this)^2 / 2), e = mean |RGB| difference between the render and the nearest training photographs at the rendered point (the smallest over them; none sees it: 0)
    confidence_photo_views: int = 2  # how many training views (nearest in direction from the object centre) confidence_photo compares with
    confidence_photo_radius: int = 1  # confidence_photo takes the best match within this many pixels of the projection (the renders' depth is off by about a pixel: without it every texture edge counts as a mismatch)
    backend: Backend = "auto"  # rasterizer: auto (gsplat on CUDA if installed, else torch), torch, reference, gsplat
