"""PixelPool: the training rays of a set of views."""
from __future__ import annotations

import numpy as np
import torch

from stages.scene.model import Scene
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
