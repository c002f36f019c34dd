"""NeuSG joint optimisation: the fine-SDF trainer and the 3DGS trainer on one scene, tied by the guidance losses.

The SDF is refined with the fine stage's photometric training (``L_rgb`` + its regularisers, ``w_eik L_eik``) plus
``w_pt L_pt`` (+ ``w_align L_align`` if routed to the SDF) from the fixed Gaussian centres; after every
``gaussian_phase_every_frac`` of the SDF steps, a Gaussian phase (``gaussian_phase_steps_frac`` of the SDF steps in
Gaussian steps) optimises the Gaussians with their own L1 + D-SSIM on the training views plus
``w_pt L_pt + w_scale L_scale + w_align L_align`` against the fixed SDF. Both models, renderers and training loops are
the SDF and Gaussian stages' own.
"""
from __future__ import annotations

import csv
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from stages import logger
from stages.common import ProgressFn, no_progress, read_checkpoint, steps_of, track
from stages.gaussians.config import GaussiansConfig
from stages.gaussians.ply import read_ply, write_ply
from stages.gaussians.train import GaussianTrainer
from stages.neusg.config import NeuSGConfig
from stages.neusg.guidance import Guidance
from stages.sdf.anchor import anchor_for
from stages.sdf.coarse import load_train_scene
from stages.sdf.config import FineSDFConfig, MeshConfig
from stages.sdf.fine import continued_config, initial_model, load_extra_views, resolution_schedule, training_pool
from stages.sdf.grid import GridGeometry
from stages.sdf.io import read_sdf_h5
from stages.sdf.mesh import run_extract_mesh
from stages.sdf.train import CHECKPOINT as SDF_CHECKPOINT
from stages.sdf.train import Trainer, chain_gradients

CHECKPOINT = "neusg_checkpoint.pt"  # Gaussian state, phases done and log rows (the SDF trainer keeps its own)
LOG_FIELDS = [
    "phase", "iteration", "gaussian_step", "loss", "rgb", "mask", "normal", "eikonal", "tv_sdf", "psnr", "inv_s",
    "pt", "scale", "align", "guidance", "n_points", "gs_l1", "gs_ssim", "gs_psnr", "n_gaussians", "seconds",
]  # fmt: skip


@dataclass
class NeuSGResult:
    """Key figures of a NeuSG joint run."""

    iterations: int  # SDF iterations trained
    gaussian_phases: int  # Gaussian phases run
    gaussian_steps: int  # Gaussian steps in all phases
    n_gaussians: int  # Gaussians in gaussians.ply
    n_points: int  # Gaussians guiding the SDF at the end (inside the grid and the hull, opaque enough)
    n_train_views: int  # original training views
    n_extra_views: int  # extra views from the novel-view scene folders
    grid_shape: list[int]  # final SDF grid points per axis
    voxel_size: float  # final grid spacing
    final_loss: float  # SDF-step total loss (photometric + regularisers + guidance), mean of the last log window
    final_psnr: float  # SDF training-batch PSNR, mean of the last log window
    test_psnr: Optional[float]  # mean PSNR of the SDF renders of the test views
    l_pt: float  # final L_pt over the guiding Gaussians
    l_scale: float  # final L_scale over all Gaussians
    l_align: float  # final L_align over the guiding Gaussians
    inv_s: float  # final NeuS sharpness
    train_seconds: float  # training wall time (SDF steps and Gaussian phases)
    gaussian_seconds: float  # wall time of the Gaussian phases
    mesh: dict  # MeshResult of the extracted mesh


def phase_schedule(cfg: NeuSGConfig, iterations: int) -> tuple[list[int], int]:
    """SDF iterations at which a Gaussian phase runs (before that iteration; ``iterations`` = after the last) and
    the Gaussian steps per phase, both fractions of the run's ``iterations`` SDF steps (rounded, >= 1)."""
    if cfg.gaussian_phase_steps_frac <= 0:
        return [], 0
    every = steps_of(cfg.gaussian_phase_every_frac, iterations)
    return list(range(every, iterations + 1, every)), steps_of(cfg.gaussian_phase_steps_frac, iterations)


