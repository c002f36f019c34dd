"""The Gaussian parameter container: raw (pre-activation) tensors plus their activations.

Storage follows graphdeco: ``means`` [N, 3], ``quats`` [N, 4] raw wxyz (normalised on use), ``log_scales`` [N, 3]
(exp on use), ``opacity_logits`` [N] (sigmoid on use), ``sh0`` [N, 1, 3] DC and ``shN`` [N, K-1, 3] higher orders.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from stages.gaussians.sh import RGB2SH

PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh0", "shN")


def flatness_loss(scales: Tensor) -> Tensor:
    """``mean_i |min_k s_ik|`` of activated scales [N, 3] (NeuSG's ``L_scale``; 0 with the graph kept when N = 0)."""
    return scales.amin(dim=-1).abs().sum() / max(scales.shape[0], 1)


def num_sh_coeffs(degree: int) -> int:
    """Number of SH coefficients per channel for ``degree``: (degree + 1)^2."""
    return (degree + 1) ** 2


def knn_mean_distance(points: np.ndarray, k: int = 3) -> np.ndarray:
    """[N] mean distance of each point to its ``k`` nearest neighbours (itself excluded)."""
    n = len(points)
    if n < 2:
        return np.full(n, 0.01, np.float64)
    k_eff = min(k, n - 1)
    dist, _ = cKDTree(points).query(points, k=k_eff + 1)
    return dist[:, 1:].mean(axis=1)


class GaussianModel(torch.nn.Module):
    """A set of 3D Gaussians with SH colour; parameters are ``torch.nn.Parameter`` in :attr:`params`."""

    def __init__(
        self,
        means: Tensor,  # [N, 3]
        quats: Tensor,  # [N, 4] raw wxyz
        log_scales: Tensor,  # [N, 3]
        opacity_logits: Tensor,  # [N]
        sh0: Tensor,  # [N, 1, 3]
        shN: Tensor,  # [N, K-1, 3]
    ):
        super().__init__()
        k = shN.shape[1] + 1
        degree = int(round(np.sqrt(k))) - 1
        if num_sh_coeffs(degree) != k:
            raise ValueError(f"shN has {k - 1} coefficients, not (d+1)^2-1 for any degree d")
        self.max_sh_degree = degree
        self.params = torch.nn.ParameterDict(
            {
                name: torch.nn.Parameter(t.detach().float().contiguous())
                for name, t in zip(PARAM_NAMES, (means, quats, log_scales, opacity_logits, sh0, shN))
            }
        )

    # -- construction -------------------------------------------------------------------------------------------
    @classmethod
    def from_points(
        cls,
        xyz: np.ndarray,  # [N, 3]
        rgb: np.ndarray,  # [N, 3] in [0, 1]
        sh_degree: int = 3,
        init_opacity: float = 0.1,
    ) -> "GaussianModel":
        """Graphdeco initialisation: isotropic scale = mean distance to the 3 nearest neighbours, identity rotation."""
        xyz = np.asarray(xyz, np.float64)
        n = len(xyz)
        dist = np.clip(knn_mean_distance(xyz, 3), 1e-7, None)
        means = torch.from_numpy(xyz).float()
        quats = torch.zeros(n, 4)
        quats[:, 0] = 1.0
        log_scales = torch.from_numpy(np.log(dist)).float()[:, None].repeat(1, 3)
        opacity_logits = torch.logit(torch.full((n,), float(init_opacity)))
        sh0 = RGB2SH(torch.from_numpy(np.asarray(rgb, np.float32)))[:, None, :]
        shN = torch.zeros(n, num_sh_coeffs(sh_degree) - 1, 3)
        return cls(means, quats, log_scales, opacity_logits, sh0, shN)

    # -- activated views ----------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.params["means"].shape[0]

    @property
    def means(self) -> Tensor:  # [N, 3]
        return self.params["means"]

    @property
    def quats(self) -> Tensor:  # [N, 4] unit wxyz
        return torch.nn.functional.normalize(self.params["quats"], dim=-1)

    @property
    def scales(self) -> Tensor:  # [N, 3]
        return torch.exp(self.params["log_scales"])

    @property
    def opacities(self) -> Tensor:  # [N]
        return torch.sigmoid(self.params["opacity_logits"])

    @property
    def sh(self) -> Tensor:  # [N, K, 3]
        return torch.cat([self.params["sh0"], self.params["shN"]], dim=1)

    def raw(self) -> dict[str, Tensor]:
        """Detached copies of the raw parameters (for checkpoints)."""
        return {k: v.detach().clone() for k, v in self.params.items()}

    @classmethod
    def from_raw(cls, raw: dict[str, Tensor], device: Optional[torch.device] = None) -> "GaussianModel":
        """Rebuild a model from :meth:`raw` output."""
        return cls(*(raw[name].to(device) if device is not None else raw[name] for name in PARAM_NAMES))
