"""A small analytic test scene: a textured sphere rendered exactly into a ring of views with masks.

Used by the SDF tests and benchmark (independent of the project's demo scene generator).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from stages.common import write_image
from stages.scene.model import Scene, View


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[4, 4] OpenCV camera-to-world looking from ``eye`` at ``target`` (world z up)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], 1)
    c2w[:3, 3] = eye
    return c2w


def sphere_texture(points: np.ndarray) -> np.ndarray:
    """[N, 3] smooth, view-independent colour of surface points [N, 3]."""
    p = points * 4.0
    return np.clip(
        0.5 + 0.35 * np.stack([np.sin(p[:, 0] + 1.0), np.sin(p[:, 1] * 1.3), np.cos(p[:, 2] * 0.9 + p[:, 0])], -1),
        0,
        1,
    )


def ray_sphere(o: np.ndarray, d: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """First hit distance of unit rays [..., 3] with a sphere (inf where missed)."""
    oc = o - centre
    b = (oc * d).sum(-1)
    disc = b**2 - ((oc**2).sum(-1) - radius**2)
    t = -b - np.sqrt(np.maximum(disc, 0))
    return np.where((disc > 0) & (t > 0), t, np.inf)


def write_sphere_scene(
    root: Path,
    n_train: int = 6,
    n_test: int = 2,
    resolution: int = 32,
    radius: float = 0.5,
    centre: tuple[float, float, float] = (0.05, -0.03, 0.02),
    distance: float = 2.5,
    split: str = "train",
    with_normals: bool = False,
    seed: Optional[int] = None,
) -> Path:
    """Render the sphere into ``n_train`` views on a ring (elevation alternating +-25 deg) and ``n_test`` views
    between them; write images, masks (and camera-frame normal maps) and ``scene.json``. Returns ``root``.

    ``split`` names the split of the ring views ("extra" makes a novel-view style scene).
    """
    root = Path(root)
    for sub in ("images", "masks", "normals"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    c = np.asarray(centre, dtype=np.float64)
    f = resolution * 1.1
    K = np.array([[f, 0, resolution / 2], [0, f, resolution / 2], [0, 0, 1.0]])
    rng = np.random.default_rng(seed)
    views = []
    total = n_train + n_test
    for i in range(total):
        is_test = i >= n_train
        az = 2 * np.pi * ((i - n_train + 0.5) / max(n_test, 1) if is_test else i / n_train)
        if seed is not None:
            az += rng.uniform(-0.2, 0.2)
        el = np.deg2rad(25.0 if i % 2 == 0 else -20.0)
        eye = distance * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        view = View(f"{split}{i:03d}" if not is_test else f"test{i:03d}", K, look_at(eye, np.zeros(3)),
                    resolution, resolution, root / "images" / "x.png")  # fmt: skip
        o, d = view.rays()
        t = ray_sphere(o.astype(np.float64), d.astype(np.float64), c, radius)
        hit = np.isfinite(t)
        p = o + d * np.where(hit, t, 0)[..., None]
        rgb = np.ones((resolution, resolution, 3))
        rgb[hit] = sphere_texture(p[hit])
        name = view.name
        view.image = root / "images" / f"{name}.png"
        view.mask = root / "masks" / f"{name}.png"
        view.split = "test" if is_test else split
        write_image(view.image, cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        write_image(view.mask, hit.astype(np.uint8) * 255)
        if with_normals:
            n = np.zeros((resolution, resolution, 3), np.float32)
            nw = (p[hit] - c) / radius
            n[hit] = nw @ view.c2w[:3, :3]  # world -> camera: R^T n
            view.normal = root / "normals" / f"{name}.npy"
            np.save(view.normal, n)
        views.append(view)
    bbox = np.stack([c - radius * 1.3, c + radius * 1.3])
    Scene("sphere", root, views, bbox, background="white", source="stages.sdf.synthetic", format="synthetic").save()
    return root
