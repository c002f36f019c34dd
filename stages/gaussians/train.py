"""TrainGaussians: the standard 3DGS optimisation (graphdeco 3DGS) as a reusable, resumable trainer.

``GaussianTrainer.step()`` does one iteration (one random training view, L1 + D-SSIM, optional extra regulariser,
Adam with per-parameter learning rates, densification schedule), so joint methods (NeuSG) can interleave it with their
own steps and add losses through ``regularizer(model, step) -> scalar``.
"""
from __future__ import annotations

import csv
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from stages import logger
from stages.common import (
    CHECKPOINTS_PER_RUN, LOG_ROWS_PER_RUN, InputError, ProgressFn, every_or_auto, no_progress, read_checkpoint, track,
)
from stages.gaussians.config import GaussiansConfig
from stages.gaussians.densify import Densifier
from stages.gaussians.model import GaussianModel, flatness_loss
from stages.gaussians.novel import render_gaussians, render_view, resolve_backend, write_rgb
from stages.gaussians.ply import write_ply
from stages.scene.model import Scene, View
from stages.sparse import load_points

# Extra loss on the Gaussians: (model, 1-based step) -> scalar tensor added to the photometric loss.
Regularizer = Callable[[GaussianModel, int], Tensor]

LOG_FIELDS = ("step", "loss", "l1", "ssim", "psnr", "reg", "n_gaussians", "sh_degree", "position_lr", "elapsed_s")


@dataclass
class GaussiansResult:
    """Key figures of TrainGaussians."""

    n_gaussians: int  # Gaussians in gaussians.ply
    iterations: int  # optimisation steps done
    train_psnr: float  # mean PSNR (dB) over the training views
    train_ssim: float  # mean SSIM over the training views
    test_psnr: Optional[float]  # mean PSNR (dB) over the held-out views (None without test views)
    test_ssim: Optional[float]  # mean SSIM over the held-out views
    n_train_views: int  # training views
    n_test_views: int  # held-out views
    n_init_points: int  # points the model was initialised from
    wall_time_s: float  # seconds of this call (excludes earlier, resumed-from runs)


# -- image metrics -------------------------------------------------------------------------------------------------
def _gaussian_window(size: int, sigma: float, device: torch.device) -> Tensor:
    x = torch.arange(size, dtype=torch.float32, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]  # [1, 1, size, size]


def ssim(img: Tensor, ref: Tensor, window_size: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM of two [H, W, C] images in [0, 1] (Gaussian window, zero padding as in graphdeco)."""
    c = img.shape[-1]
    x, y = img.permute(2, 0, 1)[None], ref.permute(2, 0, 1)[None]  # [1, C, H, W]
    w = _gaussian_window(window_size, sigma, img.device).expand(c, 1, -1, -1)
    pad = window_size // 2
    stats = F.conv2d(torch.cat([x, y, x * x, y * y, x * y], dim=1), w.repeat(5, 1, 1, 1), padding=pad, groups=5 * c)
    mu_x, mu_y, xx, yy, xy = stats.split(c, dim=1)
    var_x, var_y, cov = xx - mu_x**2, yy - mu_y**2, xy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return s.mean()


def psnr(img: Tensor, ref: Tensor) -> float:
    """PSNR in dB of images in [0, 1]."""
    mse = torch.mean((img - ref) ** 2).clamp(min=1e-10)
    return float(-10.0 * torch.log10(mse))


# -- setup ---------------------------------------------------------------------------------------------------------
def scene_extent(views: list[View]) -> float:
    """graphdeco's ``cameras_extent``: 1.1 x the largest camera distance from the cameras' mean centre."""
    centers = np.stack([v.center for v in views])
    radius = float(np.linalg.norm(centers - centers.mean(axis=0), axis=1).max())
    return 1.1 * (radius if radius > 1e-6 else 1.0)


def position_lr(step: int, cfg: GaussiansConfig, extent: float) -> float:
    """Log-linear decay from ``position_lr_init`` to ``position_lr_final`` over the run, times the extent."""
    t = min(max(step / max(cfg.iterations, 1), 0.0), 1.0)
    return float(np.exp(np.log(cfg.position_lr_init) * (1 - t) + np.log(cfg.position_lr_final) * t)) * extent


def make_optimizer(model: GaussianModel, cfg: GaussiansConfig, extent: float) -> torch.optim.Adam:
    """Adam with one group per parameter and graphdeco's learning rates (eps 1e-15)."""
    lrs = {
        "means": position_lr(0, cfg, extent),
        "quats": cfg.rotation_lr,
        "log_scales": cfg.scaling_lr,
        "opacity_logits": cfg.opacity_lr,
        "sh0": cfg.feature_lr,
        "shN": cfg.feature_lr / 20.0,
    }
    groups = [{"params": [model.params[name]], "lr": lr, "name": name} for name, lr in lrs.items()]
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15)


