"""Evaluate: metrics of a mesh (vs the scene's ground-truth mesh) and of renders (vs the held-out views).

Writes ``metrics.json``::

    {"scene": ..., "units": "world",
     "mesh": {"accuracy", "completeness", "chamfer", "chamfer_sum", "normal_consistency", "gt_diagonal",
              "roughness", "roughness_share", "observed_share", "completeness_observed", "chamfer_observed",
              "fscore": [{"threshold", "relative", "precision", "recall", "f1"}, ...]} | null,
     "images": {"mean": {"psnr", "psnr_f", "ssim", "lpips"}, "views": {<name>: {...}, ...}, "missing": [...]} | null}

Mesh distances are in the source world units (``scene.to_world``: DTU millimetres, MobileBrick metres). The
``*_observed`` figures (with ``evaluate.observed_views`` > 0) count only the ground truth the training views see
(``stages.evaluate.observed``).
"""
from __future__ import annotations

import functools
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from stages import logger
from stages.common import InputError, ProgressFn, no_progress, track
from stages.evaluate.config import EvaluateConfig
from stages.evaluate.image_metrics import image_metrics, load_render, lpips_metric
from stages.evaluate.mesh_metrics import mesh_metrics
from stages.evaluate.observed import observed_mask
from stages.meshfile import load_mesh
from stages.scene.model import Scene


@dataclass
class EvaluateResult:
    """Key figures of an evaluation (None where that part was not evaluated)."""

    chamfer: Optional[float] = None  # DTU-style Chamfer: mean of accuracy and completeness (world units)
    chamfer_sum: Optional[float] = None  # MobileBrick-style Chamfer: accuracy + completeness (world units)
    accuracy: Optional[float] = None  # mean distance predicted -> GT surface
    completeness: Optional[float] = None  # mean distance GT -> predicted surface
    normal_consistency: Optional[float] = None  # mean |n_pred . n_gt| of nearest neighbours
    roughness: Optional[float] = None  # RMS of the bumps on the truth's smooth parts (mesh_metrics.roughness)
    chamfer_observed: Optional[float] = None  # Chamfer with the completeness of the observed truth only
    thresholds: list[float] = field(default_factory=list)  # F-score thresholds (world units)
    f1: list[float] = field(default_factory=list)  # F-score at each threshold
    psnr: Optional[float] = None  # mean over held-out views (dB)
    psnr_f: Optional[float] = None  # mean foreground PSNR over the views with a mask (dB)
    ssim: Optional[float] = None  # mean SSIM over held-out views
    lpips: Optional[float] = None  # mean LPIPS (only when the lpips package is available)
    n_views: int = 0  # held-out views evaluated


def evaluate_mesh(scene: Scene, mesh_path: Path, cfg: EvaluateConfig) -> Optional[dict]:
    """Mesh metrics in world units, or None (with a warning) when the scene has no ground-truth mesh."""
    if scene.gt_mesh is None:
        logger.warning("scene %s has no ground-truth mesh: mesh metrics skipped", scene.name)
        return None
    pred, gt = load_mesh(mesh_path), load_mesh(scene.gt_mesh)
    crop = None
    if cfg.crop:
        pad = cfg.crop_padding * (scene.bbox[1] - scene.bbox[0])
        crop = np.stack([scene.bbox[0] - pad, scene.bbox[1] + pad])
    observed = None  # GT samples [M, 3], tolerance -> [M] bool
    if cfg.observed_views > 0 and scene.train_views:
        observed = functools.partial(observed_mask, gt, scene.train_views, cfg.observed_views)
    out = mesh_metrics(
        pred, gt, cfg.n_samples, cfg.thresholds_rel, cfg.thresholds_abs,
        transform=scene.to_world, crop_bounds=crop, max_dist=cfg.max_dist, seed=cfg.seed,
        roughness_radius_rel=cfg.roughness_radius_rel, roughness_points=cfg.roughness_points, gt_observed=observed,
    )
    if out is None:
        raise InputError(mesh_path, "no surface inside the object bounds")
    return out


