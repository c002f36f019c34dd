"""Per-pixel confidence of the 3DGS renders: each term on known geometry, the files RenderNovelViews writes, and the
weights reaching the fine SDF's per-ray loss."""
import numpy as np
import pytest
import torch
import trimesh

from stages.common import InputError
from stages.gaussians.confidence import (
    alpha_certainty,
    depth_agreement,
    mesh_depth,
    nearest_view_angle,
    nearest_views,
    photo_error,
    surface_points,
)
from stages.gaussians.config import NovelViewsConfig
from stages.gaussians.novel import run_render_novel_views
from stages.gaussians.ply import write_ply
from stages.meshfile import raycasting_scene
from stages.poses import ExpandPosesConfig, run_expand_poses
from stages.scene.demo import look_at
from stages.scene.model import Scene, View
from stages.sdf.rays import PixelPool
from tests.test_gaussians_train import make_scene


def camera(eye, res: int = 24) -> View:
    K = np.array([[res * 1.2, 0, res / 2], [0, res * 1.2, res / 2], [0, 0, 1.0]])
    c2w = look_at(np.asarray(eye, float), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    return View("v", K, c2w, res, res, image=None)  # type: ignore[arg-type]


def test_alpha_certainty_and_depth_agreement():
    assert np.allclose(alpha_certainty(np.array([0.0, 0.25, 0.5, 1.0, 1.2])), [1.0, 0.5, 0.0, 1.0, 1.0])
    depth = np.array([2.0, 2.0, 2.0, 0.0, 0.0])
    present = np.array([True, True, True, False, False])
    mesh_z = np.array([2.0, 2.1, np.inf, 2.0, np.inf])
    agree = depth_agreement(depth, present, mesh_z, tolerance=0.1)
    assert np.allclose(agree, [1.0, np.exp(-0.5), 0.0, 0.0, 1.0])  # equal, one tolerance off, only one sees it, neither


def test_mesh_depth_is_the_z_depth_of_a_sphere():
    view = camera([0.0, 0.0, 3.0])
    z = mesh_depth(raycasting_scene(trimesh.creation.icosphere(subdivisions=4, radius=0.5)), view)
    assert z[12, 12] == pytest.approx(2.5, abs=1e-2) and np.isinf(z[0, 0])  # centre pixel hits the pole; corner misses
    hit = np.isfinite(z)
    assert 0.1 < hit.mean() < 0.9 and (z[hit] >= 2.5 - 1e-2).all()


def test_nearest_view_angle():
    view = camera([0.0, 0.0, 3.0])
    present = np.ones((24, 24), bool)
    depth = np.full((24, 24), 3.0) * (view.rays()[1] @ view.c2w[:3, 2])  # every ray ends on the plane through 0
    same = nearest_view_angle(view, depth, present, [camera([0.0, 0.0, 3.0])], np.zeros(3))
    assert same.max() < 1e-3  # seen from the same camera
    far = camera([3.0 * np.sin(np.radians(30)), 0.0, 3.0 * np.cos(np.radians(30))])
    centre_only = nearest_view_angle(view, depth, np.zeros_like(present), [far], np.zeros(3))
    assert np.allclose(centre_only, 30.0, atol=1e-3)  # no rendered surface: the angle at the object centre
    both = nearest_view_angle(view, depth, np.zeros_like(present), [far, camera([0.0, 0.1, 3.0])], np.zeros(3))
    assert both.max() < 2.0  # the nearest of the training cameras counts


def plane_image(view: View) -> tuple[np.ndarray, np.ndarray]:
    """[H, W, 3] image of the textured plane z = 0 (a smooth colour pattern) seen by ``view``, and its z-depth [H, W]."""
    origins, dirs = view.rays()
    t = -origins[..., 2] / dirs[..., 2]  # ray parameter at z = 0
    p = origins + dirs * t[..., None]
    rgb = np.stack([0.5 + 0.4 * np.sin(4 * p[..., 0]), 0.5 + 0.4 * np.cos(3 * p[..., 1]),
                    0.5 + 0.2 * np.sin(2 * (p[..., 0] + p[..., 1]))], -1)  # fmt: skip
    return rgb.astype(np.float32), t * (dirs @ view.c2w[:3, 2])


def test_photo_error_confirms_the_true_surface_only():
    """Rendered colours at the true depth agree with the training photographs; at a wrong depth they do not; a view
    that does not see the point (behind it, outside its frame) does not count."""
    res = 48
    train = [camera([x, 0.3, 3.0], res) for x in (-0.8, 0.8)]
    images = [plane_image(v)[0] for v in train]
    view = camera([0.0, -0.2, 3.0], res)
    rgb, z = plane_image(view)
    present = np.ones(z.shape, bool)
    right = photo_error(rgb, surface_points(view, z), present, train, images)
    wrong = photo_error(rgb, surface_points(view, 1.15 * z), present, train, images)
    centre = slice(12, 36)
    assert np.median(right[centre, centre]) < 0.01 < 0.03 < np.median(wrong[centre, centre])
    assert np.isinf(photo_error(rgb, surface_points(view, z), ~present, train, images)).all()
    shifted = [np.roll(im, 1, axis=1) for im in images]  # every training image misregistered by one pixel
    off = photo_error(rgb, surface_points(view, z), present, train, shifted)
    tolerant = photo_error(rgb, surface_points(view, z), present, train, shifted, radius=1)
    assert np.median(tolerant[centre, centre]) <= np.median(right[centre, centre]) < np.median(off[centre, centre])
    close = camera([0.0, 0.0, 0.3], res)  # sees a small patch of the plane only
    seen = np.isfinite(photo_error(rgb, surface_points(view, z), present, [close], [plane_image(close)[0]]))
    assert 0 < seen.mean() < 0.1
    candidates = [camera([3.0, 0.0, 0.0]), *train, camera([0.0, 3.0, 0.5])]
    near = [candidates[i] for i in nearest_views(view, candidates, np.zeros(3), k=2)]
    assert sorted(v.c2w[0, 3] for v in near) == [-0.8, 0.8]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("conf")
    gt = make_scene(root / "scene", n_train=4, n_test=0)
    ply = write_ply(root / "gaussians.ply", gt)
    (root / "poses").mkdir()
    run_expand_poses(root / "scene", ExpandPosesConfig(n_views=3), root / "poses")
    return root, ply


def test_render_novel_views_writes_the_confidence(rendered, tmp_path):
    root, ply = rendered
    mesh = tmp_path / "mesh.ply"
    trimesh.creation.icosphere(subdivisions=3, radius=0.45).export(mesh)
    cfg = NovelViewsConfig(backend="reference", confidence_alpha=True, confidence_depth=0.1, confidence_angle_deg=20,
                           confidence_photo=0.0)  # fmt: skip
    out = tmp_path / "novel"
    out.mkdir()
    res = run_render_novel_views(ply, root / "poses" / "cameras.json", root / "scene", cfg, out, mesh=mesh)
    views = Scene.load(out).views
    assert all(v.confidence == out / "confidence" / f"{v.name}.png" for v in views)
    maps = [v.load_confidence() for v in views]
    assert all(m.shape == (v.height, v.width) and 0 <= m.min() and m.max() <= 1 for m, v in zip(maps, views))
    assert 0 < res.mean_confidence < 1 and abs(np.mean([m.mean() for m in maps]) - res.mean_confidence) < 0.01
    alpha_only = tmp_path / "alpha_only"
    alpha_only.mkdir()
    alpha_cfg = NovelViewsConfig(backend="reference", confidence_alpha=True, confidence_photo=0.0)
    a = run_render_novel_views(ply, root / "poses" / "cameras.json", root / "scene", alpha_cfg, alpha_only)
    assert a.mean_confidence > res.mean_confidence  # each further term can only lower it
    photo = tmp_path / "photo"
    photo.mkdir()
    p = run_render_novel_views(ply, root / "poses" / "cameras.json", root / "scene",
                               NovelViewsConfig(backend="reference", confidence_photo=0.05), photo)  # fmt: skip
    assert 0 < p.mean_confidence < 1 and (photo / "confidence").is_dir()
    with pytest.raises(InputError, match="confidence_depth > 0 needs the cycle's mesh"):
        run_render_novel_views(ply, root / "poses" / "cameras.json", root / "scene", cfg, tmp_path / "x")
    plain = tmp_path / "plain"
    plain.mkdir()
    none = run_render_novel_views(ply, root / "poses" / "cameras.json", root / "scene",
                                  NovelViewsConfig(backend="reference", confidence_photo=0.0), plain)  # fmt: skip
    assert none.mean_confidence is None and not (plain / "confidence").exists()
    assert all(v.confidence is None for v in Scene.load(plain).views)


def test_confidence_weights_reach_the_ray_weights(rendered, tmp_path):
    """The fine SDF's per-ray loss weight is the view's weight times the pixel's confidence."""
    root, ply = rendered
    out = tmp_path / "novel"
    out.mkdir()
    cfg = NovelViewsConfig(backend="reference", confidence_alpha=True, confidence_photo=0.0)
    run_render_novel_views(ply, root / "poses" / "cameras.json", root / "scene", cfg, out)
    train, extra = Scene.load(root / "scene").train_views, Scene.load(out).views
    pool = PixelPool(train + extra, [1.0] * len(train) + [0.5] * len(extra), torch.device("cpu"))
    pix = torch.arange(len(pool))
    weight = pool.take(pix).weight
    n_train = sum(v.width * v.height for v in train)
    assert torch.all(weight[:n_train] == 1.0)
    expect = np.concatenate([np.round(v.load_confidence() * 255).ravel() / 255 for v in extra]) * 0.5
    assert np.allclose(weight[n_train:].numpy(), expect, atol=1e-6)
    assert weight[n_train:].min() < 0.1 and weight[n_train:].max() == pytest.approx(0.5)  # edges weigh less


def test_interior_translucency_tells_a_see_through_render_from_a_soft_outline():
    """An opaque disc with an anti-aliased rim is solid inside (0); the same disc at alpha 0.9 inside, as 3DGS
    leaves it on a few real views, is see-through there (1); the rim alone never counts."""
    from stages.gaussians.novel import interior_translucency

    yy, xx = np.mgrid[:48, :48] + 0.5
    r = np.hypot(xx - 24, yy - 24)
    solid = np.clip(15.5 - r, 0, 1)  # a 1-pixel soft rim
    assert interior_translucency(solid, 0.5, 0.02) == 0.0
    hazy = np.where(r < 12, 0.9, solid)
    assert interior_translucency(hazy, 0.5, 0.02) > 0.6
    assert interior_translucency(np.zeros((8, 8)), 0.5, 0.02) == 0.0  # nothing inside: nothing see-through


def test_mask_coverage_writes_the_alpha_as_the_object_coverage(rendered, tmp_path):
    """With ``mask_coverage`` the renders' masks are the alpha (0 / 1 within the margin), so that FineSDF's edge rays
    train their outline pixels; without it alpha > threshold; and a render that is see-through inside
    (``max_translucent``: the test's few round Gaussians are) gets the thresholded mask even with it; ``alpha_floor``
    counts that much alpha as none and rescales the rest."""
    from stages.gaussians.novel import coverage, interior_translucency
    from stages.scene.model import read_unit_gray

    alpha = np.array([0.0, 0.01, 0.3, 0.6, 0.99, 1.0], np.float32)
    assert np.allclose(coverage(alpha, 0.02), [0.0, 0.0, 0.3, 0.6, 1.0, 1.0])
    assert np.allclose(coverage(alpha, 0.02, 0.5), [0.0, 0.0, 0.0, 0.2, 0.98, 1.0])
    root, ply = rendered
    masks, thresholded = {}, {}
    runs = (("hard", 0.0, 1.0, 0.0), ("soft", 0.02, 1.0, 0.0), ("guarded", 0.02, 0.25, 0.0), ("floored", 0.02, 1.0, 0.5))
    for name, margin, limit, floor in runs:
        out = tmp_path / name
        out.mkdir()
        cfg = NovelViewsConfig(backend="reference", confidence_photo=0.0, mask_coverage=margin, max_translucent=limit,
                               alpha_floor=floor)  # fmt: skip
        thresholded[name] = run_render_novel_views(ply, root / "poses" / "cameras.json", root / "scene", cfg,
                                                   out).thresholded_masks  # fmt: skip
        views = Scene.load(out).views
        masks[name] = [(v.load_coverage(), read_unit_gray(out / "alpha" / f"{v.name}.png", "alpha")) for v in views]
    for (hard, a), (soft, _), (guarded, _), (floored, _) in zip(*(masks[n] for n, *_ in runs)):
        assert set(np.unique(hard)) <= {0.0, 1.0} and np.array_equal(hard == 1, a > 0.5)
        fractional = (soft > 0) & (soft < 1)
        assert fractional.any() and np.allclose(soft[fractional], a[fractional], atol=1 / 255)
        remapped = np.clip((a - 0.5) / 0.5, 0, 1)  # a is 8-bit: away from the margin's two steps, within rounding
        clear = (np.abs(remapped - 0.02) > 2 / 255) & (np.abs(remapped - 0.98) > 2 / 255)
        assert np.allclose(floored[clear], coverage(a, 0.02, 0.5)[clear], atol=1.5 / 255)
        assert floored.sum() < soft.sum()
        see_through = interior_translucency(a, 0.5, 0.02) > 0.25
        assert np.array_equal(guarded, hard if see_through else soft)
    n_see_through = sum(interior_translucency(a, 0.5, 0.02) > 0.25 for _, a in masks["hard"])
    assert thresholded == {"hard": 0, "soft": 0, "guarded": n_see_through, "floored": 0} and n_see_through > 0
