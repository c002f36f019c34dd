"""Marching cubes + largest-component cleaning on known SDFs; sdf.h5 round trip and errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from stages.common import InputError
from stages.sdf import MeshConfig, run_extract_mesh
from stages.sdf.grid import GridGeometry, sphere_sdf, thin_plate_fairing
from stages.sdf.io import SDFVolume, read_sdf_h5, write_sdf_h5
from stages.sdf.mesh import smoothed_sdf

CENTRE, RADIUS = np.array([0.05, -0.1, 0.02]), 0.5


def sphere_and_blob(tmp_path, blob: bool = True):
    geom = GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), 40)
    sdf = sphere_sdf(geom, CENTRE, RADIUS)
    if blob:
        sdf = torch.minimum(sdf, sphere_sdf(geom, np.array([0.72, 0.72, 0.72]), 0.12))
    path = tmp_path / "sdf.h5"
    write_sdf_h5(path, SDFVolume(geom, sdf.numpy(), features=np.zeros((*geom.shape, 2), np.float32)), "test", {"a": 1})
    return path


def test_sdf_h5_round_trip(tmp_path):
    path = sphere_and_blob(tmp_path)
    vol = read_sdf_h5(path)
    assert vol.sdf.shape == vol.geom.shape and vol.features.shape == (*vol.geom.shape, 2)
    assert vol.hull.all() and vol.stage == "test" and vol.config == {"a": 1}
    idx = np.unravel_index(np.argmin(vol.sdf), vol.sdf.shape)
    assert np.allclose(np.array(vol.geom.origin) + np.array(idx) * vol.geom.voxel_size, CENTRE, atol=vol.geom.voxel_size)


def test_marching_cubes_and_cleaning_keep_the_sphere(tmp_path):
    path = sphere_and_blob(tmp_path)
    out = tmp_path / "mesh"
    out.mkdir()
    res = run_extract_mesh(path, MeshConfig(resolution=64), out)
    assert res.n_components == 2 and res.removed_components == 1 and res.watertight
    mesh = trimesh.load(out / "mesh.ply")
    raw = trimesh.load(out / "mesh_raw.ply")
    assert len(raw.faces) == res.n_faces_raw > len(mesh.faces) == res.n_faces
    r = np.linalg.norm(mesh.vertices - CENTRE, axis=1)
    assert np.abs(r - RADIUS).max() < 0.01
    assert mesh.volume > 0  # outward-facing triangles
    assert abs(mesh.volume - 4 / 3 * np.pi * RADIUS**3) < 0.02


def test_cleaning_can_be_turned_off(tmp_path):
    out = tmp_path / "mesh"
    out.mkdir()
    res = run_extract_mesh(sphere_and_blob(tmp_path), MeshConfig(resolution=32, clean=False), out)
    assert res.n_components == 2 and res.removed_components == 0 and res.n_faces == res.n_faces_raw


def test_empty_level_set_raises(tmp_path):
    geom = GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), 16)
    path = tmp_path / "empty.h5"
    write_sdf_h5(path, SDFVolume(geom, np.ones(geom.shape, np.float32)), "test", {})
    with pytest.raises(InputError, match="no zero level set") as err:
        run_extract_mesh(path, MeshConfig(resolution=16), tmp_path)
    assert "empty.h5" in str(err.value)


def test_missing_sdf_file_raises(tmp_path):
    with pytest.raises(InputError, match="missing"):
        read_sdf_h5(tmp_path / "nope.h5")


@pytest.mark.parametrize("sigma, tau", [(0.0, 0.0), (1.0, 0.0), (1.0, 2.0)])
def test_smoothing_keeps_a_plane_and_damps_voxel_scale_bumps(tmp_path, sigma, tau):
    """mesh.smooth_sigma / fairing_tau: a linear SDF (an oblique wall) keeps its zero level; a sphere with bumps 6
    voxels across comes out with a fifth of their radial scatter after the blur, none after the fairing, and the
    same mean radius."""
    geom = GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), 40)
    pts = geom.points().view(-1, 3).double()
    normal = torch.tensor([0.3, -0.5, 0.81], dtype=torch.float64)
    normal = normal / normal.norm()
    plane = (pts @ normal - 0.1).view(geom.shape).float()
    r = (pts - torch.from_numpy(CENTRE)).norm(dim=1)
    bumps = 0.4 * geom.voxel_size * torch.sin(pts * (2 * np.pi / (6 * geom.voxel_size))).prod(dim=1)
    bumpy = (r - RADIUS + bumps).view(geom.shape).float()
    cfg = MeshConfig(resolution=40, smooth_sigma=sigma, fairing_tau=tau)
    for name, sdf in (("plane", plane), ("bumpy", bumpy)):
        path = tmp_path / f"{name}.h5"
        write_sdf_h5(path, SDFVolume(geom, sdf.numpy()), "test", {})
        out = tmp_path / name
        out.mkdir()
        run_extract_mesh(path, cfg, out)
        v = trimesh.load(out / "mesh.ply").vertices
        if name == "plane":
            inner = np.abs(v).max(axis=1) < 0.8  # away from the box, where the volume is closed
            assert np.abs(v[inner] @ normal.numpy() - 0.1).max() < 2e-4
        else:
            radius = np.linalg.norm(v - CENTRE, axis=1)
            assert abs(radius.mean() - RADIUS) < 0.2 * geom.voxel_size
    scatter = radius.std() / geom.voxel_size  # raw: ~0.13 voxels; marching cubes alone leaves ~0.003
    low, high = {(0.0, 0.0): (0.1, 0.2), (1.0, 0.0): (0.015, 0.04), (1.0, 2.0): (0.0, 0.006)}[(sigma, tau)]
    assert low < scatter < high


def test_thin_plate_fairing_keeps_planes_and_spheres_and_damps_by_wavelength():
    """The exact thin-plate flow: a linear field and a sphere's distance stay (to 0.02 voxels at the border, 0.01 near the sphere),
    a cosine of wavelength 4 voxels is gone, one of 16 voxels keeps exp(-tau (2 - 2 cos(2 pi / 16))^2) of itself."""
    geom = GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), 40)
    h = geom.voxel_size
    pts = geom.points().view(-1, 3).double().numpy()
    linear = (pts @ np.array([0.3, -0.5, 0.81]) - 0.1).reshape(geom.shape)
    assert np.abs(thin_plate_fairing(linear, 2.0) - linear).max() < 0.02 * h
    ball = (np.linalg.norm(pts - CENTRE, axis=1) - RADIUS).reshape(geom.shape)
    near = np.abs(ball) < 3 * h
    assert np.abs(thin_plate_fairing(ball, 2.0) - ball)[near].max() < 0.01 * h  # a blur of 1 voxel: ~0.1
    i = np.arange(geom.shape[0])[:, None, None] * np.ones(geom.shape)
    inner = (slice(10, -10),) * 3
    for wavelength, tau in ((4, 2.0), (16, 2.0), (16, 20.0)):
        wave = np.cos(2 * np.pi * i / wavelength)
        kept = (thin_plate_fairing(wave, tau)[inner] * wave[inner]).sum() / (wave[inner] ** 2).sum()
        assert kept == pytest.approx(np.exp(-tau * (2 - 2 * np.cos(2 * np.pi / wavelength)) ** 2), abs=2e-3)


def test_fairing_does_not_cut_a_thin_rod():
    """A rod 1.5 voxels in radius on a ball: the thin-plate flow alone nearly cuts it (its axis rises to about 0),
    the limited fairing leaves it as the blur does; the ball's surface is faired all the same."""
    geom = GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), 40)
    h = geom.voxel_size
    pts = geom.points().view(-1, 3).double().numpy()
    rho = np.linalg.norm(pts[:, :2], axis=1)
    rod = np.maximum(rho - 1.5 * h, np.abs(pts[:, 2]) - 0.7)  # a capped cylinder along z through grid points
    ball = np.linalg.norm(pts - np.array([0, 0, -0.6]), axis=1) - 0.3
    sdf = np.minimum(rod, ball).reshape(geom.shape).astype(np.float32)
    vol = SDFVolume(geom, sdf)
    axis = ((rho < 1e-6) & (pts[:, 2] > 0) & (pts[:, 2] < 0.6)).reshape(geom.shape)
    blurred = smoothed_sdf(vol, MeshConfig(smooth_sigma=1.0, fairing_tau=0.0))
    faired = smoothed_sdf(vol, MeshConfig(smooth_sigma=1.0, fairing_tau=2.0))
    alone = thin_plate_fairing(sdf, 2.0)
    assert faired[axis].max() < -0.3 * h and np.allclose(faired[axis], blurred[axis], atol=1e-4 * h)
    assert alone[axis].max() > faired[axis].max() + 0.2 * h
    assert np.abs(faired - blurred).max() > 0.05 * h  # it does change the field elsewhere
