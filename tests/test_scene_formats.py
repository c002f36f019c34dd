"""Round trips through every source format: a small demo scene written by ``stages.scene.writers`` loads back to the
same cameras, images, masks, normal priors and ground-truth mesh; distorted cameras are undistorted correctly."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from stages.common import InputError
from stages.scene.config import DemoSceneConfig, SceneConfig
from stages.scene.demo import look_at
from stages.scene.model import Scene
from stages.scene.normalize import c2w_to_world, transform_points
from stages.scene.prepare import run_prepare_scene
from stages.scene.writers import write_colmap, write_scene

DEMO = DemoSceneConfig(resolution=40, n_train=4, n_test=3, seed=3)


def prepare(source, out: Path, **cfg) -> Scene:
    cfg.setdefault("holdout_every", 0)  # the loaders' own splits; the hold-out rule has its tests in test_scene.py
    out.mkdir(parents=True)
    run_prepare_scene(source, SceneConfig(**cfg), DEMO, out)
    return Scene.load(out)


@pytest.fixture(scope="module")
def scene_a(tmp_path_factory) -> Scene:
    """Demo scene with a non-trivial world frame (rotation, scale 2.5, offset) and random normal priors."""
    root = tmp_path_factory.mktemp("a")
    scene = prepare("demo", root / "scene")
    T = np.eye(4)
    T[:3, :3] = 2.5 * Rotation.from_euler("xyz", [20, -30, 50], degrees=True).as_matrix()
    T[:3, 3] = [3.0, -1.0, 7.0]
    scene.to_world = T
    rng = np.random.default_rng(0)
    (scene.root / "normals").mkdir()
    for v in scene.views:
        n = rng.normal(size=(v.height, v.width, 3)).astype(np.float32)
        v.normal = scene.root / "normals" / f"{v.name}.npy"
        np.save(v.normal, n / np.linalg.norm(n, axis=-1, keepdims=True))
    scene.save()
    return Scene.load(scene.root)


def matched(a: Scene, b: Scene, fmt: str) -> list[tuple]:
    """Pairs (view of a, view of b). DTU renames views to 000000... in train-then-test order."""
    if fmt == "dtu":
        return list(zip(a.train_views + a.test_views, sorted(b.views, key=lambda v: v.name)))
    by_name = {v.name: v for v in b.views}
    return [(v, by_name[v.name]) for v in a.views]


@pytest.mark.parametrize("fmt", ["dtu", "mobilebrick", "blender", "ingp", "llff", "colmap", "colmap_bin"])
def test_round_trip(scene_a: Scene, tmp_path: Path, fmt: str) -> None:
    src = tmp_path / "src"
    if fmt == "colmap_bin":
        write_colmap(scene_a, src, binary=True)
        assert (src / "sparse" / "0" / "cameras.bin").is_file()
    else:
        write_scene(scene_a, src, fmt)
    b = prepare(src, tmp_path / "out")
    assert len(b.views) == len(scene_a.views)
    if fmt == "blender":  # the format's own split survives
        assert {v.name for v in b.test_views} == {v.name for v in scene_a.test_views}
    gt_a = trimesh.load(scene_a.gt_mesh, process=False)
    world = transform_points(scene_a.to_world, np.asarray(gt_a.vertices))  # [N, 3]
    in_b = transform_points(np.linalg.inv(b.to_world), world)
    for va, vb in matched(scene_a, b, fmt):
        ua, za = va.project(np.asarray(gt_a.vertices))
        ub, zb = vb.project(in_b)
        assert np.abs(ua - ub).max() < 0.5, (fmt, va.name)
        assert np.allclose(za * scene_a.scale, zb * b.scale, rtol=1e-6)  # same metric depth
        assert np.abs(va.load_rgb() - vb.load_rgb()).mean() < 0.02  # only soft mask edges differ
        assert (va.load_mask() == vb.load_mask()).mean() > 0.99
        assert np.allclose(va.load_normal(), vb.load_normal(), atol=1e-6)
    # the GT mesh comes back in b's normalised frame, inside b's (conservative) bbox and the unit sphere
    gt_b = trimesh.load(b.gt_mesh, process=False)
    assert np.allclose(gt_b.vertices, in_b, atol=1e-6)
    assert np.all(gt_b.vertices >= b.bbox[0] - 1e-6) and np.all(gt_b.vertices <= b.bbox[1] + 1e-6)
    assert np.linalg.norm(gt_b.vertices, axis=1).max() < 1.0


def test_colmap_without_masks_uses_sparse_points(scene_a: Scene, tmp_path: Path) -> None:
    write_colmap(scene_a, tmp_path / "src")
    for m in (tmp_path / "src" / "masks").iterdir():
        m.unlink()
    (tmp_path / "src" / "masks").rmdir()
    out = tmp_path / "out"
    out.mkdir()
    result = run_prepare_scene(tmp_path / "src", SceneConfig(), DEMO, out)
    assert result.normalisation == "sparse_points" and not result.has_masks
    b = Scene.load(out)
    gt = trimesh.load(b.gt_mesh, process=False)
    assert np.linalg.norm(gt.vertices, axis=1).max() < 1.05
    assert b.background is None


def test_ingp_camera_rig_and_aabb(scene_a: Scene, tmp_path: Path) -> None:
    """Without masks, ingp normalises from the rig, or from 'aabb' when given."""
    src = write_scene(scene_a, tmp_path / "src", "ingp")
    for p in (src / "images").iterdir():  # drop alpha
        cv2.imwrite(str(p), cv2.imread(str(p), cv2.IMREAD_COLOR))
    gt_world = trimesh.load(src / "gt_mesh.ply", process=False).vertices
    b = prepare(src, tmp_path / "rig")
    assert np.linalg.norm(transform_points(np.linalg.inv(b.to_world), gt_world), axis=1).max() < 1.0
    data = json.loads((src / "transforms.json").read_text())
    data["aabb"] = [gt_world.min(0).tolist(), gt_world.max(0).tolist()]
    (src / "transforms.json").write_text(json.dumps(data))
    b = prepare(src, tmp_path / "aabb")
    inside = transform_points(np.linalg.inv(b.to_world), gt_world)
    assert np.linalg.norm(inside, axis=1).max() <= 1.0 / 1.1 + 1e-6  # the padded aabb is inscribed in the sphere
    assert np.allclose(inside.min(0), b.bbox[0] + 0.05 * (b.bbox[1] - b.bbox[0]) / 1.1, atol=1e-6)


def blob_image(uv: np.ndarray, w: int, h: int, sigma: float = 1.2) -> np.ndarray:
    """uint8 RGB image with Gaussian dots centred at continuous pixel positions uv [N, 2] (centres at +0.5)."""
    x, y = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    img = np.zeros((h, w))
    for u, v in uv:
        img += np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))
    return np.repeat((np.clip(img, 0, 1) * 255).astype(np.uint8)[..., None], 3, 2)


def blob_centres(img: np.ndarray) -> np.ndarray:
    """[N, 2] intensity-weighted centroids (centres at +0.5) of the connected bright blobs of an image."""
    g = img[..., 0].astype(np.float64)
    n, labels = cv2.connectedComponents((g > 20).astype(np.uint8))
    y, x = np.mgrid[: g.shape[0], : g.shape[1]] + 0.5
    return np.array([[(x * g)[labels == i].sum(), (y * g)[labels == i].sum()] / g[labels == i].sum()
                     for i in range(1, n)])


@pytest.mark.parametrize("fmt", ["ingp", "colmap"])
def test_distortion_is_undone(tmp_path: Path, fmt: str) -> None:
    """Dots drawn at the *distorted* projections of 3D points land at their pinhole projections after loading."""
    w, h = 160, 120
    K = np.array([[150.0, 0, 81.3], [0, 152.0, 59.1], [0, 0, 1]])
    dist = np.array([-0.12, 0.03, 0.002, -0.001])
    grid = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.35, 0.35, 4)), -1).reshape(-1, 2)
    pts = np.concatenate([grid, np.zeros((len(grid), 1))], 1)  # [20, 3] a plane at z = 0
    src = tmp_path / "src"
    (src / "images").mkdir(parents=True)
    poses = []
    for i, yaw in enumerate((-0.1, 0.1)):
        R = Rotation.from_euler("y", yaw).as_matrix()
        c2w = np.eye(4)
        c2w[:3, :3] = R
        c2w[:3, 3] = -R @ np.array([0.0, 0.0, 1.5])  # camera looks at the plane from 1.5 away
        K_cv = K.copy()
        K_cv[:2, 2] -= 0.5
        w2c = np.linalg.inv(c2w)
        uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3], K_cv, dist)
        img = blob_image(uv[:, 0] + 0.5, w, h)
        cv2.imwrite(str(src / "images" / f"{i}.png"), img)
        poses.append(c2w)
    if fmt == "ingp":
        frames = [{"file_path": f"images/{i}.png", "transform_matrix": (c @ np.diag([1, -1, -1, 1])).tolist()}
                  for i, c in enumerate(poses)]
        meta = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": w, "h": h,
                "k1": dist[0], "k2": dist[1], "p1": dist[2], "p2": dist[3], "frames": frames}
        (src / "transforms.json").write_text(json.dumps(meta))
    else:
        model = src / "sparse" / "0"
        model.mkdir(parents=True)
        params = " ".join(map(str, [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist]))
        (model / "cameras.txt").write_text(f"1 OPENCV {w} {h} {params}\n")
        lines = []
        for i, c in enumerate(poses):
            w2c = np.linalg.inv(c)
            qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
            lines.append(f"{i + 1} {qw} {qx} {qy} {qz} {' '.join(map(str, w2c[:3, 3]))} 1 {i}.png\n")
        (model / "images.txt").write_text("\n".join(lines) + "\n")
        (model / "points3D.txt").write_text("")
    b = prepare(src, tmp_path / "out")
    for view in b.views:
        assert np.allclose(view.K, K)
        expect, _ = view.project(transform_points(np.linalg.inv(b.to_world), pts))
        found = blob_centres((view.load_rgb() * 255).astype(np.uint8))
        assert len(found) == len(pts)
        err = np.linalg.norm(found[:, None] - expect[None], axis=-1).min(1)  # [N] nearest expected dot
        assert err.max() < 0.5, err.max()


def test_unsupported_colmap_model(tmp_path: Path) -> None:
    model = tmp_path / "src" / "sparse" / "0"
    model.mkdir(parents=True)
    (tmp_path / "src" / "images").mkdir()
    cv2.imwrite(str(tmp_path / "src" / "images" / "a.png"), np.zeros((20, 30, 3), np.uint8))
    (model / "cameras.txt").write_text("1 OPENCV_FISHEYE 30 20 20 20 15 10 0.1 0 0 0\n")
    (model / "images.txt").write_text("1 1 0 0 0 0 0 1 1 a.png\n\n")
    (model / "points3D.txt").write_text("")
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError, match="OPENCV_FISHEYE") as e:
        run_prepare_scene(tmp_path / "src", SceneConfig(), DEMO, out)
    assert "cameras.txt" in str(e.value)
    assert not any(out.iterdir())


def test_dtu_conventions_independent_of_writers(tmp_path: Path) -> None:
    """NeuS puts pixel centres on integers: our projection is the world_mat projection + 0.5; scale_mat normalises."""
    src = tmp_path / "src"
    (src / "image").mkdir(parents=True)
    K = np.array([[100.0, 0, 31.0], [0, 110.0, 22.0], [0, 0, 1]])
    S = np.diag([2.0, 2.0, 2.0, 1.0])
    S[:3, 3] = [1.0, 2.0, 3.0]
    cams = {}
    for i, yaw in enumerate((-0.2, 0.0, 0.2)):
        R = Rotation.from_euler("y", yaw).as_matrix()
        w2c = np.eye(4)
        w2c[:3, :3] = R
        w2c[:3, 3] = -R @ np.array([1.0, 2.0, -3.0])  # camera centre (1, 2, -3), looking towards +z
        P = np.eye(4)
        P[:3] = K @ w2c[:3]
        cams[f"world_mat_{i}"], cams[f"scale_mat_{i}"] = P, S
        cv2.imwrite(str(src / "image" / f"{i:03d}.png"), np.zeros((45, 62, 3), np.uint8))
    np.savez(src / "cameras_sphere.npz", **cams)
    scene = prepare(src, tmp_path / "out")
    assert np.allclose(scene.to_world, S)
    x_norm = np.random.default_rng(0).uniform(-0.5, 0.5, (20, 3))
    x_world = transform_points(S, x_norm)
    for view in scene.views:  # the view named 000 is world_mat_0 (the split puts view 0 last: held out)
        uvw = np.c_[x_world, np.ones(20)] @ cams[f"world_mat_{int(view.name)}"][:3].T
        assert np.allclose(view.project(x_norm)[0], uvw[:, :2] / uvw[:, 2:] + 0.5)


def test_blender_conventions_independent_of_writers(tmp_path: Path) -> None:
    """OpenGL camera (x right, y up, looking down -z), principal point at the image centre, focal from the angle."""
    src = tmp_path / "src"
    (src / "train").mkdir(parents=True)
    w, h = 40, 30
    second = np.eye(4)
    second[0, 3] = 0.5  # a second view (two training views are the minimum), beside the first
    frames = []
    for i, pose in enumerate((np.eye(4), second)):
        cv2.imwrite(str(src / "train" / f"r_{i}.png"), np.zeros((h, w, 4), np.uint8))
        frames.append({"file_path": f"./train/r_{i}", "transform_matrix": pose.tolist()})
    (src / "transforms_train.json").write_text(json.dumps({"camera_angle_x": 2 * np.arctan(0.5), "frames": frames}))
    scene = prepare(src, tmp_path / "out", background="none")
    view = scene.views[0]
    assert np.allclose(view.K, [[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]])
    pts = transform_points(np.linalg.inv(scene.to_world), np.array([[0, 0, -2.0], [1, 0, -2], [0, 1, -2]]))
    uv, z = view.project(pts)
    assert np.all(z > 0)
    assert np.allclose(uv[0], [w / 2, h / 2]) and uv[1, 0] > w / 2 and uv[2, 1] < h / 2
    assert np.allclose(uv[1, 0] - w / 2, 0.5 * w)  # 1 / 2 to the right at f = w


def test_ingp_scale_offset_bounds(scene_a: Scene, tmp_path: Path) -> None:
    """instant-ngp's scale / offset: the object lies in [0, 1]^3 after p * scale + offset."""
    src = write_scene(scene_a, tmp_path / "src", "ingp")
    for p in (src / "images").iterdir():
        cv2.imwrite(str(p), cv2.imread(str(p), cv2.IMREAD_COLOR))
    data = json.loads((src / "transforms.json").read_text())
    data.update(scale=0.1, offset=[0.5, 0.4, 0.3])
    (src / "transforms.json").write_text(json.dumps(data))
    out = tmp_path / "out"
    out.mkdir()
    result = run_prepare_scene(src, SceneConfig(), DEMO, out)
    b = Scene.load(out)
    assert result.normalisation == "format_bounds"
    assert np.allclose(b.to_world[:3, 3], (np.array([0.5, 0.5, 0.5]) - [0.5, 0.4, 0.3]) / 0.1)
    assert np.isclose(b.scale, 0.5 * np.sqrt(3) * 10 * 1.1)


