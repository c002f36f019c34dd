"""Typed configuration of the SDF stages (CoarseSDF, ExtractMesh, FineSDF); defaults = paper settings at full size."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal, Optional

from stages.sdf.optim import SecondMoment

RgbLoss = Literal["mse", "l1"]
TVRegion = Literal["touched", "band"]
GradientMode = Literal["central", "trilinear"]
SectionMode = Literal["extrapolated", "sampled"]
AnchorPoints = Literal["sparse", "stereo"]
SDFInit = Literal["auto", "sphere", "visual_hull", "ground_truth"]


@dataclass
class SDFTrainConfig:
    """Settings shared by the coarse and the fine SDF trainers (Voxurf-style dense grids, NeuS rendering)."""

    iterations: int = 10000  # training iterations
    batch_rays: int = 8192  # rays per iteration, drawn at random from all training pixels
    step_ratio: float = 0.5  # ray-marching step in voxels
    gradient: GradientMode = "central"  # SDF gradient: central differences (smooth, Voxurf) | trilinear (8x cheaper)
    section: SectionMode = "sampled"  # SDF at the ends of a sample's ray section: sampled from the grid (consecutive sections share them: exact transmittance) | extrapolated with the gradient (NeuS; biased where |grad f| varies, see the README)
    feature_channels: int = 12  # channels of the colour feature grid
    lr_sdf: float = 1e-2  # Adam learning rate of the SDF grid (normalised length units; 2x per_entry's 5e-3: blend halves typical steps)
    sdf_second_moment: SecondMoment = "blend"  # Adam's second moment on the SDF grid: per_entry | shared (one RMS: smooth steps) | blend (both: smoother walls, see the README)
    lr_feature: float = 0.03  # Adam learning rate of the feature grid (calm: few rays a surface voxel per step, ~0.1 on the fine grid at the demo's size and at full size alike)
    lr_net: float = 1e-3  # Adam learning rate of the colour MLP(s)
    sdf_warmup_frac: float = 0.0  # the SDF's learning rate ramps from 0 over this fraction of the run (colour fits first)
    lr_final_ratio: float = 0.1  # learning rates decay exponentially to this fraction at the last iteration
    inv_s_start: float = 5.0  # NeuS inverse standard deviation s at iteration 0
    inv_s_end: float = 205.0  # s at the last iteration (linear schedule)
    rgb_loss: RgbLoss = "mse"  # photometric loss: mse | l1
    tv_sdf_weight: float = 0.1  # weight of the total-variation gradient on the SDF grid (added to touched voxels)
    tv_grad_weight: float = 0.1  # weight of the total variation of the SDF gradient (bi-Laplacian smoothing)
    tv_region: TVRegion = "touched"  # where the TV terms act: touched (the batch's cell corners) | band (every near-surface point)
    tv_feature_weight: float = 0.0  # weight of the total-variation gradient on the feature grid
    eikonal_weight: float = 0.1  # weight of the eikonal loss (|grad f| - 1)^2 on the samples (Voxurf: off)
    mask_weight: float = 0.1  # weight of the BCE between rendered opacity and the mask (views with masks only)
    normal_weight: float = 0.05  # weight of the normal-consistency loss vs the monocular prior (off without priors)
    fg_ratio: float = 0.8  # fraction of each batch drawn from mask foreground pixels (when masks exist)
    pixel_jitter: bool = False  # training rays through a random point of their pixel (its box filter) instead of the centre
    edge_rays: int = 2  # rays per pixel side on training pixels at the anti-aliased mask edge (coverage strictly between 0 and 1), averaged, the coverage their mask target (their box filter, as the photograph integrates it); 1 = one ray through the centre
    diffuse_shortcut: bool = True  # add the first 3 feature channels to the colour logit (DVGO; fast colour; the fine stage's carried-over grid keeps its meaning)
    net_width: int = 128  # hidden width of the colour MLP(s)
    net_depth: int = 3  # hidden layers of the colour MLP(s)
    viewdir_freqs: int = 4  # positional-encoding frequencies of the view direction (unused when view_dependent is false)
    view_dependent: bool = True  # feed the view direction to the colour nets (off: one colour per point, sparse views)
    normal_input: bool = True  # feed the SDF normal to the colour nets (IDR/NeuS; off: shading baked into the colour grid)
    normal_grad: bool = True  # the photometric loss reaches the SDF through that normal too (IDR/NeuS's shading cue); off: the nets read it detached, and the SDF moves only by where the rays stop
    grad_smooth_sigma: float = 1.5  # Gaussian blur (voxels) of the SDF gradient (and of smooth_render): few rays a voxel, Adam random-walks it otherwise; 0 = off
    smooth_render: bool = False  # render the blurred grid (Voxurf's smoothed SDF: Adam moves a raw grid behind it)
    weight_threshold: float = 1e-4  # samples whose rendering weight is below this are skipped (no colour, no grad)
    band_factor: float = 12.0  # samples are marched only where |sdf| < band_factor / s + 1.8 voxels (empty-space skip)
    occupancy_every: int = 16  # iterations between refreshes of the near-surface occupancy grid
    log_every: int = 0  # iterations between log.csv rows (0 = auto: ~100 rows per run)
    checkpoint_every: int = 0  # iterations between checkpoints, to resume from (0 = auto: ~5 per run)
    render_test: bool = True  # render the scene's test views into renders/test/ at the end
    render_chunk: int = 4096  # rays per chunk when rendering full images
    render_supersample: int = 2  # rays per pixel side of the test renders, averaged (the pixel's box filter, as in anti-aliased ground truth)
    seed: int = 0  # random seed (ray batches, jitter, network init)
    point_weight: float = 0.0  # weight of |f(p)| at the anchor points (Geo-NeuS); > 0 runs the `anchor_points` stage
    free_space_weight: float = 0.0  # weight of relu(voxel - f) on the camera-to-anchor-point segments
    anchor_points: AnchorPoints = "sparse"  # anchor points: "sparse" (SfM, SparsePoints) or "stereo" (StereoPoints)
    anchor_batch: int = 8192  # anchor points and observations drawn per step


@dataclass
class CoarseSDFConfig(SDFTrainConfig):
    """CoarseSDF: a 96^3 SDF grid from a sphere, 10k iterations (Voxurf coarse stage)."""

    resolution: int = 96  # grid resolution: cube root of the number of voxels inside the bounding box
    hull_resolution: int = 0  # resolution of the visual-hull carving grid (masks) / frustum check (no masks); 0 = 2/3 of `resolution`, rounded up to a multiple of 8 (64 at 96^3, 48 at 64^3)
    mask_dilation: int = 2  # pixels by which masks are dilated before carving the visual hull
    bbox_padding: float = 0.05  # relative padding of the visual-hull bounding box
    init: SDFInit = "auto"  # initial SDF: sphere | visual_hull (signed distance to the VisualHull stage's hull) | auto (the hull where masks exist) | ground_truth (the scene's gt_mesh.ply: a diagnostic of what training does to the truth)
    init_radius: float = 0.75  # initial sphere radius as a fraction of the bbox's smallest half extent
    inv_s_start: Optional[float] = None  # NeuS s at iteration 0; None = by the start: 100 from the visual hull or the truth (near the surface: sharp at once), 5 from a sphere
    inv_s_end: float = 200.0  # s at the last iteration (linear schedule)

    @property
    def carving_resolution(self) -> int:
        """``hull_resolution``, or with 0 two thirds of the SDF grid's, rounded up to a multiple of 8."""
        return self.hull_resolution or 8 * math.ceil(2 * self.resolution / 3 / 8)


