"""FineSDF: a higher-resolution SDF grid initialised from a previous one, progressive upsampling, Voxurf's dual
colour network, trained on the training views plus the extra (3DGS-rendered) views of the cycle."""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from stages import logger
from stages.common import InputError, ProgressFn, no_progress, steps_of
from stages.scene.model import Scene, View
from stages.sdf.anchor import anchor_for
from stages.sdf.coarse import load_train_scene
from stages.sdf.color import ColorModel
from stages.sdf.config import FineSDFConfig, MeshConfig, SDFTrainConfig
from stages.sdf.grid import GridGeometry, resample
from stages.sdf.io import SDFVolume, read_sdf_h5
from stages.sdf.mesh import MeshResult, run_extract_mesh
from stages.sdf.model import SDFModel
from stages.sdf.rays import ExtraRays, PixelPool, RaySource
from stages.sdf.train import Trainer


@dataclass
class FineSDFResult:
    """Key figures of a FineSDF run."""

    iterations: int  # iterations trained
    grid_shape: list[int]  # final SDF grid points per axis
    voxel_size: float  # final grid spacing
    n_train_views: int  # original training views
    n_extra_views: int  # extra views from the novel-view scene folders
    final_loss: float  # total loss, mean of the last log window
    final_psnr: float  # training-batch PSNR, mean of the last log window
    test_psnr: Optional[float]  # mean PSNR of the SDF renders of the test views
    inv_s: float  # final NeuS sharpness
    samples_per_ray: float  # mean number of evaluated samples per ray
    rays_per_second: float  # training throughput
    train_seconds: float  # training wall time
    mesh: dict  # MeshResult of the extracted mesh


def load_extra_views(dirs: Sequence[Path]) -> list[View]:
    """The ``extra`` views of each prepared scene folder written by the novel-view stage."""
    views: list[View] = []
    for d in dirs:
        extra = Scene.load(d).split("extra")
        if not extra:
            raise InputError(Path(d) / "scene.json", "no views with split 'extra'")
        views += extra
    return views


def training_pool(
    train: Sequence[View], extra: Sequence[View], cfg: FineSDFConfig, device: torch.device
) -> RaySource:
    """The pixels a fine-stage trainer draws from: the training views, plus the extra views (loss weight
    ``cfg.extra_weight``) with ``cfg.extra_rays`` x ``batch_rays`` rays of their own a step."""
    pool = PixelPool(train, [1.0] * len(train), device, cfg.edge_rays)
    if not extra:
        return pool
    extra_rays = max(1, round(cfg.extra_rays * cfg.batch_rays))
    return ExtraRays(pool, PixelPool(extra, [cfg.extra_weight] * len(extra), device, cfg.edge_rays), extra_rays)


def resolution_schedule(cfg: FineSDFConfig) -> dict[int, int]:
    """Iteration -> grid resolution of each progressive upsampling (geometric steps from start to final)."""
    steps = sorted(steps_of(f, cfg.iterations) for f in cfg.upsample_at_frac)
    ratio = cfg.resolution / cfg.resolution_start
    return {it: int(round(cfg.resolution_start * ratio ** ((i + 1) / len(steps)))) for i, it in enumerate(steps)}


def continued_config(cfg: FineSDFConfig, init: SDFVolume) -> FineSDFConfig:
    """The settings of a fine SDF that starts from a fine (or joint NeuSG) SDF, cycle k >= 2, with ``cfg.continue_fine``.

    It continues at the previous grid's resolution (no resampling down to ``resolution_start``, no upsampling) and
    sharpness (s from max(inv_s_start, the previous final s) to max(inv_s_end, that)), so that cycle k builds on what
    cycle k-1 learned instead of blurring it; everything else is unchanged.
    """
    if not cfg.continue_fine or init.stage not in ("fine", "neusg"):
        return cfg
    inv_s = max(cfg.inv_s_start, init.inv_s)
    return replace(cfg, resolution_start=cfg.resolution, upsample_at_frac=(), inv_s_start=inv_s,
                   inv_s_end=max(cfg.inv_s_end, inv_s))  # fmt: skip


def color_net_shape(cfg: FineSDFConfig, color_pt: Path) -> tuple[int, int]:
    """(width, depth) of the fine colour MLPs: the configured ones, or where None the previous stage's colour net's
    (``color_pt``), or without one the shared default of both SDF stages."""
    saved = torch.load(color_pt, map_location="cpu", weights_only=True)["hparams"] if Path(color_pt).exists() else {}
    width = cfg.net_width if cfg.net_width is not None else saved.get("width", SDFTrainConfig.net_width)
    depth = cfg.net_depth if cfg.net_depth is not None else saved.get("depth", SDFTrainConfig.net_depth)
    return int(width), int(depth)


def carry_over_color(color: ColorModel, color_pt: Path) -> int:
    """Copy the weights of a previous stage's ``color.pt`` into ``color`` where names and shapes match.

    The coarse ``feature`` net and the fine ``feature_net`` share their inputs, so the fine stage starts from the
    coarse colours instead of grey. Returns the number of tensors copied (0 when the file is missing).
    """
    if not Path(color_pt).exists():
        return 0
    saved = torch.load(color_pt, map_location="cpu", weights_only=True)["state_dict"]
    own = color.state_dict()
    match = {k: v for k, v in saved.items() if k in own and own[k].shape == v.shape}
    color.load_state_dict({**own, **match})
    return len(match)


