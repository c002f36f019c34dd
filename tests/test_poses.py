"""ExpandPoses: the spline passes through the training poses, new poses lie between them, rotations are proper,
perturbed poses look at the centre, degenerate inputs are handled."""
from pathlib import Path

import numpy as np
import pytest

from stages.common import InputError
from stages.poses import (
    ExpandPosesConfig,
    PoseSpline,
    cycle_variant,
    look_at,
    read_cameras,
    ring_order,
    run_expand_poses,
    unique_poses,
)
from stages.scene.model import Scene, View

UP = np.array([0.0, 0.0, 1.0])


def ring_scene(root: Path, azimuths_deg, duplicate_first: bool = False) -> Scene:
    root.mkdir(parents=True, exist_ok=True)
    views = []
    for i, az in enumerate(np.radians(azimuths_deg)):
        pos = np.array([3 * np.cos(az), 3 * np.sin(az), 1.0 + 0.2 * np.sin(3 * az)])
        K = np.array([[50.0 + i, 0, 32], [0, 50.0 + i, 32], [0, 0, 1]])
        views.append(View(f"{i:03d}", K, look_at(pos, np.zeros(3), UP), 64, 64, root / f"{i:03d}.png"))
    if duplicate_first:
        views.append(View("dup", views[0].K, views[0].c2w.copy(), 64, 64, root / "dup.png"))
    scene = Scene("ring", root, views, np.array([[-0.5] * 3, [0.5] * 3]))
    scene.save()
    return scene


def elevation(v: View) -> float:
    """Elevation (degrees) of a camera above the ring scenes' horizontal plane through the origin."""
    return float(np.degrees(np.arcsin(v.center[2] / np.linalg.norm(v.center))))


def expand(tmp_path: Path, scene: Scene, **kw):
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    res = run_expand_poses(scene.root, ExpandPosesConfig(**kw), out)
    return res, read_cameras(out / "cameras.json")


def assert_proper_rotations(c2ws: np.ndarray) -> None:
    R = c2ws[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)


@pytest.mark.parametrize("closed", [True, False])
def test_spline_passes_through_knots(closed):
    az = np.radians(np.arange(0, 360, 45) if closed else np.arange(0, 150, 30))
    c2ws = np.stack([look_at(np.array([3 * np.cos(a), 3 * np.sin(a), 0.5]), np.zeros(3), UP) for a in az])
    spline = PoseSpline(c2ws, closed=closed, length_scale=3.0)
    at_knots = spline(spline.knots)
    expected = np.concatenate([c2ws, c2ws[:1]]) if closed else c2ws
    np.testing.assert_allclose(at_knots, expected, atol=1e-9)
    t = spline.between_knots(13)
    assert len(t) == 13 and np.all(np.abs(t[:, None] - spline.knots[None]) > 1e-6)
    assert_proper_rotations(spline(t))


def test_ring_order_detects_closed_and_open_paths():
    az = np.radians([180, 0, 90, 270, 45, 135, 315, 225])
    pos = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], 1) * 3
    order, closed = ring_order(pos, np.zeros(3), UP, 90.0)
    steps = np.round(np.diff(np.degrees(az[order]), append=np.degrees(az[order[0]])) % 360)
    assert closed and sorted(order) == list(range(8)) and len(set(steps)) == 1 and steps[0] in (45, 315)
    order, closed = ring_order(pos[[1, 2, 4]], np.zeros(3), UP, 90.0)  # 0, 45, 90 degrees: an open arc
    assert not closed and list(order) == [0, 2, 1]


def test_spline_stage_on_closed_ring(tmp_path):
    scene = ring_scene(tmp_path / "scene", np.arange(0, 360, 36), duplicate_first=True)
    res, cams = expand(tmp_path, scene, n_views=10)
    assert res.mode == "spline" and res.closed and res.n_source_views == 10 and len(cams) == 10
    c2ws = np.stack([c.c2w for c in cams])
    assert_proper_rotations(c2ws)
    train = np.stack([v.center for v in scene.train_views])
    d = np.linalg.norm(c2ws[:, None, :3, 3] - train[None], axis=-1)
    assert d.min() > 0.5  # strictly between the originals: one in the middle of every 36-degree gap
    az = np.sort(np.degrees(np.arctan2(c2ws[:, 1, 3], c2ws[:, 0, 3])) % 360)
    np.testing.assert_allclose(az, np.arange(18, 360, 36), atol=1.0)
    for c in cams:  # intrinsics of the nearest training view
        nearest = scene.train_views[int(np.argmin(np.linalg.norm(train - c.center, axis=1)))]
        np.testing.assert_array_equal(c.K, nearest.K)
        assert (c.width, c.height) == (64, 64)


def test_spline_look_at_orientation(tmp_path):
    scene = ring_scene(tmp_path / "scene", [0, 30, 60, 90])
    res, cams = expand(tmp_path, scene, n_views=5, spline_orientation="look_at")
    assert not res.closed and len(cams) == 5
    for c in cams:
        forward = c.c2w[:3, 2]
        np.testing.assert_allclose(forward, -c.center / np.linalg.norm(c.center), atol=1e-9)