@dataclass
class FineSDFConfig(SDFTrainConfig):
    """FineSDF: 160^3 -> 256^3 grid initialised from a previous SDF, dual colour network (Voxurf fine stage)."""

    iterations: int = 20000  # training iterations
    resolution_start: int = 160  # grid resolution at iteration 0 (the initial SDF is resampled to it)
    resolution: int = 256  # final grid resolution after progressive upsampling
    upsample_at_frac: tuple[float, ...] = (0.75,)  # fractions of the run at which the grid is upsampled (geometric steps to `resolution`; 20k: 15000)
    inv_s_start: float = 200.0  # NeuS s at iteration 0
    inv_s_end: float = 1000.0  # NeuS s at the last iteration (linear schedule)
    lr_sdf: float = 4e-3  # Adam learning rate of the SDF grid (2x per_entry's 2e-3, as coarse)
    tv_sdf_weight: float = 0.05  # weight of the total-variation gradient on the SDF grid
    view_dependent: bool = False  # feed the view direction to the colour nets; off here: one colour per point, so what differs between the photos is left to the geometry, not to a view-dependent colour that does not carry over to new views (held-out +0.2-1.4 dB, Chamfer 0.96-1.00x, see the README); on in the coarse stage
    normal_grad: bool = False  # the photometric loss reaches the SDF through the colour nets' normal input; off here (read detached: calmer walls, see the README), on in the coarse stage
    net_width: Optional[int] = None  # hidden width of the colour MLPs; None = the previous stage's colour net's (its color.pt; 128 without one), so that carry_over keeps it
    net_depth: Optional[int] = None  # hidden layers of the colour MLPs; None = the previous stage's colour net's (3 without one)
    position_freqs: Optional[int] = None  # positional-encoding frequencies of the position for the first (geometry) colour net; None = one per octave of the final grid, floor(log2(resolution)) - 2 (4 at 96^3, 6 at 256^3)
    geo_rgb_weight: float = 1.0  # weight of the RGB loss on the first colour net's output (the second gets 1)
    extra_weight: float = 1.0  # loss weight of the rays of the extra (3DGS-rendered) views
    extra_rays: float = 0.5  # rays a step from the extra views, a multiple of batch_rays, drawn on top of the batch_rays from the training views (1 cycle / SDF-only at 10 views: 0.984x at 0.5, 0.991x at 1.0, 1.013x pooled; see the README)
    carry_over: bool = True  # start from the previous stage's feature grid and colour nets (where shapes match)
    continue_fine: bool = True  # from a fine SDF (cycle >= 2): keep its resolution and sharpness (no restart)
    mesh_fairing_tau: float = 4.0  # thin-plate fairing time (voxels^4 of the fine grid) of this stage's mesh, in place of mesh.fairing_tau (which the visual hull and the coarse mesh keep): twice the smoothing (a wavelength of 6 voxels to 0.02, 8 to 0.25, 12 to 0.75), see the README

    @property
    def geometry_freqs(self) -> int:
        """``position_freqs``, or with None one frequency per octave of the final grid: floor(log2(resolution)) - 2."""
        return self.position_freqs if self.position_freqs is not None else max(0, int(math.log2(self.resolution)) - 2)

    def mesh_config(self, mesh: MeshConfig) -> MeshConfig:
        """The marching-cubes settings of this stage's mesh: ``mesh`` with the fine stage's fairing time."""
        return replace(mesh, fairing_tau=self.mesh_fairing_tau)


