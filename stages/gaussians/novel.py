"""Rendering trained Gaussians: a reusable ``render_gaussians`` and the RenderNovelViews stage, which writes the
renders of the expanded poses as a prepared scene of ``extra`` views (FineSDF reads it like any scene)."""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator, Optional, Union

import cv2
import numpy as np
import torch

from stages import logger
from stages.common import InputError, ProgressFn, no_progress, track, write_image
from stages.gaussians.confidence import confidence_map, enabled
from stages.gaussians.config import NovelViewsConfig
from stages.gaussians.model import GaussianModel
from stages.gaussians.ply import read_ply
from stages.gaussians.rasterize import RenderOutput, rasterize
from stages.meshfile import load_mesh, raycasting_scene
from stages.poses import read_cameras, write_cameras
from stages.scene.model import Scene, View


@dataclass
class NovelViewsResult:
    """Key figures of RenderNovelViews."""

    n_views: int  # rendered views
    mean_alpha: float  # mean rendered opacity over all pixels
    mean_mask_fraction: float  # mean fraction of pixels with alpha above the threshold
    mean_confidence: Optional[float]  # mean per-pixel confidence (None when no confidence term is on)
    thresholded_masks: int  # views whose masks are alpha > threshold although mask_coverage > 0 (see-through inside)
    wall_time_s: float  # seconds spent rendering


@dataclass
class RenderedView:
    """Numpy render of one view."""

    view: View
    rgb: np.ndarray  # [H, W, 3] float32 in [0, 1], composited over the background
    alpha: np.ndarray  # [H, W] float32 accumulated opacity
    depth: np.ndarray  # [H, W] float32 expected depth (z), 0 where alpha < 1e-3


def resolve_backend(name: str, device: torch.device) -> str:
    """Rasterizer backend for ``name``: ``auto`` = gsplat on CUDA when it is installed, else the PyTorch one."""
    if name != "auto":
        return name
    if device.type == "cuda":
        try:
            import gsplat  # noqa: F401

            return "gsplat"
        except ImportError:
            pass
    return "torch"


def view_camera(view: View, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """World-to-camera [4, 4] and intrinsics [3, 3] of ``view`` as float32 tensors on ``device``."""
    viewmat = torch.from_numpy(np.linalg.inv(view.c2w)).float().to(device)
    K = torch.from_numpy(np.asarray(view.K)).float().to(device)
    return viewmat, K


def render_view(
    model: GaussianModel,
    view: View,
    background: torch.Tensor,  # [3]
    sh_degree: Optional[int] = None,
    backend: str = "torch",
) -> RenderOutput:
    """Rasterize ``model`` (differentiably) into ``view``; ``sh_degree`` defaults to the model's maximum."""
    viewmat, K = view_camera(view, model.means.device)
    return rasterize(
        model.means,
        model.quats,
        model.scales,
        model.opacities,
        model.sh,
        model.max_sh_degree if sh_degree is None else sh_degree,
        viewmat,
        K,
        view.width,
        view.height,
        background=background,
        backend=backend,
    )


def load_gaussians(gaussians: Union[Path, GaussianModel], device: torch.device) -> GaussianModel:
    """A model from a PLY path (or the model itself), on ``device``."""
    model = read_ply(Path(gaussians)) if not isinstance(gaussians, GaussianModel) else gaussians
    return model.to(device)


@torch.no_grad()
def render_gaussians(
    gaussians: Union[Path, GaussianModel],
    views: list[View],
    background: np.ndarray,  # [3]
    device: Optional[torch.device] = None,
    backend: str = "torch",
) -> Iterator[RenderedView]:
    """Render Gaussians (a 3DGS PLY or a model) into each of ``views``, yielding numpy RGB, alpha and depth.

    Args:
        gaussians: path of a standard 3DGS PLY, or a :class:`GaussianModel`.
        views: cameras to render (only K, c2w, width, height are used).
        background: background colour in [0, 1].
        device: torch device (CPU when None).
        backend: rasterizer backend.
    """
    device = device or torch.device("cpu")
    model = load_gaussians(gaussians, device)
    bg = torch.as_tensor(np.asarray(background), dtype=torch.float32, device=device)
    for view in views:
        out = render_view(model, view, bg, backend=backend)
        alpha = out.alpha.clamp(0, 1)
        depth = torch.where(alpha > 1e-3, out.depth / alpha.clamp(min=1e-3), torch.zeros_like(alpha))
        yield RenderedView(
            view=view,
            rgb=out.rgb.clamp(0, 1).cpu().numpy(),
            alpha=alpha.cpu().numpy(),
            depth=depth.cpu().numpy(),
        )


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """Write [H, W, 3] float RGB in [0, 1] as an 8-bit PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    img = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
    write_image(path, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def write_gray(path: Path, values: np.ndarray) -> None:
    """Write [H, W] float values in [0, 1] as an 8-bit grey PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, (np.clip(values, 0, 1) * 255 + 0.5).astype(np.uint8))


def coverage(alpha: np.ndarray, margin: float, floor: float = 0.0) -> np.ndarray:
    """[H, W] the rendered alpha as object coverage: a = (alpha - ``floor``) / (1 - ``floor``) clipped to [0, 1],
    then 0 below ``margin``, 1 above ``1 - margin``, a between."""
    a = np.clip((alpha - floor) / (1.0 - floor), 0.0, 1.0)
    return np.where(a < margin, 0.0, np.where(a > 1 - margin, 1.0, a)).astype(np.float32)


