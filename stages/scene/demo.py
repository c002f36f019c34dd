"""The built-in ``demo`` scene: a textured mug (hollow body = concavity, thin rim and handle) with a known mesh,
rendered deterministically by open3d raycasting with Lambertian shading from two rings of cameras.

World coordinates are already normalised (z up, object inside the unit sphere), so ``to_world`` is the identity.
The albedo is a random 3D grid of saturated, high-contrast colour cells (0.05 units) evaluated at the hit point (no
UVs), so SIFT finds matches even at ~100 px (about 40 ratio-test matches between neighbouring views at 128 px).
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

from stages.scene.config import DemoSceneConfig
from stages.scene.normalize import matvec
from stages.scene.source import SourceScene, SourceView, pinhole_K

# the generator's version, DEMO_VERSION, lives in stages/scene/config.py: bump it there when this file renders differently
SUPERSAMPLE = 3  # rays per pixel side (anti-aliased images and soft masks)
LIGHTS = np.array([[0.5, -0.6, 0.8], [-0.7, 0.4, 0.3]])  # two directional lights (world, towards the light)
LIGHT_POWER = np.array([0.6, 0.3])
AMBIENT = 0.35
TEST_ELEVATION_OFFSET = 10.0  # degrees the test ring sits above the training ring


def mug_mesh(sections: int = 96) -> trimesh.Trimesh:
    """Watertight-ish mug: hollow body of revolution about z (wall 0.07, floor 0.08) plus a tube handle whose ends are
    buried in the wall. Height 1 (z in [-0.5, 0.5]), body radius 0.4, handle out to x = 0.7."""
    R, wall, floor = 0.4, 0.07, 0.08
    profile = np.array([  # (r, z), closed from axis to axis, outward normals
        [0.0, -0.5], [R - 0.03, -0.5], [R, -0.47], [R, 0.5], [R - wall, 0.5], [R - wall, -0.5 + floor], [0.0, -0.5 + floor],
    ])
    body = trimesh.creation.revolve(profile, sections=sections)
    handle = tube_arc(center=np.array([R, 0.0, 0.0]), major=0.25, minor=0.05, end_x=R - 0.5 * wall, n_arc=48, n_ring=16)
    mesh = trimesh.util.concatenate([body, handle])
    mesh.merge_vertices()
    return mesh


def tube_arc(center: np.ndarray, major: float, minor: float, end_x: float, n_arc: int, n_ring: int) -> trimesh.Trimesh:
    """Closed tube of radius ``minor`` along a circular arc in the x-z plane around ``center`` that bulges towards +x
    and ends (capped) where the arc reaches ``x = end_x``."""
    phi_end = float(np.arccos(np.clip((end_x - center[0]) / major, -1.0, 1.0)))
    phi = np.linspace(-phi_end, phi_end, n_arc)  # [A]
    theta = np.linspace(0.0, 2.0 * np.pi, n_ring, endpoint=False)  # [B]
    spine = center + major * np.stack([np.cos(phi), np.zeros_like(phi), np.sin(phi)], -1)  # [A, 3]
    radial = np.stack([np.cos(phi), np.zeros_like(phi), np.sin(phi)], -1)  # [A, 3] in-plane outward
    y = np.array([0.0, 1.0, 0.0])
    ring = (np.cos(theta)[None, :, None] * radial[:, None] + np.sin(theta)[None, :, None] * y) * minor
    verts = (spine[:, None] + ring).reshape(-1, 3)  # [A * B, 3]
    a, b = np.meshgrid(np.arange(n_arc - 1), np.arange(n_ring), indexing="ij")
    v00, v01 = a * n_ring + b, a * n_ring + (b + 1) % n_ring
    v10, v11 = v00 + n_ring, v01 + n_ring
    faces = np.concatenate([np.stack([v00, v11, v10], -1), np.stack([v00, v01, v11], -1)]).reshape(-1, 3)
    caps = np.array([spine[0], spine[-1]])
    c0, c1 = len(verts), len(verts) + 1
    ring_ids = np.arange(n_ring)
    cap0 = np.stack([np.full(n_ring, c0), (ring_ids + 1) % n_ring, ring_ids], -1)
    last = (n_arc - 1) * n_ring
    cap1 = np.stack([np.full(n_ring, c1), last + ring_ids, last + (ring_ids + 1) % n_ring], -1)
    return trimesh.Trimesh(np.vstack([verts, caps]), np.vstack([faces, cap0, cap1]), process=True)


def albedo(points: np.ndarray, seed: int, cells: float = 20.0) -> np.ndarray:
    """[N, 3] albedo in [0, 1]: a random 3D grid of saturated colour cells, alternately bright and dark."""
    rng = np.random.default_rng(seed)
    palette = rng.uniform(0.0, 1.0, size=(4096, 3))
    palette = np.where(palette > 0.5, 0.95, 0.08)  # saturated primaries / secondaries
    ijk = np.floor((points + 2.0) * cells).astype(np.int64)
    key = (ijk[:, 0] * 73856093 ^ ijk[:, 1] * 19349663 ^ ijk[:, 2] * 83492791) % 4096
    checker = ((ijk.sum(1) % 2) == 0)[:, None]
    col = palette[key] * np.where(checker, 1.0, 0.55)
    return np.clip(col, 0.02, 1.0)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """[4, 4] OpenCV camera-to-world looking from ``eye`` at ``target`` with world ``up`` pointing up in the image."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    c2w[:3, 3] = eye
    return c2w