def evaluate_images(
    scene: Scene, renders_dir: Path, cfg: EvaluateConfig, device: torch.device, progress: ProgressFn
) -> dict:
    """Per-view and mean image metrics of ``renders_dir/<view.name>.png`` against the scene's test views."""
    views = scene.test_views
    present = [v for v in views if (Path(renders_dir) / f"{v.name}.png").is_file()]
    missing = sorted({v.name for v in views} - {v.name for v in present})
    if not present:
        raise InputError(renders_dir, f"no render matches a held-out view of {scene.name} ({len(views)} test views)")
    if missing:
        logger.warning("%d of %d held-out views have no render in %s: %s", len(missing), len(views), renders_dir,
                       ", ".join(missing[:10]))
    lpips_fn = lpips_metric(cfg.lpips_net, device) if cfg.lpips else None
    per_view = {}
    for view in track(present, len(present), "evaluate views", lambda f, msg: progress(0.5 + 0.5 * f, msg)):
        pred = load_render(Path(renders_dir) / f"{view.name}.png", view.height, view.width)
        per_view[view.name] = image_metrics(pred, view.load_rgb(), view.load_mask(), lpips_fn)

    def mean(key: str) -> Optional[float]:
        values = [m[key] for m in per_view.values() if m[key] is not None]
        return float(np.mean(values)) if values else None

    return {"mean": {k: mean(k) for k in ("psnr", "psnr_f", "ssim", "lpips")}, "views": per_view, "missing": missing}


def run_evaluate(
    scene_dir: Path,
    cfg: EvaluateConfig,
    out_dir: Path,
    mesh: Optional[Path] = None,
    renders_dir: Optional[Path] = None,
    progress: ProgressFn = no_progress,
    device: Optional[torch.device] = None,
    allow_empty: bool = False,
) -> EvaluateResult:
    """Evaluate a mesh and/or held-out renders of a prepared scene; writes ``out_dir/metrics.json``.

    Args:
        scene_dir: prepared scene folder (ground-truth mesh, held-out views, ``to_world``).
        cfg: evaluation settings.
        out_dir: existing, empty output folder.
        mesh: predicted mesh in normalised coordinates (None: no mesh metrics).
        renders_dir: folder of ``<view name>.png`` renders of the test views (None: no image metrics).
        progress: progress callback.
        device: where LPIPS runs (CPU when None).
        allow_empty: write a ``metrics.json`` without numbers (and its reason) instead of raising when there is
            nothing to evaluate (a reference row such as the visual hull of a scene without masks or ground truth).

    Returns:
        the key figures (means) of ``metrics.json``.
    """
    if mesh is None and renders_dir is None and not allow_empty:
        raise InputError(scene_dir, "nothing to evaluate: give a mesh and/or a renders folder")
    scene = Scene.load(scene_dir)
    progress(0.0, "mesh metrics")
    mesh_part = evaluate_mesh(scene, Path(mesh), cfg) if mesh is not None else None
    progress(0.5, "image metrics")
    images_part = None
    if renders_dir is not None:
        images_part = evaluate_images(scene, Path(renders_dir), cfg, device or torch.device("cpu"), progress)
    metrics = {"scene": scene.name, "units": "world", "scale": scene.scale, "mesh": mesh_part, "images": images_part}
    if mesh_part is None and images_part is None:
        reason = "no mesh and no renders" if mesh is None and renders_dir is None else "no ground-truth mesh and no renders"
        if not allow_empty:
            raise InputError(Path(scene_dir) / "scene.json", f"{reason}: nothing was evaluated")
        metrics["skipped"] = reason
    (Path(out_dir) / "metrics.json").write_text(json.dumps(metrics, indent=1))
    progress(1.0, "metrics written")

    result = EvaluateResult()
    if mesh_part is not None:
        for key in ("chamfer", "chamfer_sum", "accuracy", "completeness", "normal_consistency", "roughness"):
            setattr(result, key, mesh_part[key])
        result.chamfer_observed = mesh_part.get("chamfer_observed")
        result.thresholds = [e["threshold"] for e in mesh_part["fscore"]]
        result.f1 = [e["f1"] for e in mesh_part["fscore"]]
    if images_part is not None:
        for key, value in images_part["mean"].items():
            setattr(result, key, value)
        result.n_views = len(images_part["views"])
    logger.info("Evaluate %s: %s", scene.name, {k: v for k, v in asdict(result).items() if v not in (None, [])})
    return result
