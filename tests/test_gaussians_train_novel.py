"""RenderNovelViews: renders of expanded poses form a prepared scene of 'extra' views that Scene.load reads."""
import numpy as np

from stages.gaussians.config import NovelViewsConfig
from stages.gaussians.novel import coverage, interior_translucency, render_gaussians, run_render_novel_views
from stages.gaussians.ply import write_ply
from stages.poses import ExpandPosesConfig, run_expand_poses
from stages.scene.model import Scene
from tests.test_gaussians_train import make_scene


def test_novel_views_folder_is_a_prepared_scene(tmp_path):
    gt = make_scene(tmp_path / "scene", n_train=4, n_test=0)
    ply = write_ply(tmp_path / "gaussians.ply", gt)
    poses = tmp_path / "poses"
    poses.mkdir()
    run_expand_poses(tmp_path / "scene", ExpandPosesConfig(n_views=3), poses)
    out = tmp_path / "novel"
    out.mkdir()
    cfg = NovelViewsConfig(backend="reference")
    res = run_render_novel_views(ply, poses / "cameras.json", tmp_path / "scene", cfg, out)
    assert res.n_views == 3 and 0 < res.mean_alpha < 1

    scene = Scene.load(out)
    source = Scene.load(tmp_path / "scene")
    assert [v.split for v in scene.views] == ["extra"] * 3 and scene.train_views == []
    np.testing.assert_array_equal(scene.bbox, source.bbox)
    assert scene.background == "white"
    renders = list(render_gaussians(gt, scene.views, source.background_rgb, backend="reference"))
    for view, r in zip(scene.views, renders):
        img = view.load_rgb()
        assert img.shape == (view.height, view.width, 3)
        assert np.abs(img - r.rgb).max() <= 0.5 / 255 + 1e-6  # 8-bit PNG of the render
        see_through = interior_translucency(r.alpha, 0.5, cfg.mask_coverage) > cfg.max_translucent
        mask = r.alpha > 0.5 if see_through else coverage(r.alpha, cfg.mask_coverage, cfg.alpha_floor) > 0.5
        assert np.mean(view.load_mask() != mask) < 0.002  # the same up to the 8-bit rounding of the coverage
        assert (out / "alpha" / f"{view.name}.png").exists()
        valid = r.alpha > 0.5
        assert np.all(r.depth[valid] > 2.0) and np.all(r.depth[valid] < 4.0)  # object around 3 units away


def test_render_gaussians_accepts_a_ply_path(tmp_path):
    gt = make_scene(tmp_path / "scene", n_train=2, n_test=0)
    ply = write_ply(tmp_path / "g.ply", gt)
    views = Scene.load(tmp_path / "scene").views
    a = next(render_gaussians(ply, views, np.ones(3), backend="reference"))
    b = next(render_gaussians(gt, views, np.ones(3), backend="reference"))
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert a.rgb.shape == (views[0].height, views[0].width, 3)
