"""CoarseSDF: a dense SDF grid (Voxurf coarse stage) trained from a sphere on the training views."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional, get_args

import numpy as np
import torch

from stages import logger
from stages.common import InputError, ProgressFn, no_progress
from stages.scene.model import Scene
from stages.sdf.anchor import anchor_for
from stages.sdf.bbox import visual_hull
from stages.sdf.color import ColorModel
from stages.sdf.config import CoarseSDFConfig, SDFInit
from stages.sdf.grid import GridGeometry, resample, sphere_sdf
from stages.sdf.io import read_sdf_h5
from stages.sdf.model import SDFModel
from stages.sdf.rays import PixelPool
from stages.sdf.train import Trainer

# coarse_sdf.inv_s_start = None: NeuS's s at iteration 0 by the start (bench/quality.py: from the hull, 100 -> 200
# gives cow 0.70x the hull's Chamfer against 0.82x for 50 -> 120; a sphere needs NeuS's soft start)
NEAR_INV_S = 100.0  # from the visual hull or the ground truth: already near the surface
SPHERE_INV_S = 5.0  # from a sphere: the density must see through it at first


@dataclass
class CoarseSDFResult:
    """Key figures of a CoarseSDF run (go into the manifest)."""

    iterations: int  # iterations trained
    grid_shape: list[int]  # SDF grid points per axis
    voxel_size: float  # grid spacing (normalised units)
    bbox: list[list[float]]  # [2, 3] grid bounds
    hull_from_masks: bool  # bbox / occupancy carved from masks (else from camera frustums)
    n_train_views: int  # views trained on
    final_loss: float  # total loss, mean of the last log window
    final_psnr: float  # training-batch PSNR, mean of the last log window
    test_psnr: Optional[float]  # mean PSNR of the SDF renders of the test views (None without test views)
    inv_s: float  # final NeuS sharpness
    samples_per_ray: float  # mean number of evaluated samples per ray
    rays_per_second: float  # training throughput
    train_seconds: float  # training wall time


def load_train_scene(scene_dir: Path) -> Scene:
    """Load a prepared scene and check it has training views."""
    scene = Scene.load(scene_dir)
    if not scene.train_views:
        raise InputError(Path(scene_dir) / "scene.json", "no training views")
    return scene


def mesh_sdf(path: Path, geom: GridGeometry, device: torch.device) -> torch.Tensor:
    """[X, Y, Z] signed distance (negative inside) of the grid points to a closed mesh (open3d, ray-parity sign)."""
    import open3d as o3d

    from stages.meshfile import load_mesh, raycasting_scene

    points = geom.points().numpy().reshape(-1, 3)
    sdf = raycasting_scene(load_mesh(path)).compute_signed_distance(o3d.core.Tensor(points)).numpy()
    return torch.from_numpy(sdf).to(device).view(*geom.shape)


def with_start_sharpness(cfg: CoarseSDFConfig, init_sdf: Optional[Path]) -> CoarseSDFConfig:
    """``cfg`` with ``inv_s_start = None`` resolved by the start: sharp near the surface, soft from a sphere."""
    if cfg.inv_s_start is not None:
        return cfg
    sphere = cfg.init == "sphere" or (cfg.init == "auto" and (init_sdf is None or not Path(init_sdf).exists()))
    return replace(cfg, inv_s_start=SPHERE_INV_S if sphere else NEAR_INV_S)


def initial_model(
    scene: Scene, cfg: CoarseSDFConfig, device: torch.device, init_sdf: Optional[Path] = None
) -> tuple[SDFModel, bool]:
    """Sphere SDF (or the resampled ``init_sdf``) inside the visual-hull bbox; points outside the hull are held
    positive and never sampled.

    Returns the model and whether the hull was carved from masks.
    """
    cfg = with_start_sharpness(cfg, init_sdf)
    hull = visual_hull(
        scene.train_views, scene.bbox, cfg.carving_resolution, cfg.bbox_padding, cfg.mask_dilation, scene.root / "scene.json"
    )
    geom = GridGeometry.from_bbox(hull.bbox, cfg.resolution)
    inside = hull.on_grid(geom, device)  # [V]
    centre = hull.bbox.mean(0)
    radius = cfg.init_radius * float(np.min(hull.bbox[1] - hull.bbox[0])) / 2
    if cfg.init not in get_args(SDFInit):
        raise ValueError(f"coarse_sdf.init must be one of {get_args(SDFInit)}, not {cfg.init!r}")
    if cfg.init == "visual_hull" and init_sdf is None:
        raise ValueError("coarse_sdf.init=visual_hull needs the VisualHull stage's sdf.h5 (init_sdf)")
    use_hull = cfg.init != "sphere" and init_sdf is not None and Path(init_sdf).exists()
    if cfg.init == "visual_hull" and not use_hull:
        raise InputError(scene.root / "scene.json", "coarse_sdf.init=visual_hull needs masks, and no training "
                         "view has one (use coarse_sdf.init=sphere or auto)")  # fmt: skip
    if cfg.init == "ground_truth":
        if scene.gt_mesh is None:
            raise InputError(scene.root / "scene.json", "coarse_sdf.init=ground_truth needs the scene's gt_mesh.ply")
        sdf = mesh_sdf(scene.gt_mesh, geom, device).view(-1)
    elif use_hull:
        vol = read_sdf_h5(init_sdf)  # type: ignore[arg-type]
        sdf = resample(torch.from_numpy(vol.sdf).to(device), vol.geom, geom).view(-1)
    else:
        sdf = sphere_sdf(geom, centre, radius, device).view(-1)
    sdf = torch.where(inside, sdf, sdf.clamp(min=geom.voxel_size))
    torch.manual_seed(cfg.seed)
    color = ColorModel(
        "feature", cfg.feature_channels, cfg.net_width, cfg.net_depth, cfg.viewdir_freqs,
        diffuse=cfg.diffuse_shortcut, view_dependent=cfg.view_dependent, normal_input=cfg.normal_input,
        normal_grad=cfg.normal_grad,
    ).to(device)
    start = "the ground-truth mesh" if cfg.init == "ground_truth" else "the visual hull" if use_hull else "a sphere"
    logger.info("coarse SDF grid %s, voxel %.4f, hull from %s, initialised from %s", geom.shape, geom.voxel_size,
                "masks" if hull.from_masks else "frustums", start)  # fmt: skip
    return SDFModel(
        geom=geom,
        sdf=sdf[:, None].contiguous(),
        features=torch.zeros(geom.n_points, cfg.feature_channels, device=device),
        hull=inside,
        color=color,
        inv_s=cfg.inv_s_start,
    ), hull.from_masks


def run_coarse_sdf(
    scene_dir: Path,
    cfg: CoarseSDFConfig,
    out_dir: Path,
    progress: ProgressFn = no_progress,
    device: Optional[torch.device] = None,
    anchor_points: Optional[Path] = None,
    init_sdf: Optional[Path] = None,
) -> CoarseSDFResult:
    """Train a coarse SDF grid on the training views of a prepared scene.

    Args:
        scene_dir: prepared scene folder (``scene.json``); masks and normal priors are used when present.
        cfg: coarse settings.
        out_dir: existing folder; receives ``sdf.h5``, ``color.pt``, ``log.csv``, ``renders/test/<view>.png``
            (and ``checkpoint.pt`` while training: a second call on the same folder resumes from it).
        progress: progress callback.
        device: torch device (default CPU).
        anchor_points: ``points3D.ply`` of SparsePoints or StereoPoints, the anchor's points, with its
            ``observations.npz`` beside it (needed when ``cfg.point_weight`` or ``cfg.free_space_weight`` is > 0).
        init_sdf: ``sdf.h5`` of the VisualHull stage (needed for ``cfg.init == "visual_hull"``; with ``auto`` the
            sphere stands in when it is None or absent, as for a scene without masks).

    Returns:
        The run's key figures.
    """
    device = device or torch.device("cpu")
    out_dir = Path(out_dir)
    scene = load_train_scene(scene_dir)
    cfg = with_start_sharpness(cfg, init_sdf)
    model, from_masks = initial_model(scene, cfg, device, init_sdf)
    pool = PixelPool(scene.train_views, [1.0] * len(scene.train_views), device, cfg.edge_rays)
    anchor = anchor_for(cfg, anchor_points, model, device, "coarse_sdf")
    trainer = Trainer(model, pool, cfg, scene.background_rgb, sdf_gradient=anchor)
    trainer.run(out_dir, progress, "coarse SDF")
    test_psnr = trainer.write_outputs(out_dir, "coarse", scene.test_views)
    last = trainer.rows[-1]
    return CoarseSDFResult(
        iterations=trainer.iteration,
        grid_shape=list(model.geom.shape),
        voxel_size=model.geom.voxel_size,
        bbox=model.geom.bbox.tolist(),
        hull_from_masks=from_masks,
        n_train_views=len(scene.train_views),
        final_loss=last["loss"],
        final_psnr=last["psnr"],
        test_psnr=test_psnr,
        inv_s=model.inv_s,
        samples_per_ray=trainer.samples_per_ray,
        rays_per_second=trainer.rays_per_second,
        train_seconds=trainer.elapsed,
    )
