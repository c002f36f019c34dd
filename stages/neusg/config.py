"""Typed configuration of NeuSG's joint SDF + 3D Gaussian optimisation; defaults = the paper's settings.

The SDF side's own settings (iterations, rays per batch, learning rates, resolutions, regularisers) are the
``fine_sdf`` section (:class:`stages.sdf.config.FineSDFConfig`); this section holds the guidance terms, their
weights and routing, the phase schedule (fractions of ``fine_sdf.iterations``) and the Gaussian learning rates of
the joint stage.
"""
from __future__ import annotations

from dataclasses import dataclass

from stages.gaussians.config import Backend
from stages.sdf.config import RgbLoss


@dataclass
class NeuSGConfig:
    """NeuSG: ``L = L_rgb + w_eik L_eik + w_pt L_pt + w_scale L_scale + w_align L_align``, SDF steps with periodic
    Gaussian phases (paper: a 30k-step Gaussian phase every 100k of 500k SDF steps)."""

    eikonal_weight: float = 0.1  # w_eik: replaces fine_sdf.eikonal_weight in the joint stage (NeuSG: 0.1)
    rgb_loss: RgbLoss = "l1"  # L_rgb of the joint stage, replaces fine_sdf.rgb_loss (NeuSG, after NeuS: L1)
    pt_weight: float = 1.0  # w_pt of L_pt = mean |f(p_i)| (Gaussian centres onto the zero level set)
    scale_weight: float = 100.0  # w_scale of L_scale = mean |min_k s_ik| (flat Gaussians)
    align_weight: float = 1.0  # w_align of L_align = mean |1 - |n_i . grad f / |grad f||| (thin axis along the normal)
    pt_to_sdf: bool = True  # L_pt updates the SDF grid (in the SDF steps)
    pt_to_gaussians: bool = True  # L_pt updates the Gaussian centres (in the Gaussian phases)
    align_to_sdf: bool = False  # L_align also updates the SDF through its gradient (paper: no)
    align_to_gaussians: bool = True  # L_align updates the Gaussian rotations (in the Gaussian phases)
    points_per_step: int = 0  # Gaussian centres drawn at random for L_pt / L_align per SDF step (0 = all)
    point_min_opacity: float = 0.0  # Gaussians more transparent than this give no L_pt / L_align (0 = all)
    gaussian_phase_every_frac: float = 0.2  # a Gaussian phase after every this fraction of the SDF steps (paper: 100k)
    gaussian_phase_steps_frac: float = 0.06  # Gaussian steps a phase, a fraction of the SDF steps (paper 30k; 0 = none)
    gaussian_position_lr_init: float = 1.6e-5  # centre learning rate at the first Gaussian step (times the extent)
    gaussian_position_lr_final: float = 1.6e-6  # centre learning rate at the last Gaussian step (times the extent)
    gaussian_scaling_lr: float = 5e-3  # learning rate of the log scales in the Gaussian phases
    gaussian_rotation_lr: float = 1e-3  # learning rate of the raw quaternions in the Gaussian phases
    gaussian_backend: Backend = "auto"  # rasterizer of the Gaussian phases: auto, torch, reference, gsplat
    seed: int = 0  # random seed (point draws, Gaussian view order)
