"""The SDF trainer shared by the coarse and the fine stage: ray batches, losses, sparse grid updates, schedules,
checkpoints, logs and the final artifacts (``sdf.h5``, ``color.pt``, ``log.csv``, ``renders/test``)."""
from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from stages import logger
from stages.common import (
    CHECKPOINTS_PER_RUN, LOG_ROWS_PER_RUN, ProgressFn, config_to_dict, every_or_auto, read_checkpoint, track,
    write_image,
)
from stages.scene.model import View
from stages.sdf import grid as G
from stages.sdf.config import SDFTrainConfig
from stages.sdf.io import write_sdf_h5
from stages.sdf.model import SDFModel, save_color
from stages.sdf.optim import SparseAdam
from stages.sdf.rays import RayBatch, RaySource
from stages.sdf.render import RenderSettings, render_rays, render_sdf

CHECKPOINT = "checkpoint.pt"
MOVABLE_RING = 2  # voxels around the visual hull whose SDF is trained (samples in its 1-voxel ring read 1 further)
LOG_FIELDS = [
    "iteration", "loss", "rgb", "mask", "normal", "eikonal", "tv_sdf", "inv_s", "psnr", "rays", "samples_per_ray",
    "lr_factor", "seconds",
]  # fmt: skip


# Extra sparse gradient on the SDF table: (model, iteration, rows [U], grad [U, 1]) -> (rows [U'], grad [U', 1]).
SDFGradient = Callable[[SDFModel, int, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def chain_gradients(*terms: Optional[SDFGradient]) -> Optional[SDFGradient]:
    """One :data:`SDFGradient` adding each of ``terms`` (None entries skipped) in turn; None when there is none."""
    active = [t for t in terms if t is not None]
    if len(active) <= 1:
        return active[0] if active else None

    def chained(model: SDFModel, it: int, rows: torch.Tensor, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for term in active:
            rows, grad = term(model, it, rows, grad)
        return rows, grad

    return chained


class SparseGather:
    """Training-time gather: leaf tensors holding only the grid rows a batch reads, so gradients and Adam stay sparse."""

    def __init__(self, model: SDFModel):
        self.model = model
        self.touched = G.TouchedSet(model.geom.n_points, model.device)
        self.sdf_rows = self.feat_rows = torch.zeros(0, dtype=torch.long)
        self.sdf_leaf = self.feat_leaf = torch.zeros(0)

    def __call__(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.feat_rows, local8 = self.touched(idx[:, :8])
        self.sdf_rows, local = self.touched(idx)  # last, so that sdf_position() refers to these rows
        self.sdf_leaf = self.model.sdf.index_select(0, self.sdf_rows).requires_grad_()
        self.feat_leaf = self.model.features.index_select(0, self.feat_rows).requires_grad_()
        return G.gather(self.sdf_leaf[:, 0], local), G.gather(self.feat_leaf, local8)

    @classmethod
    def for_model(cls, previous: Optional["SparseGather"], model: SDFModel) -> "SparseGather":
        """``previous`` while it still fits ``model`` (same model, same grid size), else a new gather."""
        if previous is not None and previous.model is model and len(previous.touched.mark) == len(model.sdf):
            return previous
        return cls(model)

    def sdf_position(self, rows: torch.Tensor) -> torch.Tensor:
        """Positions in ``sdf_rows`` of some of its rows."""
        return self.touched.remap[rows]


def photometric(pred: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """Per-ray photometric error [R]."""
    return ((pred - target) ** 2).mean(-1) if kind == "mse" else (pred - target).abs().mean(-1)


def normal_loss(normal_world: torch.Tensor, batch: RayBatch, acc: torch.Tensor) -> torch.Tensor:
    """MonoSDF-style L1 + angular loss between rendered camera-frame normals and the prior, on rays with a prior."""
    valid = batch.normal_valid & (acc > 0.5)
    if not valid.any():
        return normal_world.sum() * 0
    n = F.normalize(normal_world[valid], dim=-1)
    n_cam = torch.einsum("rji,rj->ri", batch.rot[valid], n)  # R^T n
    prior = F.normalize(batch.normal[valid], dim=-1)
    return (n_cam - prior).abs().sum(-1).mean() + (1 - (n_cam * prior).sum(-1)).mean()


@dataclass
class StepStats:
    """Key figures of one iteration."""

    loss: float
    rgb: float
    mask: float
    normal: float
    eikonal: float
    tv_sdf: float
    psnr: float
    rays: int  # rays rendered (an edge pixel's edge_rays^2, the extra views' included)
    samples: int


class Trainer:
    """Optimises an :class:`SDFModel` on the ray batches of a :data:`RaySource` with the losses of ``cfg``.

    Args:
        model: initial model (tables are updated in place).
        pool: training pixels (with the extra views' own rays, if any).
        cfg: training settings.
        background: [3] colour behind the object.
        geo_rgb_weight: weight of the RGB loss on the dual model's first colour (``rgb_geo``), 0 for the coarse model.
        sdf_gradient: optional extra term on the SDF table, ``(model, it, rows [U], grad [U, 1]) -> (rows, grad)``:
            returns this step's sparse SDF gradient with its own added, before the Gaussian blur
            (``grad_smooth_sigma``) and the Adam update (NeuSG's guidance).
    """

    def __init__(
        self, model: SDFModel, pool: RaySource, cfg: SDFTrainConfig, background: np.ndarray, geo_rgb_weight: float = 0.0,
        sdf_gradient: Optional[SDFGradient] = None,
    ):  # fmt: skip
        self.model, self.pool, self.cfg = model, pool, cfg
        if cfg.inv_s_start is None:
            raise ValueError("inv_s_start = None must be resolved by the start first (coarse.with_start_sharpness)")
        if cfg.normal_weight > 0 and not pool.has_normals:
            logger.warning("normal_weight %g but the training views have no normal prior: the normal loss is off "
                           "(scene.simulated_normals makes priors from a GT mesh)", cfg.normal_weight)
        self.sdf_gradient = sdf_gradient
        self.background = torch.as_tensor(background, dtype=torch.float32, device=model.device)
        self.geo_rgb_weight = geo_rgb_weight
        self.generator = torch.Generator(device=model.device).manual_seed(cfg.seed)
        self.net_opt = torch.optim.Adam(model.color.parameters(), lr=cfg.lr_net)
        self.smooth_kernel = G.gaussian_kernel(cfg.grad_smooth_sigma, model.device) if cfg.grad_smooth_sigma else None
        self.iteration = 0
        self.rows: list[dict] = []
        self.elapsed = 0.0
        self.log_every = every_or_auto(cfg.log_every, cfg.iterations, LOG_ROWS_PER_RUN)  # iterations per log row
        self.checkpoint_every = every_or_auto(cfg.checkpoint_every, cfg.iterations, CHECKPOINTS_PER_RUN)
        self._reset_grid_state()

    def _reset_grid_state(self, raw_sdf: Optional[torch.Tensor] = None) -> None:
        """Fresh optimisers and gather for the model's current grid; ``raw_sdf`` [V, 1]: the grid behind the
        rendered one (``smooth_render``; default: the model's SDF)."""
        # the rows a sample can read: hull points, the one-voxel ring of occupancy around them and its stencils
        hull = self.model.hull.view(1, 1, *self.model.geom.shape).float()
        self.movable = F.max_pool3d(hull, 2 * MOVABLE_RING + 1, 1, MOVABLE_RING).view(-1) > 0  # [V]
        # smooth_render: Adam moves ``raw_sdf``; the model's (rendered, saved) SDF is its blur, refreshed every step
        self.raw_sdf = None
        if self.cfg.smooth_render:
            if self.smooth_kernel is None:
                raise ValueError("smooth_render needs grad_smooth_sigma > 0 (the blur it renders)")
            self.raw_sdf = (self.model.sdf if raw_sdf is None else raw_sdf).clone()
            self._render_raw()
        table = self.model.sdf if self.raw_sdf is None else self.raw_sdf
        self.sdf_opt = SparseAdam(table, self.cfg.lr_sdf, second_moment=self.cfg.sdf_second_moment)
        self.feat_opt = SparseAdam(self.model.features, self.cfg.lr_feature)
        self.gather = SparseGather(self.model)
        self.occupancy: Optional[torch.Tensor] = None
        self.band: Optional[torch.Tensor] = None  # [B] near-surface rows (tv_region "band"), refreshed with occupancy

    def _band_rows(self) -> torch.Tensor:
        """[B] the movable near-surface grid points (the occupancy band), at least MARGIN from the border."""
        if self.band is None:
            m = G.MARGIN
            inner = torch.zeros(self.model.geom.shape, dtype=torch.bool, device=self.model.device)
            inner[m:-m, m:-m, m:-m] = True
            self.band = (self.occupancy & self.movable & inner.view(-1)).nonzero().squeeze(1)
        return self.band

    def _render_raw(self) -> None:
        """The rendered SDF = blur of the raw grid where samples read it (elsewhere the frozen raw values)."""
        m = self.model
        blurred = G.blur_dense(self.raw_sdf, m.geom, self.smooth_kernel)
        m.sdf.copy_(torch.where(self.movable[:, None], blurred, self.raw_sdf))

    def regrid(self, geom: G.GridGeometry) -> None:
        """Progressive upsampling: resample the SDF, feature and hull tables to ``geom``; optimiser moments reset."""
        m, old = self.model, self.model.geom
        shape = old.shape
        up = lambda t: G.resample(t.view(*shape, -1), old, geom).reshape(geom.n_points, -1).contiguous()  # noqa: E731
        raw = None if self.raw_sdf is None else up(self.raw_sdf)
        m.sdf, m.features = up(m.sdf), up(m.features)
        m.hull = up(m.hull.float())[:, 0] > 0
        m.geom = geom
        self._reset_grid_state(raw)
        logger.info("SDF grid upsampled to %s (voxel %.4f)", geom.shape, geom.voxel_size)

    # -- schedules -------------------------------------------------------------------------------------------------
    def inv_s(self, it: int) -> float:
        """Linear growth of the NeuS sharpness from inv_s_start to inv_s_end."""
        frac = it / max(self.cfg.iterations - 1, 1)
        return self.cfg.inv_s_start + (self.cfg.inv_s_end - self.cfg.inv_s_start) * frac

    def lr_factor(self, it: int) -> float:
        """Exponential decay of every learning rate to ``lr_final_ratio`` at the last iteration."""
        return self.cfg.lr_final_ratio ** (it / max(self.cfg.iterations, 1))

    def sdf_warmup(self, it: int) -> float:
        """Linear ramp 0 -> 1 of the SDF's learning rate over the first ``sdf_warmup_frac`` of the run."""
        ramp = self.cfg.sdf_warmup_frac * self.cfg.iterations
        return min(1.0, it / ramp) if ramp > 0 else 1.0

    # -- one iteration -----------------------------------------------------------------------------------------------
    def step(self, it: int) -> StepStats:
        cfg, model = self.cfg, self.model
        model.inv_s = self.inv_s(it)
        if self.occupancy is None or it % cfg.occupancy_every == 0:
            self.occupancy = model.occupancy(cfg.band_factor)
            self.band = None
        batch = self.pool.batch(cfg.batch_rays, cfg.fg_ratio, self.generator, cfg.pixel_jitter)
        settings = RenderSettings(
            cfg.step_ratio * model.geom.voxel_size, self.background, cfg.weight_threshold, True, cfg.gradient,
            cfg.section,
        )
        out = render_rays(model, batch.origins, batch.dirs, settings, self.occupancy, self.gather, self.generator)
        out.update({k: batch.pixel_mean(out[k]) for k in ("rgb", "rgb_geo", "acc", "normal") if k in out})
        wsum = batch.weight.sum().clamp(min=1e-8)  # (a batch of zero-confidence rays contributes nothing)
        mse = ((out["rgb"].detach() - batch.rgb) ** 2).mean()
        loss_rgb = (photometric(out["rgb"], batch.rgb, cfg.rgb_loss) * batch.weight).sum() / wsum
        loss = loss_rgb
        if "rgb_geo" in out and self.geo_rgb_weight:
            geo = (photometric(out["rgb_geo"], batch.rgb, cfg.rgb_loss) * batch.weight).sum() / wsum
            loss = loss + self.geo_rgb_weight * geo
        loss_mask = out["acc"].new_zeros(())
        has_mask = batch.mask >= 0
        if cfg.mask_weight and has_mask.any():
            acc = out["acc"][has_mask].clamp(1e-4, 1 - 1e-4)
            bce = F.binary_cross_entropy(acc, batch.mask[has_mask], reduction="none")
            loss_mask = (bce * batch.weight[has_mask]).sum() / batch.weight[has_mask].sum().clamp(min=1e-8)
            loss = loss + cfg.mask_weight * loss_mask
        loss_normal = out["acc"].new_zeros(())
        if cfg.normal_weight and self.pool.has_normals:
            loss_normal = normal_loss(out["normal"], batch, out["acc"])
            loss = loss + cfg.normal_weight * loss_normal
        loss_eik = out["acc"].new_zeros(())
        if cfg.eikonal_weight and len(out["grad"]):
            loss_eik = ((out["grad"].norm(dim=-1) - 1) ** 2).mean()
            loss = loss + cfg.eikonal_weight * loss_eik

        self.net_opt.zero_grad(set_to_none=True)
        tv = 0.0
        n_samples = len(out["weights"])
        if n_samples:
            loss.backward()
            gather = self.gather
            sdf_grad, feat_grad = gather.sdf_leaf.grad, gather.feat_leaf.grad
            # regularise the cell corners read by the batch (a subset of the sorted stencil rows)
            sdf_rows = gather.sdf_rows
            if cfg.tv_sdf_weight or cfg.tv_grad_weight:
                rows = gather.feat_rows
                if cfg.tv_region == "touched":
                    tv_g, tv = G.tv_gradient(model.sdf, model.geom, rows, cfg.tv_sdf_weight, cfg.tv_grad_weight)
                    sdf_grad.index_add_(0, gather.sdf_position(rows), tv_g)
                else:  # every near-surface point, each with the weight it has in "touched" mode
                    band = self._band_rows()
                    scale = len(band) / max(len(rows), 1)
                    tv_g, tv = G.tv_gradient(model.sdf, model.geom, band, cfg.tv_sdf_weight * scale,
                                             cfg.tv_grad_weight * scale)  # fmt: skip
                    sdf_rows, inverse = torch.cat([sdf_rows, band]).unique(return_inverse=True)
                    sdf_grad = sdf_grad.new_zeros(len(sdf_rows), 1).index_add_(0, inverse, torch.cat([sdf_grad, tv_g]))
            if cfg.tv_feature_weight:
                feat_grad += G.tv_gradient(model.features, model.geom, gather.feat_rows, cfg.tv_feature_weight, 0)[0]
            lr = self.lr_factor(it)
            if self.sdf_gradient is not None:
                sdf_rows, sdf_grad = self.sdf_gradient(model, it, sdf_rows, sdf_grad)
            if self.smooth_kernel is not None:
                sdf_rows, sdf_grad = G.smooth_sparse(model.geom, sdf_rows, sdf_grad, self.smooth_kernel)
            # far outside the visual hull the SDF stays at its positive initial value: the blur and the stencils
            # reach there, but no sample reads it, so a surface grown there would be in the mesh and in no image
            movable = self.movable[sdf_rows]
            sdf_rows, sdf_grad = sdf_rows[movable], sdf_grad[movable]
            self.sdf_opt.step(sdf_rows, sdf_grad, lr * self.sdf_warmup(it))
            if self.raw_sdf is not None:
                self._render_raw()
            self.feat_opt.step(gather.feat_rows, feat_grad, lr)
            for group in self.net_opt.param_groups:
                group["lr"] = cfg.lr_net * lr
            self.net_opt.step()
        return StepStats(
            loss=float(loss.detach()),
            rgb=float(loss_rgb.detach()),
            mask=float(loss_mask.detach()),
            normal=float(loss_normal.detach()),
            eikonal=float(loss_eik.detach()),
            tv_sdf=tv,
            psnr=float(-10 * torch.log10(mse.clamp(min=1e-10))),
            rays=len(batch.origins),
            samples=n_samples,
        )

    # -- checkpoints -----------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        m = self.model
        return {
            "iteration": self.iteration,
            "geom": m.geom.to_dict(),
            "sdf": m.sdf,
            "raw_sdf": self.raw_sdf,
            "features": m.features,
            "hull": m.hull,
            "occupancy": self.occupancy,
            "color": m.color.state_dict(),
            "net_opt": self.net_opt.state_dict(),
            "sdf_opt": self.sdf_opt.state_dict(),
            "feat_opt": self.feat_opt.state_dict(),
            "generator": self.generator.get_state(),
            "rows": self.rows,
            "elapsed": self.elapsed,
        }

    def load_state_dict(self, state: dict) -> None:
        m = self.model
        g = state["geom"]
        m.geom = G.GridGeometry(tuple(g["origin"]), float(g["voxel_size"]), tuple(g["shape"]))
        m.sdf, m.features, m.hull = state["sdf"], state["features"], state["hull"]
        self._reset_grid_state(state.get("raw_sdf"))
        self.occupancy = state["occupancy"]
        m.color.load_state_dict(state["color"])
        self.net_opt.load_state_dict(state["net_opt"])
        self.sdf_opt.load_state_dict(state["sdf_opt"])
        self.feat_opt.load_state_dict(state["feat_opt"])
        self.generator.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.rows = list(state["rows"])
        self.elapsed = float(state["elapsed"])

    def save_checkpoint(self, out_dir: Path) -> None:
        tmp = out_dir / (CHECKPOINT + ".tmp")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, out_dir / CHECKPOINT)

    def resume(self, out_dir: Path) -> bool:
        """Load ``out_dir/checkpoint.pt`` if present and readable (a corrupt one is deleted); returns whether it did."""
        path = out_dir / CHECKPOINT
        state = read_checkpoint(path, self.model.device)
        if state is None:
            return False
        self.load_state_dict(state)
        logger.info("resumed %s at iteration %d", path, self.iteration)
        return True

    # -- loop ------------------------------------------------------------------------------------------------------
    def run(
        self, out_dir: Path, progress: ProgressFn, desc: str, before_step: Optional[Callable[[int], None]] = None
    ) -> None:
        """Train from the checkpoint in ``out_dir`` (if any) to ``cfg.iterations``, logging and checkpointing."""
        cfg = self.cfg
        if self.iteration == 0:  # not resumed by the caller already (NeuSG resumes both of its sides itself)
            self.resume(out_dir)
        last: Optional[StepStats] = None
        window: list[StepStats] = []
        t0 = time.perf_counter() - self.elapsed
        postfix = lambda: "" if last is None else f"psnr {last.psnr:.2f} s {self.model.inv_s:.0f}"  # noqa: E731
        start = self.iteration
        for it in track(range(start, cfg.iterations), cfg.iterations - start, desc, progress, 10, postfix, eta=True):
            if before_step is not None:
                before_step(it)
            last = self.step(it)
            window.append(last)
            self.iteration = it + 1
            self.elapsed = time.perf_counter() - t0
            if self.iteration % self.log_every == 0 or self.iteration == cfg.iterations:
                self.rows.append(self._log_row(window))
                window = []
            if self.iteration % self.checkpoint_every == 0 and self.iteration < cfg.iterations:
                self.save_checkpoint(out_dir)

    def _log_row(self, window: Sequence[StepStats]) -> dict:
        mean = lambda f: float(np.mean([getattr(s, f) for s in window]))  # noqa: E731
        return {
            "iteration": self.iteration,
            **{k: round(mean(k), 6) for k in ("loss", "rgb", "mask", "normal", "eikonal", "tv_sdf", "psnr")},
            "inv_s": round(self.model.inv_s, 3),
            "rays": round(mean("rays"), 1),  # rays a step, the mean over the row's window
            "samples_per_ray": round(mean("samples") / max(mean("rays"), 1.0), 2),
            "lr_factor": round(self.lr_factor(self.iteration), 5),
            "seconds": round(self.elapsed, 2),
        }

    # -- artifacts -------------------------------------------------------------------------------------------------
    def write_outputs(self, out_dir: Path, stage: str, test_views: Sequence[View]) -> Optional[float]:
        """Write ``sdf.h5``, ``color.pt``, ``log.csv`` and the test renders; remove the checkpoint.

        Returns the mean PSNR of the test renders (None without test views or with ``render_test`` off).
        """
        cfg = self.cfg
        write_sdf_h5(out_dir / "sdf.h5", self.model.volume(), stage, config_to_dict(cfg))
        save_color(out_dir / "color.pt", self.model.color)
        with open(out_dir / "log.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            writer.writeheader()
            writer.writerows(self.rows)
        psnr = render_test_views(self.model, test_views, out_dir / "renders" / "test", cfg, self.background)
        (out_dir / CHECKPOINT).unlink(missing_ok=True)
        return psnr

    @property
    def rays_per_second(self) -> float:
        """Rays rendered a second (an edge pixel counts its edge_rays^2 rays), over the run so far."""
        steps = np.diff([0] + [r["iteration"] for r in self.rows])
        return float(np.dot(steps, [r["rays"] for r in self.rows])) / max(self.elapsed, 1e-9)

    @property
    def samples_per_ray(self) -> float:
        return float(np.mean([r["samples_per_ray"] for r in self.rows])) if self.rows else 0.0


def render_test_views(
    model: SDFModel, views: Sequence[View], folder: Path, cfg: SDFTrainConfig, background: torch.Tensor
) -> Optional[float]:
    """Render ``views`` into ``folder/<name>.png``; returns the mean PSNR against their images (None if none)."""
    if not cfg.render_test or not views:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    model.color.eval()
    psnrs = []
    for v in track(views, len(views), "render test views"):
        out = render_sdf(
            model, v, background.cpu().numpy(), cfg.step_ratio, cfg.band_factor, cfg.weight_threshold,
            cfg.render_chunk, cfg.gradient, cfg.section, cfg.render_supersample,
        )  # fmt: skip
        rgb = out["rgb"]
        write_image(folder / f"{v.name}.png", cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        if v.image.exists():
            mse = float(np.mean((rgb - v.load_rgb()) ** 2))
            psnrs.append(-10 * math.log10(max(mse, 1e-10)))
    model.color.train()
    return float(np.mean(psnrs)) if psnrs else None
