"""Colour networks: the coarse feature-grid MLP and Voxurf's dual colour network for the fine stage."""
from __future__ import annotations

from typing import Literal

import torch
from torch import nn

ColorKind = Literal["feature", "dual"]


def positional_encoding(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """[N, D] -> [N, D * (1 + 2 n_freqs)]: x, sin(2^k x), cos(2^k x)."""
    if n_freqs == 0:
        return x
    freqs = 2.0 ** torch.arange(n_freqs, device=x.device, dtype=x.dtype)  # [F]
    xf = (x[..., None] * freqs).flatten(-2)  # [N, D * F]
    return torch.cat([x, xf.sin(), xf.cos()], -1)


def mlp(n_in: int, width: int, depth: int, n_out: int) -> nn.Sequential:
    """ReLU MLP with ``depth`` hidden layers; the last layer starts at zero (neutral grey / zero residual)."""
    layers: list[nn.Module] = []
    for i in range(depth):
        layers += [nn.Linear(n_in if i == 0 else width, width), nn.ReLU(inplace=True)]
    last = nn.Linear(width if depth else n_in, n_out)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return nn.Sequential(*layers, last)


class ColorModel(nn.Module):
    """Per-sample colour from the grid features, the SDF and its gradient and the view direction.

    ``feature``: one MLP on (feature-grid features, normal, view direction) -> RGB (coarse stage).
    ``dual`` (Voxurf fine): a first net on (position, view direction, SDF value, normal) -> RGB logit; a second net on
    (feature-grid features, normal, view direction) adds a residual to the first's *detached* logit. Both outputs
    are supervised; the second is the final colour.
    ``diffuse``: the first 3 feature channels are added to the feature net's logit (DVGO's diffuse shortcut), so the
    colour grid learns at the per-voxel learning rate from the first iteration instead of through the MLP.
    ``view_dependent=False`` leaves the view direction out of both nets: every view must see the same colour at a
    point, so with few views the geometry, not the colour net, has to explain the photos (shape-radiance ambiguity).
    ``normal_input=False`` leaves the SDF normal out of both nets: the photometric loss then reaches the geometry only
    through where the rays stop (multi-view consistency), not by tilting normals to paint per-pixel shading.
    ``normal_grad=False`` keeps the normal as an input but detached: the nets still shade with it, and the
    photometric loss moves the SDF only through where the rays stop.
    """

    def __init__(
        self,
        kind: ColorKind,
        feature_channels: int,
        width: int,
        depth: int,
        viewdir_freqs: int,
        position_freqs: int = 0,
        diffuse: bool = False,
        view_dependent: bool = True,
        normal_input: bool = True,
        normal_grad: bool = True,
    ):
        super().__init__()
        self.kind = kind
        self.hparams = dict(
            kind=kind,
            feature_channels=feature_channels,
            width=width,
            depth=depth,
            viewdir_freqs=viewdir_freqs,
            position_freqs=position_freqs,
            diffuse=diffuse,
            view_dependent=view_dependent,
            normal_input=normal_input,
            normal_grad=normal_grad,
        )
        self.diffuse = diffuse
        self.viewdir_freqs = viewdir_freqs
        self.position_freqs = position_freqs
        self.view_dependent = view_dependent
        self.normal_input = normal_input
        self.normal_grad = normal_grad
        n_dir = 3 * (1 + 2 * viewdir_freqs) if view_dependent else 0
        n_normal = 3 if normal_input else 0
        self.feature_net = mlp(feature_channels + n_normal + n_dir, width, depth, 3)
        if kind == "dual":
            self.geometry_net = mlp(3 * (1 + 2 * position_freqs) + n_dir + 1 + n_normal, width, depth, 3)

    def forward(
        self,
        points: torch.Tensor,  # [N, 3]
        dirs: torch.Tensor,  # [N, 3] unit view directions
        sdf: torch.Tensor,  # [N]
        normals: torch.Tensor,  # [N, 3] unit SDF normals
        features: torch.Tensor,  # [N, C]
    ) -> dict[str, torch.Tensor]:
        """Returns ``{"rgb": [N, 3]}`` and, for ``dual``, ``"rgb_geo"``: the first net's colour."""
        d = positional_encoding(dirs, self.viewdir_freqs) if self.view_dependent else dirs[:, :0]
        n = (normals if self.normal_grad else normals.detach()) if self.normal_input else normals[:, :0]
        logit = self.feature_net(torch.cat([features, n, d], -1))
        if self.diffuse:
            logit = logit + features[:, :3]
        if self.kind == "feature":
            return {"rgb": torch.sigmoid(logit)}
        x = positional_encoding(points, self.position_freqs)
        geo = self.geometry_net(torch.cat([x, d, sdf[:, None], n], -1))
        return {"rgb": torch.sigmoid(geo.detach() + logit), "rgb_geo": torch.sigmoid(geo)}
