"""Marching cubes + largest-component cleaning on known SDFs; sdf.h5 round trip and errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from stages.common import InputError
from stages.sdf import MeshConfig, run_extract_mesh
from stages.sdf.grid import GridGeometry, sphere_sdf
from stages.sdf.io import SDFVolume, read_sdf_h5, write_sdf_h5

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


def test_smoothing_keeps_a_plane_and_damps_voxel_scale_bumps(tmp_path):
    """mesh.smooth_sigma: a linear SDF (an oblique wall) keeps its zero level exactly; a sphere with bumps a few
    voxels across comes out with a fraction of their radial scatter and the same mean radius."""
    geom = GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), 40)
    pts = geom.points().view(-1, 3).double()
    normal = torch.tensor([0.3, -0.5, 0.81], dtype=torch.float64)
    normal = normal / normal.norm()
    plane = (pts @ normal - 0.1).view(geom.shape).float()
    r = (pts - torch.from_numpy(CENTRE)).norm(dim=1)
    bumps = 0.4 * geom.voxel_size * torch.sin(pts * (2 * np.pi / (3 * geom.voxel_size))).prod(dim=1)
    bumpy = (r - RADIUS + bumps).view(geom.shape).float()
    scatter = {}
    for name, sdf in (("plane", plane), ("bumpy", bumpy)):
        path = tmp_path / f"{name}.h5"
        write_sdf_h5(path, SDFVolume(geom, sdf.numpy()), "test", {})
        for sigma in (0.0, 1.0):
            out = tmp_path / f"{name}_{sigma}"
            out.mkdir()
            run_extract_mesh(path, MeshConfig(resolution=40, smooth_sigma=sigma), out)
            v = trimesh.load(out / "mesh.ply").vertices
            if name == "plane":
                inner = np.abs(v).max(axis=1) < 0.8  # away from the box, where the volume is closed
                assert np.abs(v[inner] @ normal.numpy() - 0.1).max() < 1e-4
            else:
                radius = np.linalg.norm(v - CENTRE, axis=1)
                scatter[sigma] = radius.std()
                assert abs(radius.mean() - RADIUS) < 0.2 * geom.voxel_size
    assert scatter[1.0] < 0.1 * scatter[0.0]
