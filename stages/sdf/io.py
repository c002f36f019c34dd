"""``sdf.h5``: the SDF grid, the feature grid, the visual hull and the grid geometry.

Layout: datasets ``sdf`` [X, Y, Z] float32 (negative inside), ``features`` [X, Y, Z, C] float32 (optional),
``hull`` [X, Y, Z] uint8; attributes ``origin`` [3] (world position of grid point (0, 0, 0)), ``voxel_size``,
``bbox`` [2, 3] (min, max of the grid points), ``inv_s`` (NeuS sharpness), ``stage``, ``config`` (JSON).
Grid point (i, j, k) lies at ``origin + (i, j, k) * voxel_size`` in normalised scene coordinates.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import h5py
import numpy as np

from stages.common import InputError, WriteError
from stages.sdf.grid import GridGeometry


@dataclass
class SDFVolume:
    """Host-side content of an ``sdf.h5``."""

    geom: GridGeometry  # grid geometry
    sdf: np.ndarray  # [X, Y, Z] float32
    features: Optional[np.ndarray] = None  # [X, Y, Z, C] float32
    hull: Optional[np.ndarray] = None  # [X, Y, Z] bool
    inv_s: float = 0.0  # NeuS sharpness at the end of training
    stage: str = ""  # "coarse" / "fine"
    config: dict[str, Any] = field(default_factory=dict)  # the training config

    def __post_init__(self):
        if self.hull is None:
            self.hull = np.ones(self.sdf.shape, dtype=bool)


def write_sdf_h5(path: Path, vol: SDFVolume, stage: str, config: dict[str, Any]) -> None:
    """Write ``vol`` to ``path`` (``stage`` and ``config`` go into attributes).

    Raises:
        WriteError: HDF5 could not write the file (disk full, read-only); no partial file is left behind.
    """
    try:
        _write_h5(path, vol, stage, config)
    except (OSError, RuntimeError) as e:
        Path(path).unlink(missing_ok=True)
        raise WriteError(path, f"could not be written ({' '.join(str(e).split())})") from e


def _write_h5(path: Path, vol: SDFVolume, stage: str, config: dict[str, Any]) -> None:
    with h5py.File(path, "w") as f:
        f.create_dataset("sdf", data=vol.sdf.astype(np.float32), compression="gzip", compression_opts=1)
        if vol.features is not None:
            f.create_dataset("features", data=vol.features.astype(np.float32), compression="gzip", compression_opts=1)
        f.create_dataset("hull", data=vol.hull.astype(np.uint8), compression="gzip", compression_opts=1)
        f.attrs["origin"] = np.array(vol.geom.origin)
        f.attrs["voxel_size"] = vol.geom.voxel_size
        f.attrs["bbox"] = vol.geom.bbox
        f.attrs["inv_s"] = vol.inv_s
        f.attrs["stage"] = stage
        f.attrs["config"] = json.dumps(config)


def read_sdf_h5(path: Path) -> SDFVolume:
    """Read an ``sdf.h5``; a missing file or dataset raises :class:`InputError` naming it."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "SDF file missing")
    try:
        with h5py.File(path, "r") as f:
            if "sdf" not in f:
                raise InputError(path, "no 'sdf' dataset")
            sdf = f["sdf"][()].astype(np.float32)
            if sdf.ndim != 3 or not np.isfinite(sdf).all():
                raise InputError(path, f"'sdf' must be a finite 3D grid, got shape {sdf.shape}")
            features = f["features"][()] if "features" in f else None
            hull = f["hull"][()].astype(bool) if "hull" in f else None
            geom = GridGeometry(
                tuple(float(x) for x in f.attrs["origin"]), float(f.attrs["voxel_size"]), tuple(sdf.shape)
            )
            return SDFVolume(
                geom=geom,
                sdf=sdf,
                features=features,
                hull=hull,
                inv_s=float(f.attrs.get("inv_s", 0.0)),
                stage=str(f.attrs.get("stage", "")),
                config=json.loads(f.attrs.get("config", "{}")),
            )
    except OSError as e:
        raise InputError(path, f"unreadable HDF5 file ({e})") from e
    except KeyError as e:
        raise InputError(path, f"missing attribute {e}") from e