def load_init_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Positions [N, 3] and RGB colours [N, 3] in [0, 1] of the (non-empty) initial point cloud."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "initial point cloud does not exist")
    xyz, rgb = load_points(path)
    if len(xyz) == 0:
        raise InputError(path, "initial point cloud is empty")
    if not np.isfinite(xyz).all():
        raise InputError(path, "initial point cloud holds non-finite positions")
    return xyz, rgb.astype(np.float64) / 255.0


def _image_tensor(view: View, device: torch.device) -> Tensor:
    img = view.load_rgb()
    if img.shape[:2] != (view.height, view.width):
        size = f"{img.shape[1]}x{img.shape[0]}"
        raise InputError(view.image, f"image is {size}, scene.json says {view.width}x{view.height}")
    return torch.from_numpy(img).to(device)  # [H, W, 3]


def supported_sh_degree(n_views: int, views_per_coefficient: float, max_degree: int) -> int:
    """Highest SH degree l <= ``max_degree`` with (l + 1)^2 * ``views_per_coefficient`` <= ``n_views``: each of a
    channel's coefficients has that many training views (at least degree 0; ``views_per_coefficient`` 0: no cap)."""
    if views_per_coefficient <= 0:
        return max_degree
    degree = 0
    while degree < max_degree and (degree + 2) ** 2 * views_per_coefficient <= n_views:
        degree += 1
    return degree


