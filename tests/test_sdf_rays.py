"""PixelPool: the training rays of a set of views."""
from __future__ import annotations

import numpy as np
import torch

from stages.common import write_image
from stages.scene.model import Scene
from stages.sdf.config import FineSDFConfig
from stages.sdf.fine import training_pool
from stages.sdf.rays import PixelPool
from stages.sdf.synthetic import write_sphere_scene


def test_pixel_jitter_sends_rays_through_random_points_of_their_pixels(tmp_path) -> None:
    scene = Scene.load(write_sphere_scene(tmp_path, n_train=2, n_test=0, resolution=8))
    pool = PixelPool(scene.train_views, [1.0] * 2, torch.device("cpu"))
    view = scene.train_views[0]

    def pixel_coords(batch_seed: int, jitter: bool) -> tuple[np.ndarray, np.ndarray]:
        """Image coordinates [N, 2] of the batch's rays in view 0 and their pixel indices [N]."""
        g = torch.Generator().manual_seed(batch_seed)
        b = pool.batch(4000, 0.0, g, jitter)
        g = torch.Generator().manual_seed(batch_seed)
        pix = torch.randint(len(pool), (4000,), generator=g)
        first = (pool.view_id[pix] == 0).numpy()
        d = b.dirs.numpy()[first] @ view.c2w[:3, :3]  # camera frame
        uv = (d / d[:, 2:]) @ np.asarray(view.K).T
        return uv[:, :2], pix.numpy()[first]

    centre, _ = pixel_coords(0, False)
    assert np.allclose(centre % 1, 0.5, atol=1e-3)
    jittered, pix = pixel_coords(0, True)
    assert (jittered % 1).std(0).min() > 0.25  # spread over the pixel (uniform: 0.29)
    corner = np.stack([pix % view.width, pix // view.width], 1)  # and each ray inside its own pixel
    assert np.all((jittered > corner - 1e-3) & (jittered < corner + 1 + 1e-3))


def test_edge_pixels_are_rendered_by_a_sub_pixel_grid_of_rays_and_trained_to_their_coverage(tmp_path) -> None:
    view = Scene.load(write_sphere_scene(tmp_path, n_train=1, n_test=0, resolution=8)).train_views[0]
    coverage = np.zeros((view.height, view.width), np.uint8)
    coverage[2, 3], coverage[4, 4] = 64, 255  # one anti-aliased edge pixel, one covered pixel
    write_image(view.mask, coverage)
    pix = torch.tensor([2 * view.width + 3, 4 * view.width + 4, 0])  # edge, inside, outside

    plain = PixelPool([view], [1.0], torch.device("cpu")).take(pix)
    assert len(plain.origins) == 3 and plain.mask.tolist() == [0.0, 1.0, 0.0]  # one centre ray, coverage > 1/2

    b = PixelPool([view], [1.0], torch.device("cpu"), edge_rays=2).take(pix)
    assert len(b.rgb) == 3 and len(b.origins) == 6  # the edge pixel by 2 x 2 rays
    assert np.allclose(b.mask.numpy(), [64 / 255, 1.0, 0.0])  # its target is its coverage
    d = b.dirs.numpy() @ view.c2w[:3, :3]
    uv = ((d / d[:, 2:]) @ np.asarray(view.K).T)[:, :2]
    by_pixel = {int(p): sorted(map(tuple, np.round(uv[b.pixel.numpy() == p], 3))) for p in range(3)}
    assert by_pixel[0] == [(3.25, 2.25), (3.25, 2.75), (3.75, 2.25), (3.75, 2.75)]  # its sub-pixel grid
    assert by_pixel[1] == [(4.5, 4.5)] and by_pixel[2] == [(0.5, 0.5)]  # the others through their centres
    values = torch.arange(6.0)[:, None]
    mean = b.pixel_mean(values)[:, 0]
    assert torch.allclose(mean, torch.stack([values[b.pixel == p].mean() for p in range(3)]))


def test_extra_views_add_rays_on_top_of_the_training_batch(tmp_path) -> None:
    train = Scene.load(write_sphere_scene(tmp_path / "train", n_train=2, n_test=0, resolution=8)).train_views
    extra = Scene.load(write_sphere_scene(tmp_path / "novel", n_train=6, n_test=0, resolution=8, split="extra",
                                          seed=3)).split("extra")  # fmt: skip
    cfg = FineSDFConfig(batch_rays=100, extra_rays=0.5, extra_weight=0.25)
    pool = training_pool(train, extra, cfg, torch.device("cpu"))
    b = pool.batch(100, 0.8, torch.Generator().manual_seed(0))
    assert len(b.rgb) == 150  # all 100 from the 2 training views, although the 6 extra views hold 3/4 of the pixels
    centres = np.stack([v.c2w[:3, 3] for v in train])  # [2, 3]
    from_train = np.linalg.norm(b.origins.numpy()[:, None] - centres[None], axis=-1).min(1) < 1e-4  # [150]
    assert from_train[:100].all() and not from_train[100:].any()
    assert torch.equal(b.weight, torch.cat([torch.ones(100), torch.full((50,), 0.25)]))
    alone = training_pool(train, [], cfg, torch.device("cpu"))  # no extra views: the plain training pool
    assert isinstance(alone, PixelPool) and len(alone.batch(100, 0.8).rgb) == 100


def test_edge_rays_render_the_coverage_of_the_true_silhouette(tmp_path) -> None:
    from stages.scene.model import View
    from stages.sdf.config import CoarseSDFConfig
    from stages.sdf.render import RenderSettings, render_rays
    from stages.sdf.synthetic import ray_sphere
    from stages.sdf.train import Trainer
    from tests.test_sdf_render import sphere_model

    centre, radius = np.array([0.05, -0.03, 0.02]), 0.5  # write_sphere_scene's sphere
    view = Scene.load(write_sphere_scene(tmp_path, n_train=1, n_test=0, resolution=24)).train_views[0]
    fine = View("v", np.diag([8.0, 8.0, 1.0]) @ view.K, view.c2w, view.width * 8, view.height * 8, image=None)  # type: ignore[arg-type]
    o, d = fine.rays()
    hit = np.isfinite(ray_sphere(o.astype(np.float64), d.astype(np.float64), centre, radius))
    coverage = hit.reshape(view.height, 8, view.width, 8).mean((1, 3))  # the anti-aliased mask, 64 rays a pixel
    write_image(view.mask, np.round(coverage * 255).astype(np.uint8))
    model = sphere_model(64, radius, centre, inv_s=2000.0)
    settings = RenderSettings(0.5 * model.geom.voxel_size, torch.ones(3), 1e-4, False, "central", "sampled")
    pix = torch.arange(view.width * view.height)
    errors = {}
    for f in (1, 4):
        b = PixelPool([view], [1.0], torch.device("cpu"), edge_rays=f).take(pix)
        with torch.no_grad():
            acc = b.pixel_mean(render_rays(model, b.origins, b.dirs, settings)["acc"]).numpy()
        edge = (coverage > 0) & (coverage < 1)
        errors[f] = np.abs(acc - coverage.reshape(-1))[edge.reshape(-1)].mean()
        stored = np.round(coverage.reshape(-1) * 255) / 255
        assert np.allclose(b.mask.numpy(), stored if f > 1 else stored > 0.5, atol=1e-6)  # soft targets with f > 1
    assert edge.sum() > 30 and errors[4] < 0.05 and errors[1] > 0.15  # the true surface meets the coverage targets

    cfg = CoarseSDFConfig(batch_rays=256, render_test=False, inv_s_start=100.0, edge_rays=4)
    trainer = Trainer(model, PixelPool([view], [1.0], torch.device("cpu"), cfg.edge_rays), cfg, np.ones(3))
    stats = trainer.step(0)  # per-pixel losses of the averaged rays
    assert np.isfinite(stats.loss) and stats.mask > 0
    assert stats.rays > cfg.batch_rays  # the edge pixels' 4 x 4 rays are counted, not the 256 pixels
    trainer.rows, trainer.elapsed = [trainer._log_row([stats]), {**trainer._log_row([stats]), "iteration": 3}], 2.0
    assert trainer.rays_per_second == 3 * stats.rays / 2.0
    assert trainer.rows[0]["samples_per_ray"] == round(stats.samples / stats.rays, 2)
