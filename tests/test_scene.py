"""PrepareScene: view selection, downscaling, compositing, the demo generator and the source fingerprint."""
from __future__ import annotations

import hashlib
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh

from stages.common import InputError
from stages.scene.config import DemoSceneConfig, SceneConfig
from stages.scene.demo import make_demo_scene, mug_mesh
from stages.scene.fingerprint import fingerprint_source
from stages.scene.model import Scene
from stages.scene.prepare import holdout_rule, run_prepare_scene, select_views
from stages.scene.writers import write_scene

DEMO = DemoSceneConfig(resolution=33, n_train=4, n_test=3, seed=2)


def prepare(source, out: Path, demo: DemoSceneConfig = DEMO, **cfg) -> Scene:
    out.mkdir(parents=True)
    run_prepare_scene(source, SceneConfig(**cfg), demo, out)
    return Scene.load(out)


@pytest.fixture(scope="module")
def demo_scene(tmp_path_factory) -> Scene:
    return prepare("demo", tmp_path_factory.mktemp("demo") / "scene")


@pytest.fixture(scope="module")
def dtu_src(demo_scene: Scene, tmp_path_factory) -> Path:
    """The demo written as a 7-view DTU folder (no split of its own)."""
    return write_scene(demo_scene, tmp_path_factory.mktemp("dtu") / "src", "dtu")


# -- selection ------------------------------------------------------------------------------------------------------
def test_select_by_list_keeps_order_and_holds_out_the_rest(dtu_src: Path, tmp_path: Path) -> None:
    s = prepare(dtu_src, tmp_path / "out", train_views=(5, 1, 3))
    assert [v.name for v in s.train_views] == ["000005", "000001", "000003"]
    assert [v.name for v in s.test_views] == ["000000", "000002", "000004", "000006"]


def test_select_by_count_is_evenly_spaced(dtu_src: Path, tmp_path: Path) -> None:
    s = prepare(dtu_src, tmp_path / "out", n_train=3, n_test=2)
    assert [v.name for v in s.train_views] == ["000000", "000003", "000006"]
    assert [v.name for v in s.test_views] == ["000001", "000005"]


def test_explicit_test_views_and_all_others_train(dtu_src: Path, tmp_path: Path) -> None:
    s = prepare(dtu_src, tmp_path / "out", test_views=(2, 4))
    assert [v.name for v in s.train_views] == ["000000", "000001", "000003", "000005", "000006"]
    assert [v.name for v in s.test_views] == ["000002", "000004"]


def test_format_split_is_used_by_default() -> None:
    src = make_demo_scene(DEMO)
    train, test = select_views(src, SceneConfig())
    assert [src.views[i].split for i in train] == ["train"] * 4
    assert [src.views[i].split for i in test] == ["test"] * 3
    train, test = select_views(src, SceneConfig(n_train=2, n_test=1))
    assert train == [0, 3] and test == [4]
    train, test = select_views(src, SceneConfig(train_views=(0, 4)))  # a test-split view used for training
    assert train == [0, 4] and test == [5, 6]


def test_no_split_holds_out_every_kth_view_and_never_trains_on_it() -> None:
    src = make_demo_scene(DEMO)
    for v in src.views:  # a format without a test split (DTU, instant-ngp, Blender train only)
        v.split = None
    everything = list(range(len(src.views)))
    assert select_views(src, SceneConfig()) == ([1, 2, 3, 4, 5, 6], [0])  # every 8th of 7 views: view 0
    assert select_views(src, SceneConfig(holdout_every=3)) == ([1, 2, 4, 5], [0, 3, 6])
    assert select_views(src, SceneConfig(holdout_every=0)) == (everything, [])
    assert select_views(src, SceneConfig(test_views=())) == (everything, [])  # explicit: no held-out views
    train, test = select_views(src, SceneConfig(n_train=3))  # a training selection holds out the rest, as before
    assert train == [0, 3, 6] and test == [1, 2, 4, 5]
    assert select_views(src, SceneConfig(holdout_every=3, n_test=2)) == ([1, 2, 4, 5], [0, 6])
    assert holdout_rule(src, SceneConfig()) == "every 8th view (scene.holdout_every=8): no test split"
    assert holdout_rule(src, SceneConfig(holdout_every=2)).startswith("every 2nd view")
    assert holdout_rule(src, SceneConfig(test_views=())) == "none (scene.test_views: [])"
    assert holdout_rule(make_demo_scene(DEMO), SceneConfig()) == "the format's test split"
    two = replace(src, views=src.views[:2])  # holding one out would leave one view to train on: none held out
    assert select_views(two, SceneConfig()) == ([0, 1], [])
    assert holdout_rule(two, SceneConfig()).startswith("none: every 8th view (scene.holdout_every=8) would leave")
    assert select_views(src, SceneConfig(holdout_every=1)) == (everything, [])


