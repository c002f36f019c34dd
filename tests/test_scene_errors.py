"""One bad input per test: PrepareScene raises an InputError that names the offending file, and writes nothing."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from stages.common import InputError
from stages.scene.config import DemoSceneConfig, SceneConfig
from stages.scene.model import Scene
from stages.scene.prepare import run_prepare_scene
from stages.scene.writers import write_scene

DEMO = DemoSceneConfig(resolution=32, n_train=3, n_test=2, seed=1)


@pytest.fixture(scope="module")
def demo_scene(tmp_path_factory) -> Scene:
    root = tmp_path_factory.mktemp("demo")
    run_prepare_scene("demo", SceneConfig(), DEMO, root)
    return Scene.load(root)


def expect_error(source, out: Path, *needles: str, **cfg) -> InputError:
    """Run PrepareScene, assert an InputError whose message contains every needle and an untouched out_dir."""
    out.mkdir()
    with pytest.raises(InputError) as e:
        run_prepare_scene(source, SceneConfig(**cfg), DEMO, out)
    for needle in needles:
        assert needle in str(e.value), (needle, str(e.value))
    assert not any(out.iterdir()), "something was written before the error"
    return e.value


def edit_json(path: Path, edit: Callable[[dict], None]) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_missing_image_file(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "blender")
    victim = src / "train" / f"{demo_scene.train_views[1].name}.png"
    victim.unlink()
    expect_error(src, tmp_path / "out", str(victim.with_suffix("")), "missing image file")


def test_image_count_differs_from_camera_count(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "dtu")
    (src / "image" / "000002.png").unlink()
    expect_error(src, tmp_path / "out", str(src / "image"), "4 images but 5 cameras")


def test_corrupt_image(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "dtu")
    victim = src / "image" / "000001.png"
    victim.write_bytes(b"definitely not a png" * 10)
    expect_error(src, tmp_path / "out", str(victim), "unreadable or corrupt image")


def test_truncated_image(demo_scene: Scene, tmp_path: Path) -> None:
    """A valid header with missing pixel data is caught at decoding time."""
    src = write_scene(demo_scene, tmp_path / "src", "colmap")
    victim = src / "images" / f"{demo_scene.train_views[0].name}.png"
    victim.write_bytes(victim.read_bytes()[:60])
    expect_error(src, tmp_path / "out", str(victim), "corrupt image")


def test_non_finite_pose(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "blender")
    edit_json(src / "transforms_train.json", lambda d: d["frames"][0]["transform_matrix"][0].__setitem__(3, float("nan")))
    expect_error(src, tmp_path / "out", "transforms_train.json", "non-finite")


def test_non_rigid_pose(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "ingp")

    def scale(d: dict) -> None:
        m = np.array(d["frames"][1]["transform_matrix"])
        m[:3, :3] *= 1.3
        d["frames"][1]["transform_matrix"] = m.tolist()

    edit_json(src / "transforms.json", scale)
    expect_error(src, tmp_path / "out", "transforms.json", "non-rigid pose")


def test_mirrored_pose(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "blender")

    def mirror(d: dict) -> None:
        m = np.array(d["frames"][0]["transform_matrix"])
        m[:3, 0] *= -1.0  # det = -1
        d["frames"][0]["transform_matrix"] = m.tolist()

    edit_json(src / "transforms_train.json", mirror)
    expect_error(src, tmp_path / "out", "transforms_train.json", "non-rigid pose")


def test_non_finite_dtu_camera(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "dtu")
    cams = dict(np.load(src / "cameras_sphere.npz"))
    cams["world_mat_3"][1, 2] = np.inf
    np.savez(src / "cameras_sphere.npz", **cams)
    expect_error(src, tmp_path / "out", "cameras_sphere.npz", "non-finite")


def test_mask_of_wrong_size(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "dtu")
    victim = src / "mask" / "000000.png"
    cv2.imwrite(str(victim), np.zeros((10, 12, 3), np.uint8))
    expect_error(src, tmp_path / "out", str(victim), "mask is 12x10 but the image is 32x32")


def test_normal_prior_of_wrong_size(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "colmap")
    (src / "normals").mkdir()
    victim = src / "normals" / f"{demo_scene.train_views[0].name}.npy"
    np.save(victim, np.ones((5, 5, 3), np.float32))
    expect_error(src, tmp_path / "out", str(victim), "normal map is 5x5")


def test_unknown_format(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    (src / "notes.txt").write_text("no cameras here")
    expect_error(src, tmp_path / "out", str(src), "unknown scene format")


def test_missing_folder(tmp_path: Path) -> None:
    expect_error(tmp_path / "nowhere", tmp_path / "out", "nowhere", "does not exist")


@pytest.mark.parametrize("cfg", [{"train_views": ()}, {"n_train": 0}])
def test_empty_view_selection(demo_scene: Scene, tmp_path: Path, cfg: dict) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "dtu")
    expect_error(src, tmp_path / "out", str(src), "empty training view selection", **cfg)


def test_view_index_out_of_range(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "dtu")
    expect_error(src, tmp_path / "out", str(src), "view index 7 out of range", "5 views", train_views=(0, 7))


def test_demo_selection_error_names_the_generator(tmp_path: Path) -> None:
    expect_error("demo", tmp_path / "out", "demo", "test_views: view index -1 out of range", test_views=(-1,))


def test_train_and_test_overlap(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "dtu")
    expect_error(src, tmp_path / "out", str(src), "both", train_views=(0, 1), test_views=(1, 2))


def test_wrong_forced_format(demo_scene: Scene, tmp_path: Path) -> None:
    src = write_scene(demo_scene, tmp_path / "src", "dtu")
    expect_error(src, tmp_path / "out", str(src), "not a colmap scene", format="colmap")
