"""World-frame results and exports: SH rotation, Gaussians rendered in both frames, meshes, and every export read
back with a real reader (trimesh, open3d, pycolmap, the project's loaders)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from stages.export.mesh import decimate, with_colors
from stages.export.run import ExportConfig, ExportInputs, run_export, write_results
from stages.export.splat import SPLAT_DTYPE
from stages.export.world import gaussians_to_world, mesh_to_world, rotate_sh
from stages.gaussians.model import GaussianModel
from stages.gaussians.ply import read_ply, write_ply
from stages.gaussians.rasterize import rasterize
from stages.gaussians.sh import SH2RGB, eval_sh
from stages.scene.formats import ingp
from stages.scene.model import Scene, View
from stages.scene.normalize import c2w_to_world, transform_points
from stages.sdf.color import ColorModel
from stages.sdf.grid import GridGeometry, sphere_sdf
from stages.sdf.io import SDFVolume, write_sdf_h5
from stages.sdf.model import save_color

CENTRE, RADIUS = np.array([0.1, -0.05, 0.0]), 0.5


def similarity(scale: float, seed: int = 3) -> np.ndarray:
    """[4, 4] x -> scale R x + t with a random rotation R (a reflection when scale < 0) and the object 150 of its
    radii off the world origin (as DTU: 250 mm radius, 600 mm away)."""
    T = np.eye(4)
    T[:3, :3] = scale * Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = abs(scale) * np.array([3.0, -8.0, 146.0])
    return T


def look_at(eye: np.ndarray, target: np.ndarray = np.zeros(3)) -> np.ndarray:
    """[4, 4] OpenCV camera-to-world at ``eye`` looking at ``target``."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    c2w[:3, 3] = eye
    return c2w


def random_gaussians(n: int = 40, seed: int = 0) -> GaussianModel:
    g = torch.Generator().manual_seed(seed)
    return GaussianModel(
        means=(torch.rand(n, 3, generator=g) * 2 - 1) * 0.5,
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.log(torch.rand(n, 3, generator=g) * 0.1 + 0.03),
        opacity_logits=torch.randn(n, generator=g),
        sh0=torch.randn(n, 1, 3, generator=g) * 0.5,
        shN=torch.randn(n, 15, 3, generator=g) * 0.3,
    )


def render(model: GaussianModel, K: np.ndarray, c2w: np.ndarray, size: int) -> dict[str, torch.Tensor]:
    p = {k: v.detach().double() for k, v in model.params.items()}
    out = rasterize(p["means"], p["quats"], torch.exp(p["log_scales"]), torch.sigmoid(p["opacity_logits"]),
                    torch.cat([p["sh0"], p["shN"]], 1), 3, torch.from_numpy(np.linalg.inv(c2w)),
                    torch.from_numpy(K), size, size, background=torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64))
    return {"rgb": out.rgb, "alpha": out.alpha, "depth": out.depth}


@pytest.mark.parametrize("reflect", [False, True])
def test_rotated_sh_gives_the_colour_of_the_rotated_direction(reflect):
    Q = Rotation.random(random_state=5).as_matrix() * (-1 if reflect else 1)
    g = torch.Generator().manual_seed(1)
    sh = torch.randn(20, 16, 3, generator=g, dtype=torch.float64)
    d = torch.nn.functional.normalize(torch.randn(20, 3, generator=g, dtype=torch.float64), dim=-1)
    rotated = rotate_sh(sh, Q)
    torch.testing.assert_close(eval_sh(3, rotated, d @ torch.from_numpy(Q).T), eval_sh(3, sh, d), rtol=0, atol=1e-12)
    torch.testing.assert_close(rotated[:, 0], sh[:, 0])  # the DC term does not turn


