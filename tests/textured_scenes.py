"""Tiny textured synthetic prepared scenes (ray-cast with open3d) for the matching stages' tests."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import trimesh

from stages.scene.demo import look_at
from stages.scene.model import Scene, View


def voxel_texture(points: np.ndarray, seed: int, cells: float = 14.0) -> np.ndarray:
    """[N, 3] high-contrast colours of a random 3D grid of colour cells (non-repetitive, SIFT-friendly)."""
    rng = np.random.default_rng(seed)
    table = rng.integers(0, 256, size=(4096, 3)).astype(np.float32) / 255.0
    ijk = np.floor((points + 2.0) * cells).astype(np.int64)
    key = (ijk[:, 0] * 73856093 ^ ijk[:, 1] * 19349663 ^ ijk[:, 2] * 83492791) % 4096
    return table[key]


def make_scene(
    root: Path, mesh: trimesh.Trimesh, n_views: int = 6, size: int = 160, textured: bool = True
) -> Scene:
    """Render ``mesh`` (normalised coordinates) from an arc of cameras into a prepared scene folder with a GT mesh."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(mesh.vertices, o3d.core.float32), o3d.core.Tensor(mesh.faces, o3d.core.uint32))
    K = np.array([[1.8 * size, 0, size / 2], [0, 1.8 * size, size / 2], [0, 0, 1]], dtype=np.float64)
    views = []
    for i, az in enumerate(np.linspace(-40, 40, n_views)):
        a, el = np.radians(az), np.radians(20.0)
        eye = 3.0 * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
        view = View(name=f"{i:03d}", K=K, c2w=look_at(eye, np.zeros(3)), width=size, height=size,
                    image=root / "images" / f"{i:03d}.png", mask=root / "masks" / f"{i:03d}.png")
        o, d = view.rays()
        hit = rc.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).reshape(-1, 6)))
        t = hit["t_hit"].numpy()  # [H*W]
        fg = np.isfinite(t)
        rgb = np.ones((size * size, 3), np.float32)
        pts = o.reshape(-1, 3)[fg] + t[fg, None] * d.reshape(-1, 3)[fg]
        rgb[fg] = voxel_texture(pts, seed=1) if textured else 0.5
        bgr = cv2.cvtColor((rgb.reshape(size, size, 3) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(view.image), bgr)
        cv2.imwrite(str(view.mask), (fg.reshape(size, size) * 255).astype(np.uint8))
        views.append(view)
    mesh.export(root / "gt_mesh.ply")
    scene = Scene(name="synthetic", root=root, views=views, bbox=np.array([[-1.0] * 3, [1.0] * 3]),
                  background="white", gt_mesh=root / "gt_mesh.ply", source="test", format="synthetic")
    scene.save()
    return scene


def box_mesh() -> trimesh.Trimesh:
    """A 1 x 0.8 x 0.7 box rotated off the axes (planar faces, sharp edges)."""
    box = trimesh.creation.box(extents=(1.0, 0.8, 0.7))
    box.apply_transform(trimesh.transformations.rotation_matrix(0.5, [0, 0, 1]))
    return box


def true_depth(scene: Scene, view: View) -> np.ndarray:
    """[H, W] z depth of the scene's ground-truth mesh in ``view`` (inf where the ray misses)."""
    mesh = trimesh.load(scene.gt_mesh)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(mesh.vertices, o3d.core.float32), o3d.core.Tensor(mesh.faces, o3d.core.uint32))
    o, d = view.rays()
    t = rc.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).reshape(-1, 6)))["t_hit"].numpy()
    return (t * (d.reshape(-1, 3) @ view.c2w[:3, 2])).reshape(view.height, view.width)
