"""PixelPool: the training rays of a set of views."""
from __future__ import annotations

import numpy as np
import torch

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
