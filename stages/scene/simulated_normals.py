"""Simulated monocular normal priors (``scene.simulated_normals``), a stand-in for a monocular normal estimator.

For a scene with a ground-truth mesh, each view gets the true camera-frame normals of the mesh (open3d ray casting,
face normals turned towards the camera), perturbed the way an estimator errs (keys ``scene.simulated_normals_*``):

- a smooth low-frequency bias: a rotation field whose rotation vectors (random axis, angle ``bias_deg``) sit on a
  coarse ``(bias_cells + 1)^2`` grid over the image and are bilinearly interpolated in between, so the bias is at
  most ``bias_deg`` and varies slowly across the image;
- per-pixel angular noise: each normal tilts by an isotropic Gaussian tangent offset whose RMS angle is ``noise_deg``.

Background pixels get zero normals (invalid for the SDF loss). Seeded per view: the same seed gives the same priors.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import trimesh

from stages.scene.config import SceneConfig
from stages.scene.model import View


def true_normals(scene: o3d.t.geometry.RaycastingScene, view: View) -> np.ndarray:
    """[H, W, 3] float32 camera-frame (OpenCV) unit normals of the first surface hit, facing the camera; 0 if missed."""
    o, d = view.rays()
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).reshape(-1, 6)))
    fg = np.isfinite(hit["t_hit"].numpy()).reshape(view.height, view.width)
    n = hit["primitive_normals"].numpy().reshape(view.height, view.width, 3).astype(np.float64)
    n *= -np.sign(np.sum(n * d, -1, keepdims=True))  # face the camera
    out = np.zeros((view.height, view.width, 3), np.float32)
    out[fg] = n[fg] @ view.c2w[:3, :3]  # world -> camera: R^T n
    return out


def rotate(n: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Rotate vectors [..., 3] by rotation vectors [..., 3] (Rodrigues)."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    k = rotvec / np.maximum(angle, 1e-12)
    cos, sin = np.cos(angle), np.sin(angle)
    return n * cos + np.cross(k, n) * sin + k * np.sum(k * n, -1, keepdims=True) * (1.0 - cos)


def bias_field(height: int, width: int, cfg: SceneConfig, rng: np.random.Generator) -> np.ndarray:
    """[H, W, 3] rotation vectors bilinearly interpolated from a coarse grid of random ones of angle ``bias_deg``."""
    cells = max(cfg.simulated_normals_bias_cells, 1)
    axes = rng.normal(size=(cells + 1, cells + 1, 3))
    angle = np.radians(cfg.simulated_normals_bias_deg)
    nodes = (angle * axes / np.linalg.norm(axes, axis=-1, keepdims=True)).astype(np.float32)
    mx, my = np.meshgrid((np.arange(width) + 0.5) * cells / width, (np.arange(height) + 0.5) * cells / height)
    return cv2.remap(nodes, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64)  # fmt: skip


def perturb(normals: np.ndarray, cfg: SceneConfig, rng: np.random.Generator) -> np.ndarray:
    """Apply the smooth bias then the per-pixel noise to unit normals [H, W, 3] (zero vectors stay zero)."""
    n = rotate(normals.astype(np.float64), bias_field(*normals.shape[:2], cfg, rng))
    g = rng.normal(scale=np.radians(cfg.simulated_normals_noise_deg) / np.sqrt(2.0), size=n.shape)
    tangent = g - n * np.sum(g * n, -1, keepdims=True)  # isotropic in the tangent plane: RMS angle = noise_deg
    n = rotate(n, np.cross(n, tangent))  # tilt towards the tangent offset by its length
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    fg = np.linalg.norm(normals, axis=-1, keepdims=True) > 0.5
    return np.where(fg, n, 0.0).astype(np.float32)


def simulated_normals(mesh: trimesh.Trimesh, views: list[View], cfg: SceneConfig) -> list[np.ndarray]:
    """Simulated priors [H, W, 3] float32 of ``views`` from ``mesh`` (same frame as the views' cameras)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))
    )
    seed = cfg.simulated_normals_seed
    return [perturb(true_normals(scene, v), cfg, np.random.default_rng([seed, i])) for i, v in enumerate(views)]


def write_simulated_normals(mesh: trimesh.Trimesh, views: list[View], cfg: SceneConfig, out_dir: Path) -> None:
    """Write ``normals/<name>.npy`` for every view (replacing any prior it had) and point ``View.normal`` at it."""
    (out_dir / "normals").mkdir(parents=True, exist_ok=True)
    for view, normal in zip(views, simulated_normals(mesh, views, cfg)):
        view.normal = out_dir / "normals" / f"{view.name}.npy"
        np.save(view.normal, normal)
