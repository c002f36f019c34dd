"""Gaussians in the standard 3DGS PLY layout (graphdeco), readable by common splat viewers.

One ``vertex`` element, binary little-endian float32 properties in this order::

    x y z nx ny nz f_dc_0..2 f_rest_0..(3(K-1)-1) opacity scale_0..2 rot_0..3

stored pre-activation as graphdeco does: logit opacity, log scales, raw quaternion wxyz, and the higher SH
coefficients channel-major (``f_rest_0..K-2`` are the red channel's coefficients 1..K-1, then green, then blue).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stages.common import InputError
from stages.gaussians.model import GaussianModel, num_sh_coeffs

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def ply_property_names(sh_degree: int) -> list[str]:
    """The standard 3DGS vertex property names, in file order, for SH ``sh_degree``."""
    n_rest = 3 * (num_sh_coeffs(sh_degree) - 1)
    return (
        ["x", "y", "z", "nx", "ny", "nz"]
        + [f"f_dc_{i}" for i in range(3)]
        + [f"f_rest_{i}" for i in range(n_rest)]
        + ["opacity"]
        + [f"scale_{i}" for i in range(3)]
        + [f"rot_{i}" for i in range(4)]
    )


def write_ply(path: Path, model: GaussianModel) -> Path:
    """Write ``model`` to ``path`` in the standard 3DGS PLY layout. Returns ``path``."""
    p = {k: v.detach().cpu().float().numpy() for k, v in model.params.items()}
    n = len(model)
    columns = [
        p["means"],  # [N, 3]
        np.zeros((n, 3), np.float32),  # normals (unused, graphdeco writes zeros)
        p["sh0"].reshape(n, 3),  # [N, 3]
        p["shN"].transpose(0, 2, 1).reshape(n, -1),  # [N, 3 * (K-1)] channel-major
        p["opacity_logits"].reshape(n, 1),
        p["log_scales"],
        p["quats"],
    ]
    data = np.ascontiguousarray(np.concatenate(columns, axis=1), dtype="<f4")  # [N, P]
    names = ply_property_names(model.max_sh_degree)
    assert data.shape[1] == len(names)
    header = "\n".join(
        ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
        + [f"property float {name}" for name in names]
        + ["end_header"]
    )
    path = Path(path)
    with open(path, "wb") as f:
        f.write((header + "\n").encode("ascii"))
        f.write(data.tobytes())
    return path


def _read_vertex_table(path: Path) -> np.ndarray:
    """Structured array of the ``vertex`` element of a binary little-endian PLY."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise InputError(path, "not a PLY file")
        fmt, count, props, current = None, 0, [], None
        while True:
            line = f.readline()
            if not line:
                raise InputError(path, "PLY header has no end_header")
            tokens = line.decode("ascii", errors="replace").split()
            if not tokens or tokens[0] in ("comment", "obj_info"):
                continue
            if tokens[0] == "end_header":
                break
            if tokens[0] == "format":
                fmt = tokens[1]
            elif tokens[0] == "element":
                if current == "vertex":
                    raise InputError(path, "the vertex element must be the last element of a Gaussian PLY")
                current = tokens[1]
                if current == "vertex":
                    count = int(tokens[2])
            elif tokens[0] == "property" and current == "vertex":
                if tokens[1] == "list" or tokens[1] not in _PLY_TYPES:
                    raise InputError(path, f"unsupported vertex property type: {' '.join(tokens[1:])}")
                props.append((tokens[2], "<" + _PLY_TYPES[tokens[1]]))
        if fmt != "binary_little_endian":
            raise InputError(path, f"PLY format {fmt!r} is not binary_little_endian")
        if current != "vertex":
            raise InputError(path, "PLY has no vertex element")
        data = np.fromfile(f, dtype=np.dtype(props), count=count)
    if len(data) != count:
        raise InputError(path, f"truncated PLY: {len(data)} of {count} vertices")
    return data


def read_ply(path: Path) -> GaussianModel:
    """Read a standard 3DGS PLY (any SH degree, as graphdeco / gsplat / nerfstudio write it)."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "Gaussian PLY does not exist")
    table = _read_vertex_table(path)
    names = set(table.dtype.names or ())
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"] + [f"scale_{i}" for i in range(3)]
    required += [f"rot_{i}" for i in range(4)]
    missing = [r for r in required if r not in names]
    if missing:
        raise InputError(path, f"not a 3DGS PLY, missing properties {missing}")
    n_rest = sum(1 for name in names if name.startswith("f_rest_"))
    k = n_rest // 3 + 1
    degree = int(round(np.sqrt(k))) - 1
    if n_rest % 3 or num_sh_coeffs(degree) != k:
        raise InputError(path, f"{n_rest} f_rest properties do not match any SH degree")
    n = len(table)

    def cols(keys: list[str]) -> torch.Tensor:
        if not keys:
            return torch.zeros(n, 0)
        return torch.from_numpy(np.stack([table[key].astype(np.float32) for key in keys], axis=1))

    rest = cols([f"f_rest_{i}" for i in range(n_rest)]).reshape(n, 3, k - 1).transpose(1, 2)
    model = GaussianModel(
        means=cols(["x", "y", "z"]),
        quats=cols([f"rot_{i}" for i in range(4)]),
        log_scales=cols([f"scale_{i}" for i in range(3)]),
        opacity_logits=cols(["opacity"])[:, 0],
        sh0=cols(["f_dc_0", "f_dc_1", "f_dc_2"])[:, None, :],
        shN=rest,
    )
    if not all(torch.isfinite(v).all() for v in model.params.values()):
        raise InputError(path, "Gaussian PLY holds non-finite values")
    return model