def test_prepared_scene_records_and_logs_why_views_are_held_out(dtu_src: Path, tmp_path: Path,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="stages"):
        s = prepare(dtu_src, tmp_path / "out")
    assert [v.name for v in s.test_views] == ["000000"] and "000000" not in {v.name for v in s.train_views}
    assert s.held_out == "every 8th view (scene.holdout_every=8): no test split"
    lines = [r.getMessage() for r in caplog.records if "held out" in r.getMessage()]
    assert lines == [f"{s.name}: 1 of 7 views held out (000000): every 8th view (scene.holdout_every=8): no test split"]
    assert prepare(dtu_src, tmp_path / "none", test_views=()).test_views == []


# -- image encoding -------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def jpeg_src(demo_scene: Scene, tmp_path_factory) -> Path:
    """The demo as a COLMAP folder of JPEG images (masks stay PNG files beside them)."""
    src = write_scene(demo_scene, tmp_path_factory.mktemp("jpeg") / "src", "colmap")
    for png in (src / "images").glob("*.png"):
        cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 90])
        png.unlink()
    images = src / "sparse" / "0" / "images.txt"
    images.write_text(images.read_text().replace(".png", ".jpg"))
    return src


def test_jpeg_stays_jpeg_with_its_bytes_when_nothing_changes(jpeg_src: Path, tmp_path: Path) -> None:
    s = prepare(jpeg_src, tmp_path / "out", background="none")  # masks, but nothing composited on them
    for v in s.views:
        assert v.image.suffix == ".jpg" and v.mask.suffix == ".png"
        assert v.image.read_bytes() == (jpeg_src / "images" / f"{v.name}.jpg").read_bytes()
    assert not list((tmp_path / "out" / "images").glob("*.png"))


def test_jpeg_changed_is_reencoded_as_jpeg(jpeg_src: Path, tmp_path: Path) -> None:
    s = prepare(jpeg_src, tmp_path / "out", background="none", downscale=2)
    for v in s.views:
        source = cv2.imread(str(jpeg_src / "images" / f"{v.name}.jpg")).astype(np.float32)
        expect = cv2.resize(source[:32, :32], (16, 16), interpolation=cv2.INTER_AREA)
        assert v.image.suffix == ".jpg" and np.abs(v.load_rgb() * 255 - expect[..., ::-1]).mean() < 6.0  # JPEG at 16 px
    composited = prepare(jpeg_src, tmp_path / "white")  # composited on white where the masks say background
    assert all(v.image.suffix == ".jpg" for v in composited.views)
    assert composited.views[0].image.read_bytes() != (jpeg_src / "images" / f"{composited.views[0].name}.jpg").read_bytes()


def test_exif_rotated_jpeg_is_rejected_naming_the_file(jpeg_src: Path, tmp_path: Path) -> None:
    """Cameras may be for the stored or the displayed pixels of an EXIF-rotated JPEG: refused, never guessed."""
    from PIL import Image

    src = tmp_path / "src"
    shutil.copytree(jpeg_src, src)
    victim = next((src / "images").glob("*.jpg"))
    with Image.open(victim) as im:
        exif = im.getexif()
        exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
        im.save(victim, exif=exif, quality=95)
    with pytest.raises(InputError, match=f"{victim.name}: EXIF orientation 6"):
        prepare(src, tmp_path / "out", background="none")
    assert not (tmp_path / "out" / "scene.json").exists()


def test_png_sources_stay_png(demo_scene: Scene, dtu_src: Path, tmp_path: Path) -> None:
    assert all(v.image.suffix == ".png" for v in demo_scene.views)
    assert all(v.image.suffix == ".png" for v in prepare(dtu_src, tmp_path / "out").views)