def ring(n: int, radius: float, elevation: float, azimuth0: float, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` look-at poses evenly around z with a little seeded jitter in azimuth (+-3 deg) and elevation (+-4 deg)."""
    poses = []
    for i in range(n):
        az = np.radians(azimuth0 + 360.0 * i / n + rng.uniform(-3.0, 3.0))
        el = np.radians(elevation + rng.uniform(-4.0, 4.0))
        eye = radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(look_at(eye, np.zeros(3)))
    return poses


def render(
    scene: o3d.t.geometry.RaycastingScene, K: np.ndarray, c2w: np.ndarray, size: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Lambertian render: uint8 RGB [H, W, 3] over black and uint8 coverage mask [H, W] (supersampled)."""
    s = SUPERSAMPLE
    off = (np.arange(s) + 0.5) / s
    u = (np.arange(size)[:, None] + off[None]).reshape(-1)  # [size * s] sub-pixel coordinates
    uu, vv = np.meshgrid(u, u)
    pix = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3)  # [N, 3]
    d = matvec(c2w[:3, :3] @ np.linalg.inv(K), pix)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.broadcast_to(c2w[:3, 3], d.shape)
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).astype(np.float32)))
    t = hit["t_hit"].numpy().astype(np.float64)
    fg = np.isfinite(t)
    n = hit["primitive_normals"].numpy()[fg].astype(np.float64)
    n *= -np.sign(np.sum(n * d[fg], -1, keepdims=True))  # face the camera (the mug's inside is seen from inside)
    lights = LIGHTS / np.linalg.norm(LIGHTS, axis=1, keepdims=True)
    shade = AMBIENT + matvec(LIGHT_POWER[None], np.clip(matvec(lights, n), 0.0, None))[:, 0]  # [M]
    rgb = np.zeros((len(t), 3))
    rgb[fg] = albedo(o[fg] + t[fg, None] * d[fg], seed) * shade[:, None]
    rgb = rgb.reshape(size, s, size, s, 3).mean((1, 3))
    cover = fg.astype(np.float64).reshape(size, s, size, s).mean((1, 3))
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8), (cover * 255 + 0.5).astype(np.uint8)


def make_demo_scene(cfg: DemoSceneConfig) -> SourceScene:
    """Generate the demo scene (images in memory, world = normalised coordinates, GT mesh with vertex colours)."""
    rng = np.random.default_rng(cfg.seed)
    mesh = mug_mesh()
    mesh.visual.vertex_colors = (albedo(mesh.vertices, cfg.seed) * 255).astype(np.uint8)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    size = cfg.resolution
    K = pinhole_K(cfg.focal * size, cfg.focal * size, 0.5 * size, 0.5 * size)
    train = ring(cfg.n_train, cfg.radius, cfg.elevation, 0.0, rng)
    test = ring(cfg.n_test, cfg.radius, cfg.elevation + TEST_ELEVATION_OFFSET, 180.0 / max(cfg.n_test, 1), rng)
    views = []
    for split, poses in (("train", train), ("test", test)):
        for i, c2w in enumerate(poses):
            rgb, cover = render(rc, K, c2w, size, cfg.seed)
            views.append(SourceView(
                name=f"{split}_{i:03d}", K=K.copy(), c2w=c2w, width=size, height=size, image=rgb, mask=cover, split=split
            ))
    return SourceScene(name="demo", format="demo", root="demo", views=views, to_world=np.eye(4), gt_mesh=mesh)