# -- trainer -------------------------------------------------------------------------------------------------------
class GaussianTrainer:
    """Standard 3DGS optimisation of ``model`` on ``views``.

    Args:
        model: the Gaussians (moved to ``device``).
        views: training views (images are loaded once).
        background: [3] background colour the images were composited on.
        cfg: training configuration.
        device: torch device.
        regularizer: optional extra loss ``(model, step) -> scalar`` added to every step's loss.
    """

    def __init__(
        self,
        model: GaussianModel,
        views: list[View],
        background: np.ndarray,
        cfg: GaussiansConfig,
        device: torch.device,
        regularizer: Optional[Regularizer] = None,
    ):
        if not views:
            raise ValueError("GaussianTrainer needs at least one training view")
        self.cfg = cfg
        self.device = device
        self.views = views
        self.images = [_image_tensor(v, device) for v in views]
        self.background = torch.as_tensor(np.asarray(background), dtype=torch.float32, device=device)
        self.backend = resolve_backend(cfg.backend, device)
        self.extent = scene_extent(views)
        self.regularizer = regularizer
        self.model = model.to(device)
        self.optimizer = make_optimizer(self.model, cfg, self.extent)
        self.densifier = Densifier(cfg, self.extent, len(self.model), device)
        self.schedule = self.densifier.schedule
        self.log_every = every_or_auto(cfg.log_every, cfg.iterations, LOG_ROWS_PER_RUN)  # steps per log row
        self.checkpoint_every = every_or_auto(cfg.checkpoint_every, cfg.iterations, CHECKPOINTS_PER_RUN)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.order: list[int] = []
        self.step_count = 0  # optimisation steps done
        self.max_active_degree = supported_sh_degree(len(views), cfg.sh_views_per_coefficient, model.max_sh_degree)
        self.log: list[dict[str, float]] = []
        self._t0 = time.time()
        self._elapsed_before = 0.0

    @property
    def sh_degree(self) -> int:
        """Active SH degree: +1 every ``schedule.sh_increase_every`` steps (0: at once) up to what the views support."""
        every = self.schedule.sh_increase_every
        return self.max_active_degree if every == 0 else min(self.max_active_degree, self.step_count // every)

    def _next_view(self) -> int:
        if not self.order:  # a fresh random permutation of the views each epoch, as graphdeco does
            self.order = torch.randperm(len(self.views), generator=self.generator).tolist()
        return self.order.pop()

    def step(self) -> dict[str, float]:
        """One optimisation step on one training view; returns the step's losses and statistics."""
        cfg = self.cfg
        step = self.step_count + 1
        lr = position_lr(step, cfg, self.extent)
        for group in self.optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = lr
        i = self._next_view()
        view, gt = self.views[i], self.images[i]
        out = render_view(self.model, view, self.background, self.sh_degree, self.backend)
        l1 = (out.rgb - gt).abs().mean()
        s = ssim(out.rgb, gt)
        loss = (1.0 - cfg.lambda_dssim) * l1 + cfg.lambda_dssim * (1.0 - s)
        reg = self.regularizer(self.model, step) if self.regularizer is not None else None
        if cfg.flatten_weight > 0:
            flat = cfg.flatten_weight * flatness_loss(self.model.scales) / self.extent
            reg = flat if reg is None else reg + flat
        if reg is not None:
            loss = loss + reg
        loss.backward()
        with torch.no_grad():
            if step < self.schedule.densify_until and out.means2d.grad is not None:
                self.densifier.update(out.means2d.grad, out.radii, view.width, view.height)
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
            self.densifier.step(self.model, self.optimizer, step)
        self.step_count = step
        stats = {
            "step": step,
            "loss": loss.item(),
            "l1": l1.item(),
            "ssim": s.item(),
            "psnr": psnr(out.rgb.detach().clamp(0, 1), gt),
            "reg": reg.item() if reg is not None else 0.0,
            "n_gaussians": len(self.model),
            "sh_degree": self.sh_degree,
            "position_lr": lr,
            "elapsed_s": round(self.elapsed, 2),
        }
        if step % self.log_every == 0 or step == cfg.iterations:
            self.log.append(stats)
        return stats

    @property
    def elapsed(self) -> float:
        """Training seconds so far, including runs this one resumed from."""
        return self._elapsed_before + time.time() - self._t0

    @torch.no_grad()
    def evaluate(self, views: list[View], folder: Optional[Path] = None) -> tuple[float, float]:
        """Mean PSNR and SSIM of renders of ``views`` against their images, at the model's full SH degree.

        With ``folder``, also writes ``<name>.png`` renders and ``depth/<name>.npy`` expected depth
        (float32, 0 where nothing was rendered).
        """
        p, s = [], []
        for r in render_gaussians(self.model, views, self.background.cpu().numpy(), self.device, self.backend):
            gt = _image_tensor(r.view, torch.device("cpu"))
            img = torch.from_numpy(r.rgb)
            p.append(psnr(img, gt))
            s.append(float(ssim(img, gt)))
            if folder is not None:
                write_rgb(folder / f"{r.view.name}.png", r.rgb)
                (folder / "depth").mkdir(parents=True, exist_ok=True)
                np.save(folder / "depth" / f"{r.view.name}.npy", r.depth.astype(np.float32))
        return float(np.mean(p)), float(np.mean(s))

    # -- checkpoints --------------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: model, Adam moments, densification statistics, RNG, log."""
        d = self.densifier
        return {
            "step": self.step_count,
            "model": self.model.raw(),
            "optimizer": self.optimizer.state_dict(),
            "densifier": {"grad_accum": d.grad_accum, "count": d.count, "max_radii": d.max_radii},
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
            "order": list(self.order),
            "log": list(self.log),
            "elapsed_s": self.elapsed,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (the model may hold a different number of Gaussians than now)."""
        self.model = GaussianModel.from_raw(state["model"], self.device)
        self.optimizer = make_optimizer(self.model, self.cfg, self.extent)
        self.optimizer.load_state_dict(state["optimizer"])
        for name, t in state["densifier"].items():
            setattr(self.densifier, name, t.to(self.device))
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        if state.get("cuda_rng") is not None and self.device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"], self.device)
        self.order = list(state["order"])
        self.log = list(state["log"])
        self.step_count = int(state["step"])
        self._elapsed_before = float(state["elapsed_s"])
        self._t0 = time.time()

    def save_checkpoint(self, path: Path) -> None:
        """Write :meth:`state_dict` atomically to ``path``."""
        tmp = Path(path).with_suffix(".tmp")
        torch.save(self.state_dict(), tmp)
        tmp.replace(path)

    def load_checkpoint(self, path: Path) -> bool:
        """Resume from a checkpoint written by :meth:`save_checkpoint` if present and readable (a corrupt one is
        deleted); returns whether it did."""
        state = read_checkpoint(path, "cpu")
        if state is None:
            return False
        self.load_state_dict(state)
        return True


def write_log(path: Path, rows: list[dict[str, float]]) -> None:
    """Write the training log as CSV."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
        writer.writeheader()
        writer.writerows(rows)


def run_train_gaussians(
    scene_dir: Path,
    init_points: Path,
    cfg: GaussiansConfig,
    out_dir: Path,
    progress: ProgressFn = no_progress,
    device: Optional[torch.device] = None,
    regularizer: Optional[Regularizer] = None,
) -> GaussiansResult:
    """Optimise 3D Gaussians initialised from ``init_points`` on the scene's training views.

    Resumes from ``out_dir/checkpoint.pt`` when present. Writes ``gaussians.ply`` (standard 3DGS layout),
    ``checkpoint.pt``, ``renders/{train,test}/<name>.png`` (+ ``depth/<name>.npy``) and ``log.csv``.
    """
    t0 = time.time()
    out_dir = Path(out_dir)
    device = device or torch.device("cpu")
    torch.manual_seed(cfg.seed)
    scene = Scene.load(Path(scene_dir))
    train_views, test_views = scene.train_views, scene.test_views
    if not train_views:
        raise InputError(Path(scene_dir) / "scene.json", "scene has no training views")
    xyz, rgb = load_init_points(init_points)
    model = GaussianModel.from_points(xyz, rgb, cfg.sh_degree, cfg.init_opacity)
    trainer = GaussianTrainer(model, train_views, scene.background_rgb, cfg, device, regularizer)
    ckpt = out_dir / "checkpoint.pt"
    if trainer.load_checkpoint(ckpt):
        logger.info("TrainGaussians: resumed from %s at step %d", ckpt, trainer.step_count)

    last: dict[str, float] = {}
    steps = range(trainer.step_count, cfg.iterations)

    def postfix() -> str:
        return f"loss {last.get('loss', 0):.4f} N={last.get('n_gaussians', 0)}"

    for _ in track(steps, total=len(steps), desc="3DGS", progress=progress, every=10, postfix=postfix, eta=True):
        last = trainer.step()
        if trainer.step_count % trainer.checkpoint_every == 0:
            trainer.save_checkpoint(ckpt)
    trainer.save_checkpoint(ckpt)

    write_ply(out_dir / "gaussians.ply", trainer.model)
    write_log(out_dir / "log.csv", trainer.log)
    train_psnr, train_ssim = trainer.evaluate(train_views, out_dir / "renders" / "train")
    test_psnr, test_ssim = trainer.evaluate(test_views, out_dir / "renders" / "test") if test_views else (None, None)
    test_msg = "n/a" if test_psnr is None else f"{test_psnr:.2f}"
    logger.info("TrainGaussians: %d Gaussians, train PSNR %.2f, test PSNR %s", len(trainer.model), train_psnr, test_msg)
    return GaussiansResult(
        n_gaussians=len(trainer.model),
        iterations=trainer.step_count,
        train_psnr=round(train_psnr, 3),
        train_ssim=round(train_ssim, 4),
        test_psnr=None if test_psnr is None else round(test_psnr, 3),
        test_ssim=None if test_ssim is None else round(test_ssim, 4),
        n_train_views=len(train_views),
        n_test_views=len(test_views),
        n_init_points=len(xyz),
        wall_time_s=round(time.time() - t0, 2),
    )
