"""The SDF model: dense SDF grid + feature grid + visual-hull mask + colour network + NeuS sharpness."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from stages.common import InputError
from stages.sdf.color import ColorModel
from stages.sdf.grid import GridGeometry
from stages.sdf.io import SDFVolume, read_sdf_h5


@dataclass
class SDFModel:
    """Everything needed to render an SDF: tables are flat ``[V, D]`` over the grid points of ``geom``."""

    geom: GridGeometry  # where the grid lives
    sdf: torch.Tensor  # [V, 1] signed distance (negative inside), normalised units
    features: torch.Tensor  # [V, C] colour features
    hull: torch.Tensor  # [V] bool, grid points inside the (dilated) visual hull; outside is never sampled
    color: ColorModel  # per-sample colour network
    inv_s: float  # NeuS inverse standard deviation s

    @property
    def device(self) -> torch.device:
        return self.sdf.device

    def band(self, band_factor: float) -> float:
        """Half width of the near-surface band where samples are marched: band_factor / s + one voxel diagonal."""
        return band_factor / self.inv_s + 1.8 * self.geom.voxel_size

    def occupancy(self, band_factor: float) -> torch.Tensor:
        """[V] bool: hull points whose |sdf| is inside the band, dilated by one voxel (empty-space skipping)."""
        near = self.hull & (self.sdf[:, 0].abs() < self.band(band_factor))
        vol = near.view(1, 1, *self.geom.shape).float()
        return F.max_pool3d(vol, 3, stride=1, padding=1).view(-1) > 0

    def volume(self) -> SDFVolume:
        """Host copy of the grids for writing ``sdf.h5``."""
        shape = self.geom.shape
        return SDFVolume(
            geom=self.geom,
            sdf=self.sdf.detach().view(*shape).cpu().numpy(),
            features=self.features.detach().view(*shape, -1).cpu().numpy(),
            hull=self.hull.view(*shape).cpu().numpy(),
            inv_s=self.inv_s,
        )


def save_color(path: Path, color: ColorModel) -> None:
    """Write the colour network (hyper-parameters + weights) to ``color.pt``."""
    torch.save({"hparams": color.hparams, "state_dict": color.state_dict()}, path)


def load_color(path: Path, device: torch.device) -> ColorModel:
    """Read ``color.pt`` written by :func:`save_color`."""
    if not Path(path).exists():
        raise InputError(path, "colour model missing")
    data = torch.load(path, map_location=device, weights_only=True)
    color = ColorModel(**data["hparams"]).to(device)
    color.load_state_dict(data["state_dict"])
    return color.eval()


def load_model(sdf_h5: Path, color_pt: Path, device: torch.device | None = None) -> SDFModel:
    """Load a trained SDF model (``sdf.h5`` + ``color.pt`` of a CoarseSDF or FineSDF folder) for rendering."""
    device = device or torch.device("cpu")
    vol = read_sdf_h5(sdf_h5)
    if vol.features is None:
        raise InputError(sdf_h5, "no feature grid (needed to render colour)")
    n = vol.geom.n_points
    return SDFModel(
        geom=vol.geom,
        sdf=torch.from_numpy(vol.sdf).to(device).view(n, 1),
        features=torch.from_numpy(vol.features).to(device).view(n, -1),
        hull=torch.from_numpy(vol.hull).to(device).view(n),
        color=load_color(color_pt, device),
        inv_s=vol.inv_s,
    )