def gaussian_config(cfg: NeuSGConfig, total_steps: int) -> GaussiansConfig:
    """The Gaussian trainer's settings for the phases: a trained model goes on at the SH degree its views support
    (``GaussiansConfig.sh_views_per_coefficient``), no densification, no opacity reset, NeuSG's learning rates for
    centres, scales and rotations (graphdeco's for the rest)."""
    return GaussiansConfig(
        iterations=max(total_steps, 1),
        sh_increase_every_frac=0.0,
        position_lr_init=cfg.gaussian_position_lr_init,
        position_lr_final=cfg.gaussian_position_lr_final,
        scaling_lr=cfg.gaussian_scaling_lr,
        rotation_lr=cfg.gaussian_rotation_lr,
        densify_until_frac=0.0,
        opacity_reset_every_frac=0.0,
        backend=cfg.gaussian_backend,
        log_every=max(total_steps, 1),
        seed=cfg.seed,
    )


class JointRun:
    """The interleaving of SDF steps and Gaussian phases, its log and its checkpoint (see :func:`run_joint_sdf`)."""

    def __init__(
        self, trainer: Trainer, gs: GaussianTrainer, guidance: Guidance, phases: list[int], phase_steps: int,
        out_dir: Path, upsample: dict[int, int],
    ):  # fmt: skip
        self.trainer, self.gs, self.guidance = trainer, gs, guidance
        self.phases, self.phase_steps = phases, phase_steps
        self.out_dir = out_dir
        self.upsample = upsample
        self.bbox = trainer.model.geom.bbox
        self.phases_done: list[int] = []  # SDF iterations whose Gaussian phase has run
        self.rows: list[dict] = []  # log.csv rows
        self.gaussian_seconds = 0.0  # wall time of the Gaussian phases
        self._pruned = False
        self._last_logged = 0  # SDF iteration of the last SDF row

    # -- checkpoint ----------------------------------------------------------------------------------------------
    def save(self) -> None:
        """Write the Gaussian side's state (the SDF trainer's checkpoint holds the same SDF iteration)."""
        state = {
            "iteration": self.trainer.iteration,
            "gaussians": self.gs.state_dict(),
            "phases_done": self.phases_done,
            "rows": self.rows,
            "gaussian_seconds": self.gaussian_seconds,
            "generator": self.guidance.generator.get_state(),
        }
        tmp = self.out_dir / (CHECKPOINT + ".tmp")
        torch.save(state, tmp)
        tmp.replace(self.out_dir / CHECKPOINT)

    def resume(self) -> None:
        """Resume the SDF side from ``checkpoint.pt`` and the Gaussian side from ``neusg_checkpoint.pt`` if present.

        The two belong together: when either is corrupt both are deleted and the run starts from scratch.
        """
        sdf_path, path = self.out_dir / SDF_CHECKPOINT, self.out_dir / CHECKPOINT
        sdf = read_checkpoint(sdf_path, self.trainer.model.device, companions=[path])
        state = read_checkpoint(path, self.gs.device, companions=[sdf_path])
        if sdf is not None and sdf_path.exists():  # still there: the Gaussian side's checkpoint was not corrupt
            self.trainer.load_state_dict(sdf)
            logger.info("resumed %s at iteration %d", sdf_path, self.trainer.iteration)
        if state is None:
            return
        self.gs.load_state_dict(state["gaussians"])
        self.phases_done = list(state["phases_done"])
        self.rows = list(state["rows"])
        self.gaussian_seconds = float(state["gaussian_seconds"])
        self.guidance.generator.set_state(state["generator"])
        logger.info("NeuSG: resumed the Gaussians after %d phases (SDF iteration %d)", len(self.phases_done),
                    state["iteration"])  # fmt: skip

    # -- schedule ------------------------------------------------------------------------------------------------
    def before_step(self, it: int) -> None:
        """SDF-trainer hook before iteration ``it``: log row, upsampling, Gaussian phase, checkpoint."""
        self.log_sdf_row(it)
        if it in self.upsample:
            self.trainer.regrid(GridGeometry.from_bbox(self.bbox, self.upsample[it]))
        if it in self.phases and it not in self.phases_done:
            self.run_phase(it)
        elif it and it % self.trainer.checkpoint_every == 0:
            self.save()  # the SDF trainer has just written its checkpoint at this iteration

    def run_phase(self, it: int) -> None:
        """One Gaussian phase against the current (fixed) SDF; both sides are checkpointed at SDF iteration ``it``."""
        self.trainer.save_checkpoint(self.out_dir)
        t0 = time.perf_counter()
        log_every = self.trainer.log_every
        window: list[dict[str, float]] = []
        desc = f"NeuSG Gaussian phase {len(self.phases_done) + 1}/{len(self.phases)}"
        for k in track(range(self.phase_steps), self.phase_steps, desc):
            window.append(self.gs.step())
            if (k + 1) % log_every == 0 or k + 1 == self.phase_steps:
                mean = lambda key: _round(float(np.mean([s[key] for s in window])))  # noqa: E731
                terms = self.guidance.pop_window("gaussian")
                self.rows.append(dict(
                    phase="gaussian", iteration=it, gaussian_step=self.gs.step_count, loss=mean("loss"),
                    gs_l1=mean("l1"), gs_ssim=mean("ssim"), gs_psnr=mean("psnr"), n_gaussians=len(self.gs.model),
                    seconds=round(self.trainer.elapsed + time.perf_counter() - t0, 2),
                    **{key: _round(v) for key, v in terms.items()},
                ))  # fmt: skip
                window = []
        self.gaussian_seconds += time.perf_counter() - t0
        self.phases_done.append(it)
        self.save()

    # -- log -----------------------------------------------------------------------------------------------------
    def log_sdf_row(self, it: int) -> None:
        """Add the SDF trainer's rows up to ``it`` not logged yet; the one ending at ``it`` gets the guidance terms
        (``pt``, ``scale``, ``align`` evaluated now; ``guidance``: the mean weighted SDF-side term of the window).

        The first call after a resume drops the rows the checkpoints do not cover; SDF rows whose guidance terms
        were lost with an interruption keep the SDF trainer's columns only.
        """
        if not self._pruned:
            self.rows = [r for r in self.rows if (r["phase"] == "sdf" and r["iteration"] <= it)
                         or (r["phase"] == "gaussian" and r["iteration"] in self.phases_done)]  # fmt: skip
            self._pruned = True
            self._last_logged = max([r["iteration"] for r in self.rows if r["phase"] == "sdf"], default=0)
        new = [r for r in self.trainer.rows[-(it - self._last_logged) :] if self._last_logged < r["iteration"] <= it]
        keep = ("iteration", "loss", "rgb", "mask", "normal", "eikonal", "tv_sdf", "psnr", "inv_s", "seconds")
        for last in new:
            row = {k: last[k] for k in keep}
            row["phase"] = "sdf"
            if last["iteration"] == it:  # the guidance terms now, over all guiding Gaussians
                terms, n_points = self.guidance.evaluate()
                guidance = self.guidance.pop_window("sdf").get("guidance", 0.0)
                row.update(loss=_round(last["loss"] + guidance), guidance=_round(guidance), n_points=n_points,
                           **{k: _round(v) for k, v in terms.floats().items()})  # fmt: skip
            self.rows.append(row)
            self._last_logged = last["iteration"]

    def write_log(self, path: Path) -> None:
        """``log.csv``: one row per SDF log window and per Gaussian-phase log window; empty cells where a column
        does not apply."""
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=LOG_FIELDS, restval="", extrasaction="ignore")
            writer.writeheader()
            writer.writerows(self.rows)