@pytest.mark.parametrize("scale", [3.7, 0.02])
def test_world_gaussians_render_like_the_normalised_ones(scale):
    """Normalised model + normalised camera and world model + world camera give the same image (depth x |s|)."""
    model = random_gaussians()
    T = similarity(scale)
    world = gaussians_to_world(model, T)
    K = np.array([[40.0, 0, 16.3], [0, 40.0, 15.8], [0, 0, 1]])
    for eye in ([2.5, 0.4, 0.8], [-1.0, -2.2, 1.5]):
        c2w = look_at(np.array(eye))
        a, b = render(model, K, c2w, 32), render(world, K, c2w_to_world(c2w, T), 32)
        assert a["alpha"].max() > 0.5  # the Gaussians are in view
        # float32 world means, 150 radii off the origin: rounded to ~1e-7 of 150 radii
        torch.testing.assert_close(b["rgb"], a["rgb"], rtol=0, atol=2e-4)
        torch.testing.assert_close(b["alpha"], a["alpha"], rtol=0, atol=2e-4)
        torch.testing.assert_close(b["depth"], a["depth"] * abs(scale), rtol=1e-4, atol=1e-4 * abs(scale))


@pytest.mark.parametrize("scale", [250.0, -2.0])
def test_world_mesh_vertices_and_normals(scale):
    mesh = trimesh.creation.icosphere(3, radius=RADIUS).apply_translation(CENTRE)
    T = similarity(scale)
    world = mesh_to_world(mesh, T)
    centre = transform_points(T, CENTRE[None])[0]
    np.testing.assert_allclose(world.vertices, transform_points(T, mesh.vertices), atol=1e-9 * abs(scale))
    radial = (world.vertices - centre) / np.linalg.norm(world.vertices - centre, axis=1, keepdims=True)
    assert (np.sum(world.vertex_normals * radial, axis=1) > 0.99).all()  # still outward, unit
    assert (np.sum(world.face_normals * radial[world.faces[:, 0]], axis=1) > 0.9).all()  # winding agrees