def world_cameras(scene: Scene) -> list[np.ndarray]:
    return [c2w_to_world(v.c2w, scene.to_world) for v in scene.views]


def right_of(c2w: np.ndarray) -> np.ndarray:
    """The horizontal direction to the right of an upright camera looking along its z axis (world z up)."""
    r = np.cross(c2w[:3, 2], [0.0, 0.0, 1.0])
    return r / np.linalg.norm(r)


def test_llff_conventions_independent_of_writers(tmp_path: Path) -> None:
    """Cameras known in OpenCV axes, encoded as LLFF [down, right, back | t | hwf] rows for full-resolution 160x120
    images stored only as images_4/ (40x30): loading recovers the poses, the focal scaled by 1/4 and the masks."""
    src = tmp_path / "src"
    (src / "images_4").mkdir(parents=True)
    (src / "masks").mkdir()
    H, W, f = 120, 160, 200.0
    eyes = [np.array([3.0, 0.0, 1.0]), np.array([0.0, 3.0, 1.5]), np.array([-2.0, -2.0, 0.5])]
    poses = [look_at(e, np.array([0.0, 0.0, 0.3])) for e in eyes]
    rows = []
    for i, c2w in enumerate(poses):
        down, right, back = c2w[:3, 1], c2w[:3, 0], -c2w[:3, 2]
        P = np.stack([down, right, back, c2w[:3, 3], [H, W, f]], 1)  # [3, 5]
        rows.append(np.concatenate([P.ravel(), [0.5, 6.0]]))
        cv2.imwrite(str(src / "images_4" / f"IMG_{i}.JPG"), np.full((30, 40, 3), 40 * i, np.uint8))
        mask = np.zeros((30, 40), np.uint8)
        mask[10:20, 15:25] = 255
        cv2.imwrite(str(src / "masks" / f"IMG_{i}.png"), mask)
    np.save(src / "poses_bounds.npy", np.array(rows))
    (src / "sparse" / "0").mkdir(parents=True)  # LLFF folders ship the COLMAP model too: poses_bounds.npy wins
    (src / "sparse" / "0" / "cameras.txt").write_text("")
    scene = prepare(src, tmp_path / "out", background="none")
    assert scene.format == "llff" and [v.name for v in scene.views] == ["IMG_0", "IMG_1", "IMG_2"]
    for view, c2w, got in zip(scene.views, poses, world_cameras(scene)):
        assert np.allclose(got, c2w, atol=1e-9)
        assert np.allclose(view.K, [[50, 0, 20], [0, 50, 15], [0, 0, 1]])
        assert view.load_mask()[15, 20] and not view.load_mask()[0, 0]
        # semantics without the encoding: a point ahead lands at the centre, right of it to the right, down below
        pts = c2w[:3, 3] + np.stack([2 * c2w[:3, 2], 2 * c2w[:3, 2] + 0.1 * right_of(c2w),
                                     2 * c2w[:3, 2] + 0.1 * np.array([0, 0, -1.0])])
        uv, z = view.project(transform_points(np.linalg.inv(scene.to_world), pts))
        assert np.all(z > 0) and np.allclose(uv[0], [20, 15]) and uv[1, 0] > 20 and uv[2, 1] > 15


