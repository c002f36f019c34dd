"""Normalised frame -> the source scene's world frame, for meshes, Gaussians and cameras (pure functions).

Stages work in the normalised frame (object inside the unit sphere); ``scene.to_world`` is the similarity
``x_world = s R x + t`` back to the source's frame and units. Written as ``T = [[s R, t], [0, 1]]`` with R a rotation
and s = cbrt(det T[:3, :3]) (negative for a reflection). Under it a Gaussian's mean maps like a point, its
covariance becomes s^2 R S R^T (scales times |s|, rotation R composed on the left) and its view-dependent colour
is seen along Q d, Q = sign(s) R, so each SH band is rotated by Q.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh
from scipy.spatial.transform import Rotation
from torch import Tensor

from stages.gaussians.model import GaussianModel
from stages.gaussians.sh import num_sh_bases, sh_basis
from stages.scene.model import Scene
from stages.scene.normalize import c2w_to_world, split_similarity

SH_FIT_DIRECTIONS = 64  # random directions of the band-wise least-squares fit (a band of degree 3 has 7 unknowns)


def mesh_to_world(mesh: trimesh.Trimesh, to_world: np.ndarray) -> trimesh.Trimesh:
    """A copy of ``mesh`` with vertices and vertex normals mapped by the [4, 4] similarity ``to_world`` (faces are
    flipped by trimesh when the map is a reflection, so normals keep pointing outward)."""
    out = mesh.copy()
    normals = np.asarray(mesh.vertex_normals).copy()  # [V, 3] computed (or read) in the normalised frame
    out.apply_transform(to_world)
    s, R, _ = split_similarity(to_world)
    out.vertex_normals = normals @ (np.sign(s) * R).T
    return out


def sh_rotation(Q: np.ndarray, degree: int) -> np.ndarray:
    """[K, K] block-diagonal matrix M with ``Y(Q^T d) = Y(d) M`` for the row of SH basis values Y (K = (degree+1)^2).

    Each band l is closed under orthogonal maps, so its (2l+1)^2 block is the exact least-squares solution of the
    basis evaluated at random unit directions d and at Q^T d.
    """
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(SH_FIT_DIRECTIONS, 3, generator=g, dtype=torch.float64), dim=-1)
    A = sh_basis(degree, d)  # [D, K]
    B = sh_basis(degree, d @ torch.from_numpy(np.asarray(Q, np.float64)))  # [D, K], row i = Y(Q^T d_i)
    M = torch.zeros(num_sh_bases(degree), num_sh_bases(degree), dtype=torch.float64)
    for band in range(degree + 1):
        sl = slice(band * band, (band + 1) ** 2)
        M[sl, sl] = torch.linalg.lstsq(A[:, sl], B[:, sl]).solution
    return M.numpy()


def rotate_sh(sh: Tensor, Q: np.ndarray) -> Tensor:
    """SH coefficients [N, K, 3] whose colour along Q d equals the colour of ``sh`` along d (Q orthogonal [3, 3])."""
    degree = int(round(np.sqrt(sh.shape[1]))) - 1
    M = torch.from_numpy(sh_rotation(Q, degree)).to(sh)  # [K, K]
    return torch.einsum("kj,njc->nkc", M, sh)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b of wxyz quaternions [..., 4] (the rotation b, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)  # fmt: skip


def gaussians_to_world(model: GaussianModel, to_world: np.ndarray) -> GaussianModel:
    """The Gaussians of ``model`` in the world frame of ``to_world`` [4, 4]: rendering them with the world cameras
    gives the images the normalised model gives with the normalised cameras."""
    s, R, t = split_similarity(to_world)
    p = {k: v.detach() for k, v in model.params.items()}
    like = p["means"]
    M = torch.from_numpy(s * R).to(like)
    x, y, z, w = Rotation.from_matrix(R).as_quat()  # scipy: xyzw
    q = quat_multiply(torch.tensor([w, x, y, z]).to(like), torch.nn.functional.normalize(p["quats"], dim=-1))
    sh = rotate_sh(torch.cat([p["sh0"], p["shN"]], dim=1), np.sign(s) * R)
    return GaussianModel(
        means=p["means"] @ M.T + torch.from_numpy(t).to(like),
        quats=q,
        log_scales=p["log_scales"] + float(np.log(abs(s))),
        opacity_logits=p["opacity_logits"],
        sh0=sh[:, :1],
        shN=sh[:, 1:],
    )


def world_cameras(scene: Scene) -> list[dict[str, Any]]:
    """Every view of ``scene`` in the world frame: name, split, width, height, K [3, 3] (pixels, centres at +0.5)
    and camera-to-world c2w [4, 4] (OpenCV axes: x right, y down, z forward)."""
    return [
        {
            "name": v.name,
            "split": v.split,
            "width": v.width,
            "height": v.height,
            "K": np.asarray(v.K).tolist(),
            "c2w": c2w_to_world(v.c2w, scene.to_world).tolist(),
        }
        for v in scene.views
    ]


def write_transform_json(path: Path, scene: Scene) -> Path:
    """``transform.json``: ``to_world`` [4, 4] (normalised -> world, with its ``scale``) and the world cameras."""
    data = {
        "to_world": np.asarray(scene.to_world).tolist(),
        "scale": scene.scale,
        "convention": "x_world = to_world @ [x_normalised, 1]; c2w: OpenCV camera axes; K: pixel centres at +0.5",
        "cameras": world_cameras(scene),
    }
    path = Path(path)
    path.write_text(json.dumps(data, indent=1))
    return path
