"""Schedules that follow the run length: fractions of the run in steps, graphdeco's 3DGS schedule at 7k steps, the
presets' schedules, and the auto log / checkpoint cadence of the trainers."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from pipeline.config import load_config, section
from stages.common import CHECKPOINTS_PER_RUN, LOG_ROWS_PER_RUN, every_or_auto, steps_of
from stages.gaussians.config import GaussianSchedule, GaussiansConfig
from stages.scene.model import Scene
from stages.sdf.coarse import initial_model
from stages.sdf.config import CoarseSDFConfig
from stages.sdf.rays import PixelPool
from stages.sdf.synthetic import write_sphere_scene
from stages.sdf.train import Trainer


def test_steps_of_rounds_half_up_and_gives_at_least_one_step() -> None:
    assert steps_of(0.5, 7000) == 3500
    assert steps_of(0.0142857, 7000) == 100  # 99.9999: six significant digits of 1/70 are enough
    assert steps_of(0.125, 20) == 3 and steps_of(0.125, 12) == 2  # 2.5 -> 3 and 1.5 -> 2 (not round-half-even's 2, 2)
    assert steps_of(0.124, 20) == 2  # 2.48
    assert steps_of(0.001, 100) == 1 and steps_of(0.0, 100) == 1  # never a zero-step period


def test_default_schedule_at_7000_steps_is_graphdecos() -> None:
    cfg = GaussiansConfig()
    assert cfg.iterations == 7000
    assert cfg.schedule() == GaussianSchedule(
        sh_increase_every=1000, densify_from=500, densify_until=3500, densify_every=100, opacity_reset_every=3000
    )


def test_schedule_scales_with_the_run_and_zero_turns_a_step_off() -> None:
    half = replace(GaussiansConfig(), iterations=3500).schedule()
    assert (half.sh_increase_every, half.densify_from, half.densify_until, half.densify_every) == (500, 250, 1750, 50)
    assert half.opacity_reset_every == 1500
    off = replace(GaussiansConfig(), sh_increase_every_frac=0.0, densify_until_frac=0.0, opacity_reset_every_frac=0.0)
    sched = off.schedule()
    assert (sched.sh_increase_every, sched.densify_until, sched.opacity_reset_every) == (0, 0, 0)
    assert sched.densify_every == 100


@pytest.mark.parametrize(
    "preset, want",
    [
        # 1500 steps: graphdeco's fractions, densifying every 63 steps (6 passes over the demo's 10 views)
        ("configs/demo.yaml", GaussianSchedule(214, 107, 750, 63, 643)),
        ("configs/tiny.yaml", GaussianSchedule(10, 5, 25, 5, 0)),
        ("configs/neusg.yaml", GaussianSchedule(1000, 500, 15000, 100, 3000)),  # graphdeco's 30k schedule
    ],
)
def test_preset_schedules(preset: str, want: GaussianSchedule) -> None:
    assert section(load_config(preset), "gaussians").schedule() == want


def test_auto_cadence_gives_about_100_log_rows_and_5_checkpoints() -> None:
    assert every_or_auto(0, 10000, LOG_ROWS_PER_RUN) == 100
    assert every_or_auto(0, 7000, CHECKPOINTS_PER_RUN) == 1400
    assert every_or_auto(0, 30, LOG_ROWS_PER_RUN) == 1  # a short run logs every step
    assert every_or_auto(250, 600, LOG_ROWS_PER_RUN) == 250  # an explicit period is kept


def test_sdf_trainer_resolves_auto_cadence(tmp_path) -> None:
    scene = Scene.load(write_sphere_scene(tmp_path, n_train=2, n_test=0, resolution=8))
    cfg = CoarseSDFConfig(iterations=600, resolution=8, hull_resolution=8, net_width=8, net_depth=1, inv_s_start=5.0)
    model, _ = initial_model(scene, cfg, torch.device("cpu"))
    pool = PixelPool(scene.train_views, [1.0] * 2, torch.device("cpu"))
    auto = Trainer(model, pool, cfg, scene.background_rgb)
    assert (auto.log_every, auto.checkpoint_every) == (6, 120)
    explicit = Trainer(model, pool, replace(cfg, log_every=50, checkpoint_every=200), scene.background_rgb)
    assert (explicit.log_every, explicit.checkpoint_every) == (50, 200)