# -- downscaling and compositing ------------------------------------------------------------------------------------
def test_downscale_scales_K_exactly(dtu_src: Path, tmp_path: Path) -> None:
    full = prepare(dtu_src, tmp_path / "full")
    half = prepare(dtu_src, tmp_path / "half", downscale=2)
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (50, 3))
    for a, b in zip(full.views, half.views):
        assert (b.width, b.height) == (a.width // 2, a.height // 2) == (16, 16)  # 33 -> 16, remainder cropped
        assert np.allclose(b.K[:2], a.K[:2] / 2) and np.allclose(b.c2w, a.c2w)
        assert np.allclose(b.project(pts)[0], a.project(pts)[0] / 2)
        assert b.load_rgb().shape == (16, 16, 3) and b.load_mask().shape == (16, 16)
        # area averaging: the half-size image is the 2x2 block mean of the full one
        blocks = a.load_rgb()[:32, :32].reshape(16, 2, 16, 2, 3).mean((1, 3))
        assert np.abs(blocks - b.load_rgb()).max() < 2.5 / 255


@pytest.mark.parametrize("background", ["white", "black", "none"])
def test_background(background: str, tmp_path: Path) -> None:
    s = prepare("demo", tmp_path / "out", background=background)
    v = s.views[0]
    rgb, mask = v.load_rgb(), cv2.imread(str(v.mask), cv2.IMREAD_GRAYSCALE)
    empty = rgb[mask == 0]
    assert len(empty) > 0
    assert np.allclose(empty, {"white": 1.0, "black": 0.0, "none": 0.0}[background])  # the raw demo is over black
    assert s.background == (None if background == "none" else background)


def test_normal_prior_png(dtu_src: Path, tmp_path: Path) -> None:
    """8-bit PNG priors decode as n = rgb / 127.5 - 1 (renormalised)."""
    src = tmp_path / "src"
    shutil.copytree(dtu_src, src)
    (src / "normal").mkdir()
    rgb = np.zeros((33, 33, 3), np.uint8)
    rgb[...] = (128, 128, 255)  # +z, towards the scene
    rgb[:, :10] = (255, 128, 128)  # +x
    for i in range(7):
        cv2.imwrite(str(src / "normal" / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    s = prepare(src, tmp_path / "out")
    n = s.views[0].load_normal()
    assert n.shape == (33, 33, 3) and np.allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-5)
    assert np.allclose(n[5, 20], [0, 0, 1], atol=0.01) and np.allclose(n[5, 3], [1, 0, 0], atol=0.01)


# -- demo -----------------------------------------------------------------------------------------------------------
def digest(scene: Scene) -> str:
    h = hashlib.sha256()
    for v in scene.views:
        h.update(v.image.read_bytes() + v.mask.read_bytes() + v.c2w.tobytes() + v.K.tobytes())
    return h.hexdigest()


def test_demo_is_deterministic(demo_scene: Scene, tmp_path: Path) -> None:
    again = prepare("demo", tmp_path / "again")
    assert digest(again) == digest(demo_scene)
    other = prepare("demo", tmp_path / "other", demo=replace(DEMO, seed=5))
    assert digest(other) != digest(demo_scene)


def test_demo_object_is_not_a_sphere() -> None:
    mesh = mug_mesh()
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert np.linalg.norm(mesh.vertices, axis=1).max() < 0.8  # well inside the unit sphere
    assert mesh.volume < 0.5 * mesh.convex_hull.volume  # hollow: a deep concavity
    parts = mesh.split(only_watertight=False)
    assert len(parts) == 2 and all(p.is_watertight for p in parts)  # body + handle, overlapping in the wall
    # a ray along y through the handle's opening passes; one through the handle's tube does not
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    rays = np.array([[0.5, -2, 0, 0, 1, 0], [0.65, -2, 0, 0, 1, 0]], np.float32)
    t = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    assert np.isinf(t[0]) and np.isfinite(t[1])


def test_demo_gt_mesh_projects_onto_masks(demo_scene: Scene) -> None:
    mesh = trimesh.load(demo_scene.gt_mesh, process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, 30000, seed=0)
    assert np.all(pts >= demo_scene.bbox[0]) and np.all(pts <= demo_scene.bbox[1])
    for v in demo_scene.views:
        mask = cv2.imread(str(v.mask), cv2.IMREAD_GRAYSCALE)
        uv, z = v.project(pts)
        assert np.all(z > 0)
        ij = np.floor(uv).astype(int)
        assert np.all((ij >= 0) & (ij < [v.width, v.height]))
        # every surface point lands on (or next to, for sub-sample slivers) covered pixels ...
        near = cv2.dilate((mask > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert near[ij[:, 1], ij[:, 0]].all()
        assert (mask[ij[:, 1], ij[:, 0]] > 0).mean() > 0.98
        # ... and the object's pixels are covered by surface points
        hit = np.zeros_like(mask, bool)
        hit[ij[:, 1], ij[:, 0]] = True
        assert hit[mask > 127].mean() > 0.99


def test_demo_masks_on_both_rings(demo_scene: Scene) -> None:
    assert len(demo_scene.train_views) == 4 and len(demo_scene.test_views) == 3
    heights = [v.center[2] for v in demo_scene.views]
    assert np.mean(heights[4:]) > np.mean(heights[:4])  # the test ring sits higher
    for v in demo_scene.views:
        m = v.load_mask()
        assert 0.1 < m.mean() < 0.8 and not m[0].any() and not m[-1].any()  # object in frame, not touching the border


# -- fingerprint ----------------------------------------------------------------------------------------------------
def test_fingerprint(dtu_src: Path, tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(dtu_src, src)
    cfg = SceneConfig()
    base = fingerprint_source(src, cfg, DEMO)
    assert fingerprint_source(src, cfg, DEMO) == base
    assert fingerprint_source(src, cfg, replace(DEMO, seed=9)) == base  # the demo config only matters for the demo
    img = src / "image" / "000003.png"
    data = bytearray(img.read_bytes())
    data[len(data) // 2] ^= 0xFF
    img.write_bytes(bytes(data))
    changed = fingerprint_source(src, cfg, DEMO)
    assert changed != base
    cams = dict(np.load(src / "cameras_sphere.npz"))
    cams["world_mat_0"][0, 0] += 1e-6
    np.savez(src / "cameras_sphere.npz", **cams)
    assert fingerprint_source(src, cfg, DEMO) != changed
    demo = fingerprint_source("demo", cfg, DEMO)
    assert demo == fingerprint_source("demo", cfg, DEMO) != fingerprint_source("demo", cfg, replace(DEMO, seed=9))