def test_mobilebrick_layout_independent_of_writers(tmp_path: Path) -> None:
    """A sequence as the dataset ships it: .jpg images, OpenCV K (pixel centres on integers) and camera-to-world
    poses as text, masks, mesh/gt_mesh.ply in metres, plus files the loader ignores; the GT mesh reaches the
    prepared scene (Evaluate's ground truth) in the normalised frame."""
    src = tmp_path / "seq"
    for sub in ("image", "intrinsic", "pose", "mask", "mesh", "arkit_depth"):
        (src / sub).mkdir(parents=True)
    K = np.array([[45.0, 0, 19.5], [0, 46.0, 14.5], [0, 0, 1]])
    box = trimesh.creation.box(extents=(0.1, 0.08, 0.05))  # a 10 cm brick at the origin
    box.export(src / "mesh" / "gt_mesh.ply")
    poses = [look_at(np.array([0.4 * np.cos(a), 0.4 * np.sin(a), 0.2]), np.zeros(3)) for a in (0.0, 0.7, 1.4)]
    for i, c2w in enumerate(poses):
        name = f"{i:06d}"
        cv2.imwrite(str(src / "image" / f"{name}.jpg"), np.full((30, 40, 3), 128, np.uint8))
        np.savetxt(src / "intrinsic" / f"{name}.txt", K)
        np.savetxt(src / "pose" / f"{name}.txt", c2w)
        w2c = np.linalg.inv(c2w)
        uv = (box.vertices @ w2c[:3, :3].T + w2c[:3, 3]) @ K.T
        uv = uv[:, :2] / uv[:, 2:]  # OpenCV pixels (centres on integers)
        mask = np.zeros((30, 40), np.uint8)
        cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv).astype(np.int32)), 255)
        cv2.imwrite(str(src / "mask" / f"{name}.png"), mask)
        cv2.imwrite(str(src / "arkit_depth" / f"{name}.png"), np.zeros((30, 40), np.uint16))
    np.savez(src / "cameras.npz", world_mat_0=np.eye(4))  # NeuS-format copy of the cameras: not read
    scene = prepare(src, tmp_path / "out")
    assert scene.format == "mobilebrick" and len(scene.views) == 3
    for view, c2w, got in zip(scene.views, poses, world_cameras(scene)):
        assert np.allclose(got, c2w, atol=1e-9)
        assert np.allclose(view.K, K + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    gt = trimesh.load(scene.gt_mesh, process=False)
    assert np.allclose(transform_points(scene.to_world, np.asarray(gt.vertices)), box.vertices, atol=1e-9)
    assert np.linalg.norm(gt.vertices, axis=1).max() < 1.0


def test_mobilebrick_preset_names_the_format() -> None:
    from pipeline.config import load_config

    cfg = load_config(str(Path(__file__).resolve().parent.parent / "configs" / "mobilebrick.yaml"))
    assert cfg["scene"]["format"] == "mobilebrick" and cfg["scene"]["n_train"] == 10


@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_nerfstudio_extras(scene_a: Scene, tmp_path: Path, scale: float) -> None:
    """nerfstudio's applied_transform (original -> saved coordinates) is undone, so the world frame is the original
    one; mask_path gives the masks; depth_file_path is copied into the prepared scene and recorded."""
    plain = write_scene(scene_a, tmp_path / "plain", "ingp")
    for p in (plain / "images").iterdir():  # drop alpha: the masks come from mask_path only
        cv2.imwrite(str(p), cv2.imread(str(p), cv2.IMREAD_COLOR))
    A = np.eye(4)
    A[:3, :3] = scale * np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])  # nerfstudio's legacy COLMAP transform
    A[:3, 3] = [0.3, -0.2, 0.5]
    ns = tmp_path / "ns"
    shutil.copytree(plain, ns)
    (ns / "segm").mkdir()
    (ns / "depth").mkdir()
    data = json.loads((ns / "transforms.json").read_text())
    for fr, view in zip(data["frames"], scene_a.train_views + scene_a.test_views):
        saved = A @ np.array(fr["transform_matrix"])  # the frame's camera in the saved coordinates ...
        saved[:3, :3] /= scale  # ... with a rotation as its orientation
        fr["transform_matrix"] = saved.tolist()
        shutil.copyfile(view.mask, ns / "segm" / f"{view.name}.png")
        fr["mask_path"] = f"segm/{view.name}.png"
        np.save(ns / "depth" / f"{view.name}.npy", np.full((view.height, view.width), 1000 + len(fr), np.uint16))
        fr["depth_file_path"] = f"depth/{view.name}.npy"
    data["applied_transform"] = A[:3].tolist()
    (ns / "transforms.json").write_text(json.dumps(data))
    a, b = prepare(plain, tmp_path / "a"), prepare(ns, tmp_path / "b")
    assert not any(v.mask for v in a.views) and all(v.mask for v in b.views)
    assert np.allclose(world_cameras(a), world_cameras(b), atol=1e-9)  # the frame of the data before the transform
    for va, vb in zip(scene_a.train_views + scene_a.test_views, b.train_views + b.test_views):
        assert (va.load_mask() == vb.load_mask()).mean() > 0.99
        assert vb.depth == b.root / "depths" / f"{vb.name}.npy"
        assert np.array_equal(np.load(vb.depth), np.load(ns / "depth" / f"{vb.name}.npy"))
    assert json.loads((b.root / "scene.json").read_text())["views"][0]["depth"].startswith("depths/")