def interior_translucency(alpha: np.ndarray, threshold: float, margin: float, depth_px: float = 2.5) -> float:
    """Share of the pixels of ``alpha > threshold`` more than ``depth_px`` inside its outline whose alpha is below
    ``1 - margin`` (0 when there are none): how see-through the render is where it should be solid."""
    mask = (alpha > threshold).astype(np.uint8)
    deep = cv2.distanceTransform(mask, cv2.DIST_L2, 3) > depth_px
    return float((alpha[deep] < 1 - margin).mean()) if deep.any() else 0.0


def run_render_novel_views(
    gaussians: Path,
    cameras: Path,
    scene_dir: Path,
    cfg: NovelViewsConfig,
    out_dir: Path,
    progress: ProgressFn = no_progress,
    device: Optional[torch.device] = None,
    mesh: Optional[Path] = None,
) -> NovelViewsResult:
    """Render every camera of ``cameras`` and write the renders as a prepared scene of ``extra`` views.

    Writes ``images/<name>.png``, ``alpha/<name>.png``, ``masks/<name>.png`` (alpha > threshold, or the alpha above
    ``alpha_floor`` as coverage with ``mask_coverage`` where the render is solid inside, ``max_translucent``; if
    enabled),
    ``confidence/<name>.png`` (when a ``cfg.confidence_*`` term is on; ``cfg.confidence_depth`` compares with
    ``mesh``, the mesh the cycle started from), ``cameras.json`` and ``scene.json`` (bbox, to_world and background
    copied from the source scene).
    """
    t0 = time.time()
    out_dir = Path(out_dir)
    source = Scene.load(Path(scene_dir))
    views = read_cameras(Path(cameras))
    if not views:
        raise InputError(cameras, "no cameras to render")
    device = device or torch.device("cpu")
    backend = resolve_backend(cfg.backend, device)
    if cfg.confidence_depth > 0 and mesh is None:
        raise InputError(cameras, "novel_views.confidence_depth > 0 needs the cycle's mesh")
    rc = raycasting_scene(load_mesh(mesh)) if cfg.confidence_depth > 0 else None
    train_images = [v.load_rgb() for v in source.train_views] if cfg.confidence_photo > 0 else None
    centre = source.bbox.mean(0)
    renders = render_gaussians(gaussians, views, source.background_rgb, device=device, backend=backend)
    out_views, alphas, fractions, confidences, n_hard = [], [], [], [], 0
    for r in track(renders, total=len(views), desc="render novel views", progress=progress):
        name = r.view.name
        write_rgb(out_dir / "images" / f"{name}.png", r.rgb)
        write_gray(out_dir / "alpha" / f"{name}.png", r.alpha)
        mask_path = None
        mask = r.alpha > cfg.alpha_threshold
        if cfg.write_masks:
            mask_path = out_dir / "masks" / f"{name}.png"
            see_through = cfg.mask_coverage > 0 and (
                interior_translucency(r.alpha, cfg.alpha_threshold, cfg.mask_coverage) > cfg.max_translucent)
            n_hard += see_through
            soft = cfg.mask_coverage > 0 and not see_through
            write_gray(mask_path,
                       coverage(r.alpha, cfg.mask_coverage, cfg.alpha_floor) if soft else mask.astype(np.float32))
        conf_path = None
        if enabled(cfg):
            conf = confidence_map(r.view, r.rgb, r.alpha, r.depth, cfg, source.train_views, centre, rc, train_images)
            conf_path = out_dir / "confidence" / f"{name}.png"
            write_gray(conf_path, conf)
            confidences.append(float(conf.mean()))
        alphas.append(float(r.alpha.mean()))
        fractions.append(float(mask.mean()))
        out_views.append(replace(r.view, image=out_dir / "images" / f"{name}.png", mask=mask_path,
                                 confidence=conf_path, split="extra"))  # fmt: skip
    write_cameras(out_dir / "cameras.json", out_views)
    Scene(
        name=source.name,
        root=out_dir,
        views=out_views,
        bbox=source.bbox,
        to_world=source.to_world,
        background=source.background,
        source=str(Path(gaussians)),
        format="novel_views",
    ).save(out_dir)
    if n_hard:
        logger.info("%d of %d renders are see-through inside (over %.0f%% of their interior below alpha %.2f): their "
                    "masks are alpha > %.2f, not the alpha as coverage", n_hard, len(out_views),
                    100 * cfg.max_translucent, 1 - cfg.mask_coverage, cfg.alpha_threshold)  # fmt: skip
    logger.info("rendered %d novel views, mean alpha %.3f%s", len(out_views), np.mean(alphas),
                f", mean confidence {np.mean(confidences):.3f}" if confidences else "")
    return NovelViewsResult(
        n_views=len(out_views),
        mean_alpha=float(np.mean(alphas)),
        mean_mask_fraction=float(np.mean(fractions)),
        mean_confidence=float(np.mean(confidences)) if confidences else None,
        thresholded_masks=n_hard,
        wall_time_s=round(time.time() - t0, 2),
    )