def initial_model(init_sdf: Path, cfg: FineSDFConfig, device: torch.device) -> SDFModel:
    """The initial SDF resampled to ``resolution_start`` over the same bbox.

    With ``cfg.carry_over``, the feature grid (same channel count) is resampled too and the colour networks start
    from the ``color.pt`` next to ``init_sdf`` where shapes match; otherwise features and networks start fresh.
    """
    vol = read_sdf_h5(init_sdf)
    start = cfg.resolution_start if cfg.upsample_at_frac else cfg.resolution
    geom = GridGeometry.from_bbox(vol.geom.bbox, start)
    if geom.shape == vol.geom.shape:  # the same grid (a continued fine SDF): taken as it is, not resampled
        geom = vol.geom

    def move(grid: np.ndarray) -> torch.Tensor:  # [X, Y, Z(, D)] on vol.geom -> [V, D] on geom
        t = torch.from_numpy(grid).to(device)
        return (t if geom is vol.geom else resample(t, vol.geom, geom)).reshape(geom.n_points, -1)

    sdf = move(vol.sdf)
    hull = move(vol.hull.astype(np.float32))[:, 0] > 0
    torch.manual_seed(cfg.seed)
    width, depth = color_net_shape(cfg, Path(init_sdf).with_name("color.pt"))
    color = ColorModel(
        "dual", cfg.feature_channels, width, depth, cfg.viewdir_freqs, cfg.geometry_freqs,
        diffuse=cfg.diffuse_shortcut, view_dependent=cfg.view_dependent, normal_input=cfg.normal_input,
        normal_grad=cfg.normal_grad,
    ).to(device)  # fmt: skip
    features = torch.zeros(geom.n_points, cfg.feature_channels, device=device)
    if cfg.carry_over:
        same = vol.features is not None and vol.features.shape[-1] == cfg.feature_channels
        if same:
            features = move(vol.features)
        n = carry_over_color(color, Path(init_sdf).with_name("color.pt"))
        logger.info("fine SDF: features %s, %d colour-net tensors carried over", "resampled" if same else "fresh", n)
    return SDFModel(
        geom=geom,
        sdf=sdf.contiguous(),
        features=features.contiguous(),
        hull=hull,
        color=color,
        inv_s=cfg.inv_s_start,
    )


def run_fine_sdf(
    scene_dir: Path,
    init_sdf: Path,
    cfg: FineSDFConfig,
    mesh_cfg: MeshConfig,
    out_dir: Path,
    extra_scene_dirs: Sequence[Path] = (),
    progress: ProgressFn = no_progress,
    device: Optional[torch.device] = None,
    anchor_points: Optional[Path] = None,
) -> FineSDFResult:
    """Refine an SDF on the training views plus extra views, then extract its mesh.

    Args:
        scene_dir: prepared scene folder (training and test views).
        init_sdf: ``sdf.h5`` of a CoarseSDF (or a previous FineSDF) run.
        cfg: fine settings.
        mesh_cfg: marching-cubes settings of the final mesh (with ``cfg.mesh_fairing_tau``).
        out_dir: existing folder; receives ``sdf.h5``, ``color.pt``, ``log.csv``, ``mesh_raw.ply``, ``mesh.ply``,
            ``renders/test/<view>.png`` (and ``checkpoint.pt`` while training, for resuming).
        extra_scene_dirs: prepared scenes whose ``extra`` views (images + optional masks) are trained on with
            loss weight ``cfg.extra_weight``.
        progress: progress callback.
        device: torch device (default CPU).
        anchor_points: ``points3D.ply`` of SparsePoints or StereoPoints (needed when ``cfg.point_weight`` or
            ``cfg.free_space_weight`` is > 0): the coarse stage's anchor, kept through the fine stage.
    """
    device = device or torch.device("cpu")
    out_dir = Path(out_dir)
    scene = load_train_scene(scene_dir)
    extra = load_extra_views(extra_scene_dirs)
    cfg = continued_config(cfg, read_sdf_h5(init_sdf))
    model = initial_model(init_sdf, cfg, device)
    pool = training_pool(scene.train_views, extra, cfg, device)
    anchor = anchor_for(cfg, anchor_points, model, device, "fine_sdf")
    trainer = Trainer(model, pool, cfg, scene.background_rgb, geo_rgb_weight=cfg.geo_rgb_weight, sdf_gradient=anchor)
    bbox = model.geom.bbox
    schedule = resolution_schedule(cfg)

    def upsample(it: int) -> None:
        if it in schedule:
            trainer.regrid(GridGeometry.from_bbox(bbox, schedule[it]))

    trainer.run(out_dir, lambda f, m: progress(0.95 * f, m), "fine SDF", before_step=upsample)
    test_psnr = trainer.write_outputs(out_dir, "fine", scene.test_views)
    mesh_progress: ProgressFn = lambda f, m: progress(0.95 + 0.05 * f, m)
    mesh: MeshResult = run_extract_mesh(out_dir / "sdf.h5", cfg.mesh_config(mesh_cfg), out_dir, mesh_progress)
    last = trainer.rows[-1]
    return FineSDFResult(
        iterations=trainer.iteration,
        grid_shape=list(model.geom.shape),
        voxel_size=model.geom.voxel_size,
        n_train_views=len(scene.train_views),
        n_extra_views=len(extra),
        final_loss=last["loss"],
        final_psnr=last["psnr"],
        test_psnr=test_psnr,
        inv_s=model.inv_s,
        samples_per_ray=trainer.samples_per_ray,
        rays_per_second=trainer.rays_per_second,
        train_seconds=trainer.elapsed,
        mesh=asdict(mesh),
    )