def _round(x: float) -> float:
    """Six significant digits (L_scale reaches ~1e-8, so no fixed number of decimals)."""
    return float(f"{x:.6g}")


def run_joint_sdf(
    scene_dir: Path,
    init_sdf: Path,
    gaussians: Path,
    cfg: NeuSGConfig,
    sdf_cfg: FineSDFConfig,
    mesh_cfg: MeshConfig,
    out_dir: Path,
    extra_scene_dirs: Sequence[Path] = (),
    progress: ProgressFn = no_progress,
    device: Optional[torch.device] = None,
    anchor_points: Optional[Path] = None,
) -> NeuSGResult:
    """Jointly optimise an SDF and 3D Gaussians with NeuSG's guidance losses, then extract the mesh.

    Args:
        scene_dir: prepared scene folder (training and test views).
        init_sdf: ``sdf.h5`` to start from (CoarseSDF / previous FineSDF); resampled as FineSDF does.
        gaussians: trained ``gaussians.ply`` (standard 3DGS layout).
        cfg: NeuSG settings (guidance weights and routing, phase schedule, Gaussian learning rates).
        sdf_cfg: the SDF side's training settings (the ``fine_sdf`` section; ``eikonal_weight`` and ``rgb_loss`` are
            replaced by ``cfg.eikonal_weight`` and ``cfg.rgb_loss``).
        mesh_cfg: marching-cubes settings of the final mesh (with ``sdf_cfg.mesh_fairing_tau``).
        out_dir: existing folder; receives ``sdf.h5``, ``color.pt``, ``gaussians.ply``, ``log.csv`` (every loss
            term, SDF rows and Gaussian-phase rows), ``mesh_raw.ply``, ``mesh.ply``, ``renders/test/<view>.png``
            (and ``checkpoint.pt`` + ``neusg_checkpoint.pt`` while training: calling again resumes).
        extra_scene_dirs: prepared scenes whose ``extra`` views the SDF also trains on (``sdf_cfg.extra_weight``);
            the Gaussians train on the original training views only.
        progress: progress callback.
        device: torch device (default CPU).
        anchor_points: the anchor's ``points3D.ply`` when ``sdf_cfg.point_weight`` / ``free_space_weight`` > 0
            (added to the guidance's SDF gradient, as in FineSDF).

    Returns:
        The run's key figures.
    """
    device = device or torch.device("cpu")
    out_dir = Path(out_dir)
    sdf_cfg = continued_config(replace(sdf_cfg, eikonal_weight=cfg.eikonal_weight, rgb_loss=cfg.rgb_loss), read_sdf_h5(init_sdf))
    scene = load_train_scene(scene_dir)
    extra = load_extra_views(extra_scene_dirs)
    model = initial_model(init_sdf, sdf_cfg, device)
    pool = training_pool(scene.train_views, extra, sdf_cfg, device)
    phases, phase_steps = phase_schedule(cfg, sdf_cfg.iterations)
    gcfg = gaussian_config(cfg, len(phases) * phase_steps)
    torch.manual_seed(cfg.seed)
    guidance = Guidance(cfg, lambda: gs.model, lambda: model, device)
    gs = GaussianTrainer(read_ply(gaussians), scene.train_views, scene.background_rgb, gcfg, device,
                         regularizer=guidance.gaussian_loss)  # fmt: skip
    anchor = anchor_for(sdf_cfg, anchor_points, model, device, "fine_sdf")
    trainer = Trainer(model, pool, sdf_cfg, scene.background_rgb, geo_rgb_weight=sdf_cfg.geo_rgb_weight,
                      sdf_gradient=chain_gradients(guidance.sdf_gradient, anchor))  # fmt: skip
    joint = JointRun(trainer, gs, guidance, phases, phase_steps, out_dir, resolution_schedule(sdf_cfg))
    joint.resume()
    logger.info("NeuSG: %d SDF steps, %d Gaussian phases of %d steps, %d Gaussians", sdf_cfg.iterations, len(phases),
                phase_steps, len(gs.model))  # fmt: skip

    trainer.run(out_dir, lambda f, m: progress(0.9 * f, m), "NeuSG SDF", before_step=joint.before_step)
    joint.log_sdf_row(trainer.iteration)
    if trainer.iteration in phases and trainer.iteration not in joint.phases_done:
        joint.run_phase(trainer.iteration)
    progress(0.9, "NeuSG: writing outputs")
    test_psnr = trainer.write_outputs(out_dir, "neusg", scene.test_views)
    joint.write_log(out_dir / "log.csv")
    write_ply(out_dir / "gaussians.ply", gs.model)
    mesh_cfg = sdf_cfg.mesh_config(mesh_cfg)
    mesh = run_extract_mesh(out_dir / "sdf.h5", mesh_cfg, out_dir, lambda f, m: progress(0.95 + 0.05 * f, m))
    final, n_points = guidance.evaluate()
    (out_dir / CHECKPOINT).unlink(missing_ok=True)
    last = next(r for r in reversed(joint.rows) if r["phase"] == "sdf")
    logger.info("NeuSG: L_pt %.2e, L_scale %.2e, L_align %.2e over %d Gaussians", float(final.pt),
                float(final.scale), float(final.align), n_points)  # fmt: skip
    return NeuSGResult(
        iterations=trainer.iteration,
        gaussian_phases=len(joint.phases_done),
        gaussian_steps=gs.step_count,
        n_gaussians=len(gs.model),
        n_points=n_points,
        n_train_views=len(scene.train_views),
        n_extra_views=len(extra),
        grid_shape=list(model.geom.shape),
        voxel_size=model.geom.voxel_size,
        final_loss=last["loss"],
        final_psnr=last["psnr"],
        test_psnr=test_psnr,
        l_pt=_round(float(final.pt)),
        l_scale=_round(float(final.scale)),
        l_align=_round(float(final.align)),
        inv_s=model.inv_s,
        train_seconds=round(trainer.elapsed, 2),
        gaussian_seconds=round(joint.gaussian_seconds, 2),
        mesh=asdict(mesh),
    )