def tiny_scene(root: Path, to_world: np.ndarray) -> Scene:
    """A prepared scene of 3 views (2 train, 1 test) around the origin, with images and masks."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    views = []
    K = np.array([[30.0, 0, 12.5], [0, 31.0, 11.5], [0, 0, 1]])
    for i, eye in enumerate(([2.0, 0.0, 0.5], [0.0, 2.0, 0.5], [-1.4, -1.4, 0.6])):
        name = f"{i:03d}"
        img = np.full((24, 26, 3), 40 * i, np.uint8)
        cv2.imwrite(str(root / "images" / f"{name}.png"), img)
        cv2.imwrite(str(root / "masks" / f"{name}.png"), np.full((24, 26), 255, np.uint8))
        views.append(View(name, K, look_at(np.array(eye)), 26, 24, root / "images" / f"{name}.png",
                          mask=root / "masks" / f"{name}.png", split="test" if i == 2 else "train"))
    scene = Scene("tiny", root, views, np.array([[-1.0] * 3, [1.0] * 3]), to_world=to_world)
    scene.save()
    return scene


def tiny_sdf(root: Path) -> Path:
    """``sdf.h5`` of a sphere whose feature grid holds (4x, 4y, 4z, 0) and a ``color.pt`` whose net outputs
    sigmoid(features[:3]) (DVGO's diffuse shortcut, zero last layer): the colour at p is sigmoid(4 p)."""
    root.mkdir(parents=True)
    geom = GridGeometry.from_bbox(np.array([[-1.0] * 3, [1.0] * 3]), 32)
    pts = geom.points(dtype=torch.float64).numpy().reshape(*geom.shape, 3)
    features = np.concatenate([4 * pts, np.zeros((*geom.shape, 1))], -1).astype(np.float32)
    sdf = sphere_sdf(geom, CENTRE, RADIUS).numpy()
    write_sdf_h5(root / "sdf.h5", SDFVolume(geom, sdf, features=features, inv_s=50.0), "fine", {})
    save_color(root / "color.pt", ColorModel("dual", 4, 8, 1, 0, diffuse=True, view_dependent=True))
    trimesh.creation.icosphere(4, radius=RADIUS).apply_translation(CENTRE).export(root / "mesh.ply")
    return root / "sdf.h5"


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("export")
    T = similarity(4.0)
    scene = tiny_scene(root / "scene", T)
    sdf_h5 = tiny_sdf(root / "fine")
    gaussians = write_ply(root / "gaussians.ply", random_gaussians())
    inputs = ExportInputs(scene_dir=scene.root, mesh=sdf_h5.with_name("mesh.ply"), gaussians=gaussians, sdf_h5=sdf_h5)
    result = run_export(inputs, ExportConfig(decimate=1000), root / "out")
    return {"scene": scene, "T": T, "inputs": inputs, "result": result, "out": root / "out", "root": root}


def expected_colors(world_vertices: np.ndarray, T: np.ndarray) -> np.ndarray:
    """[V, 3] uint8 colour of the tiny SDF's net at world vertices: sigmoid(4 p) at the normalised point p."""
    p = transform_points(np.linalg.inv(T), world_vertices)
    return np.round(255 / (1 + np.exp(-4 * p))).astype(np.uint8)


def test_export_meshes_read_back_with_trimesh_and_open3d(exported):
    out, T = exported["out"], exported["T"]
    ply = trimesh.load(out / "mesh.ply", process=False)
    assert 600 <= len(ply.faces) <= 1000 < 5120  # decimated from the icosphere's 5120 faces
    world_centre = transform_points(T, CENTRE[None])[0]
    r = np.linalg.norm(ply.vertices - world_centre, axis=1)
    np.testing.assert_allclose(r, 4.0 * RADIUS, rtol=0.02)  # in world units, on the world sphere
    colors = ply.visual.vertex_colors[:, :3]
    assert np.abs(colors.astype(int) - expected_colors(ply.vertices, T)).max() <= 2
    assert colors.std(0).min() > 20  # the colours vary over the sphere
    for fmt in ("obj", "glb"):
        other = trimesh.load(out / f"mesh.{fmt}", force="mesh", process=False)
        assert len(other.faces) == len(ply.faces)
        np.testing.assert_allclose(other.vertices, ply.vertices, atol=1e-4)
        assert np.abs(other.visual.vertex_colors[:, :3].astype(int) - colors.astype(int)).max() <= 1
    o3 = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    np.testing.assert_allclose(np.asarray(o3.vertices), ply.vertices, atol=1e-4)
    np.testing.assert_allclose(np.asarray(o3.vertex_colors) * 255, colors, atol=0.51)
    radial = (ply.vertices - world_centre) / r[:, None]
    assert (np.sum(np.asarray(o3.vertex_normals) * radial, axis=1) > 0.95).all()


def test_export_splats_read_back(exported):
    out, T = exported["out"], exported["T"]
    expect = gaussians_to_world(read_ply(exported["inputs"].gaussians), T)
    ours = read_ply(out / "splat.ply")
    for name, value in expect.params.items():
        torch.testing.assert_close(ours.params[name], value.detach(), msg=name)
    pcd = o3d.t.io.read_point_cloud(str(out / "splat.ply"))  # open3d's own 3DGS PLY reader
    np.testing.assert_allclose(pcd.point.positions.numpy(), expect.means.detach().numpy(), rtol=1e-6, atol=1e-4)
    rows = np.fromfile(out / "splat.splat", dtype=SPLAT_DTYPE)
    assert len(rows) == len(expect) and (out / "splat.splat").stat().st_size == 32 * len(expect)
    importance = np.prod(rows["scale"], axis=1) * rows["color"][:, 3]
    assert (np.diff(importance.astype(np.float64)) <= 1e-3 * importance.max()).all()  # most important first
    order = [int(np.argmin(np.linalg.norm(expect.means.detach().numpy() - p, axis=1))) for p in rows["position"]]
    assert sorted(order) == list(range(len(expect)))
    np.testing.assert_allclose(rows["scale"], expect.scales.detach().numpy()[order], rtol=1e-5)
    rgb = SH2RGB(expect.params["sh0"][:, 0]).detach().numpy()[order].clip(0, 1) * 255
    assert np.abs(rows["color"][:, :3] - rgb).max() <= 1.0
    assert np.abs(rows["color"][:, 3] - expect.opacities.detach().numpy()[order] * 255).max() <= 1.0
    q = (rows["rotation"].astype(np.float64) - 128) / 128
    dots = np.abs(np.sum(q / np.linalg.norm(q, axis=1, keepdims=True) * expect.quats.detach().numpy()[order], 1))
    assert dots.min() > 0.99  # the same rotation (up to sign) after 8-bit quantisation


def test_export_cameras_read_back_with_pycolmap_and_the_nerfstudio_loader(exported):
    out, scene = exported["out"], exported["scene"]
    world = {v.name: (v.K, c2w_to_world(v.c2w, scene.to_world)) for v in scene.views}
    rec = pycolmap.Reconstruction(str(out / "cameras" / "sparse" / "0"))
    assert rec.num_images() == 3 and rec.num_points3D() == 0
    for image in rec.images.values():
        K, c2w = world[Path(image.name).stem]
        np.testing.assert_allclose(image.projection_center(), c2w[:3, 3], atol=1e-6)
        np.testing.assert_allclose(rec.cameras[image.camera_id].calibration_matrix(), K, atol=1e-9)
        assert (out / "cameras" / "images" / image.name).exists()
    src = ingp.load(out / "cameras")  # the project's own nerfstudio / instant-ngp loader
    assert sorted(v.name for v in src.views) == sorted(world)
    for v in src.views:
        K, c2w = world[v.name]
        np.testing.assert_allclose(v.c2w, c2w, atol=1e-9)
        np.testing.assert_allclose(v.K, K, atol=1e-9)
    meta = json.loads((out / "cameras" / "transforms.json").read_text())
    assert meta["test_filenames"] == ["images/002.png"] and len(meta["train_filenames"]) == 2
    assert all((out / "cameras" / f["mask_path"]).exists() for f in meta["frames"])
    transform = json.loads((out / "transform.json").read_text())
    np.testing.assert_allclose(transform["to_world"], scene.to_world)
    assert transform["scale"] == pytest.approx(4.0)
    for cam in transform["cameras"]:
        np.testing.assert_allclose(cam["c2w"], world[cam["name"]][1], atol=1e-9)
    expected = {"mesh.ply", "mesh.obj", "mesh.glb", "splat.ply", "splat.splat", "transform.json",
                "cameras/images/000.png"}
    assert expected <= set(exported["result"].files)


def test_write_results_is_in_the_world_frame(exported):
    out, T, inputs = exported["root"] / "result", exported["T"], exported["inputs"]
    out.mkdir()
    write_results(inputs, out)
    stage_mesh = trimesh.load(inputs.mesh, process=False)
    mesh = trimesh.load(out / "mesh.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, transform_points(T, stage_mesh.vertices), atol=1e-4)
    g = read_ply(out / "gaussians.ply")
    torch.testing.assert_close(g.means, gaussians_to_world(read_ply(inputs.gaussians), T).means.detach())
    assert json.loads((out / "transform.json").read_text())["scale"] == pytest.approx(4.0)


def test_decimate_keeps_the_shape():
    mesh = trimesh.creation.icosphere(4, radius=RADIUS)
    small = decimate(mesh, 500)
    assert 400 <= len(small.faces) <= 500 and small.is_watertight
    np.testing.assert_allclose(np.linalg.norm(small.vertices, axis=1), RADIUS, rtol=0.03)
    assert decimate(mesh, 10**6) is mesh


def test_decimate_carries_vertex_colors():
    mesh = trimesh.creation.icosphere(4, radius=RADIUS)
    small = decimate(with_colors(mesh, (mesh.vertices / RADIUS + 1) / 2), 500)  # colour = position on the sphere
    expected = (small.vertices / np.linalg.norm(small.vertices, axis=1, keepdims=True) + 1) / 2
    assert small.visual.kind == "vertex"
    np.testing.assert_allclose(small.visual.vertex_colors[:, :3] / 255, expected, atol=0.05)