@dataclass
class MeshConfig:
    """ExtractMesh: marching cubes on the SDF resampled to a grid of its own resolution."""

    resolution: int = 512  # marching-cubes resolution: cube root of the number of voxels in the SDF's bbox
    clean: bool = True  # keep only the largest connected component (by face count)
    smooth_sigma: float = 1.0  # Gaussian blur (voxels of the SDF's own grid) of the SDF before marching cubes: damps the voxel-scale bumps the per-voxel optimisation leaves (see the README); 0 = the raw grid's zero level; with fairing_tau > 0 the field the fairing's limits are measured from
    fairing_tau: float = 2.0  # thin-plate fairing of the SDF before marching cubes, the time (voxels^4) of v_t = -laplacian^2 v: keeps planes and spheres, damps a wavelength of 4 voxels to 3e-4, 6 to 0.14, 8 to 0.5 (the blur's 0.29 / 0.58 / 0.73), 12 to 0.87; 0 = off (the Gaussian blur alone); for the visual hull and coarse meshes (the fine meshes: FineSDFConfig.mesh_fairing_tau)
    fairing_margin: float = 1.5  # voxels: the fairing removes (adds) at most the part's (gap's) local half-thickness less this, so thin legs and handles are not cut through
    fairing_radius: int = 2  # voxels: a point's local half-thickness is the largest |SDF| of the blurred field within this many grid points of it, on its side of the surface
    chunk: int = 4194304  # points per chunk of the trilinear resampling