def test_perturb_looks_at_centre(tmp_path):
    scene = ring_scene(tmp_path / "scene", [0, 90, 180])
    res, cams = expand(tmp_path, scene, mode="perturb", n_views=7, perturb_sigma=0.2)
    assert res.mode == "perturb" and len(cams) == 7
    c2ws = np.stack([c.c2w for c in cams])
    assert_proper_rotations(c2ws)
    for c in cams:
        to_centre = -c.center / np.linalg.norm(c.center)
        np.testing.assert_allclose(c.c2w[:3, 2], to_centre, atol=1e-9)
        assert c.c2w[:3, 1] @ UP < 0  # image y (down) points against the world up
    assert res.mean_nearest_distance > 0.05


def test_single_view_falls_back_to_perturbation(tmp_path):
    scene = ring_scene(tmp_path / "scene", [10], duplicate_first=True)
    assert len(unique_poses(np.stack([v.c2w for v in scene.views]))) == 1
    res, cams = expand(tmp_path, scene, n_views=3)
    assert res.mode == "perturb" and res.n_source_views == 1 and len(cams) == 3


def test_parallax_swings_the_spline_poses_to_other_elevations(tmp_path):
    """Same distance to the centre, same azimuths as the spline's, elevations alternately raised and lowered by
    parallax_deg, still aimed as before (the rigid swing keeps the centre where it was in the image)."""
    scene = ring_scene(tmp_path / "s", [0, 60, 120, 180, 240, 300])
    for d in "abc":
        (tmp_path / d).mkdir()
    _, spline = expand(tmp_path / "a", scene, n_views=6)
    res, parallax = expand(tmp_path / "b", scene, n_views=6, mode="parallax", parallax_deg=20.0)
    assert res.mode == "parallax" and len(parallax) == 6

    for i, (s, p) in enumerate(zip(spline, parallax)):
        assert np.linalg.norm(p.center) == pytest.approx(np.linalg.norm(s.center))
        assert np.arctan2(p.center[1], p.center[0]) == pytest.approx(np.arctan2(s.center[1], s.center[0]))
        assert elevation(p) - elevation(s) == pytest.approx(20.0 if i % 2 == 0 else -20.0, abs=1e-6)
        R = p.c2w[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        ray_s, ray_p = (v.w2c[:3, :3] @ -v.center for v in (s, p))  # the centre in camera coordinates
        assert np.allclose(ray_s, ray_p)  # the centre stays where the spline view had it (K: the nearest camera's)
    _, capped = expand(tmp_path / "c", scene, n_views=6, mode="parallax", parallax_deg=60.0, max_elevation_deg=45.0)
    assert all(abs(elevation(v)) <= 45.0 + 1e-6 for v in capped)


def test_parallax_swings_even_cycles_the_other_way(tmp_path):
    """Cycle 2 renders the parallax poses cycle 1 did not (down where cycle 1 went up); cycle 3 repeats cycle 1; the
    spline poses are the same in every cycle, the perturbation draws new noise."""
    scene = ring_scene(tmp_path / "s", [0, 60, 120, 180, 240, 300])
    cfg = dict(n_views=6, mode="parallax", parallax_deg=20.0)

    def cameras(name: str, cycle: int, **kw) -> list[View]:
        out = tmp_path / name
        out.mkdir()
        run_expand_poses(scene.root, ExpandPosesConfig(**kw), out, cycle=cycle)
        return read_cameras(out / "cameras.json")

    spline = cameras("spline", 1, n_views=6)
    one, two, three = (cameras(f"p{k}", k, **cfg) for k in (1, 2, 3))
    for i, (s, a, b) in enumerate(zip(spline, one, two)):
        up_first = 20.0 if i % 2 == 0 else -20.0
        assert elevation(a) - elevation(s) == pytest.approx(up_first, abs=1e-6)
        assert elevation(b) - elevation(s) == pytest.approx(-up_first, abs=1e-6)
    assert all(np.allclose(a.c2w, c.c2w) for a, c in zip(one, three))
    assert all(np.allclose(a.c2w, c.c2w) for a, c in zip(spline, cameras("spline2", 2, n_views=6)))
    p1, p2 = cameras("q1", 1, mode="perturb", n_views=4), cameras("q2", 2, mode="perturb", n_views=4)
    assert not any(np.allclose(a.c2w, b.c2w) for a, b in zip(p1, p2))
    assert [cycle_variant(ExpandPosesConfig(mode="parallax"), k) for k in (1, 2, 3)] == [0, 1, 0]
    assert [cycle_variant(ExpandPosesConfig(), k) for k in (1, 2)] == [0, 0]
    with pytest.raises(InputError):
        cycle_variant(ExpandPosesConfig(), 0)


def test_expand_poses_task_signature_follows_the_cycle_variant(tmp_path):
    """Cycles whose poses are equal share one ExpandPoses folder (the spline; parallax cycles 1 and 3), others not."""
    from pipeline.tasks import ExpandPoses

    def sig(cycle: int, mode: str) -> str:
        return ExpandPoses(scene="demo", workdir=str(tmp_path), set=f"expand_poses.mode={mode}", cycle=cycle).signature

    assert sig(1, "spline") == sig(2, "spline")
    assert sig(1, "parallax") != sig(2, "parallax") and sig(1, "parallax") == sig(3, "parallax")
