"""Training pixels of a set of views, stored compactly, and random ray batches drawn from them."""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Optional, Sequence, Union

import numpy as np
import torch

from stages.common import InputError
from stages.scene.model import View


@dataclass
class RayBatch:
    """A batch of training rays and what they should render."""

    origins: torch.Tensor  # [R, 3]
    dirs: torch.Tensor  # [R, 3] unit
    rgb: torch.Tensor  # [R, 3] target colour
    mask: torch.Tensor  # [R] 1 object / 0 background / -1 unknown (view without a mask)
    normal: torch.Tensor  # [R, 3] camera-frame normal prior (zero where none)
    normal_valid: torch.Tensor  # [R] bool
    rot: torch.Tensor  # [R, 3, 3] camera-to-world rotation of each ray's view
    weight: torch.Tensor  # [R] per-ray loss weight


def _check_shape(path, arr: np.ndarray, view: View, what: str) -> None:
    if arr.shape[:2] != (view.height, view.width):
        raise InputError(path, f"{what} is {arr.shape[1]}x{arr.shape[0]}, expected {view.width}x{view.height}")


class PixelPool:
    """All pixels of some views (colours as uint8, masks, normal priors, per-pixel confidence) and their cameras, on
    ``device``. A ray's loss weight is its view's weight times its pixel's confidence (1 where a view has none)."""

    def __init__(self, views: Sequence[View], weights: Sequence[float], device: torch.device):
        if not views:
            raise ValueError("no views to train on")
        rgb, mask, normal, nvalid, view_id, confidence = [], [], [], [], [], []
        for i, v in enumerate(views):
            img = v.load_rgb()
            _check_shape(v.image, img, v, "image")
            rgb.append(torch.from_numpy(np.round(img * 255).astype(np.uint8)).view(-1, 3))
            m = v.load_mask()
            if m is not None:
                _check_shape(v.mask, m, v, "mask")
                mask.append(torch.from_numpy(m.astype(np.int8)).view(-1))
            else:
                mask.append(torch.full((v.height * v.width,), -1, dtype=torch.int8))
            n = v.load_normal()
            if n is not None:
                _check_shape(v.normal, n, v, "normal map")
                n = torch.from_numpy(n).view(-1, 3)
                nvalid.append((n.norm(dim=-1) > 0.5) & torch.isfinite(n).all(-1))
                normal.append(torch.nan_to_num(n).half())
            else:
                nvalid.append(torch.zeros(v.height * v.width, dtype=torch.bool))
                normal.append(torch.zeros(v.height * v.width, 3, dtype=torch.half))
            view_id.append(torch.full((v.height * v.width,), i, dtype=torch.int32))
            c = v.load_confidence()
            if c is not None:
                _check_shape(v.confidence, c, v, "confidence map")
                confidence.append(torch.from_numpy(np.round(c * 255).astype(np.uint8)).view(-1))
            else:
                confidence.append(torch.full((v.height * v.width,), 255, dtype=torch.uint8))
        self.device = device
        self.rgb = torch.cat(rgb).to(device)  # [P, 3] uint8
        self.mask = torch.cat(mask).to(device)  # [P] int8
        self.normal = torch.cat(normal).to(device)  # [P, 3] half
        self.normal_valid = torch.cat(nvalid).to(device)  # [P] bool
        self.view_id = torch.cat(view_id).to(device).long()  # [P]
        self.confidence = torch.cat(confidence).to(device)  # [P] uint8, 255 = weight 1
        sizes = torch.tensor([v.height * v.width for v in views])
        self.start = (torch.cumsum(sizes, 0) - sizes).to(device)  # [n_views] first pixel of each view
        self.width = torch.tensor([v.width for v in views], device=device)
        self.K_inv = torch.tensor(np.stack([np.linalg.inv(v.K) for v in views]), dtype=torch.float32, device=device)
        self.c2w = torch.tensor(np.stack([v.c2w for v in views]), dtype=torch.float32, device=device)
        self.view_weight = torch.tensor(list(weights), dtype=torch.float32, device=device)
        self.foreground = (self.mask == 1).nonzero().squeeze(1)  # [F]
        self.has_normals = bool(self.normal_valid.any())
        self.has_masks = bool((self.mask >= 0).any())

    def __len__(self) -> int:
        return len(self.rgb)

    def batch_size(self, n: int) -> int:
        """Rays in a batch of ``n``."""
        return n

    def rays(self, pix: torch.Tensor, offset: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Origins [N, 3] and unit directions [N, 3] of flat pixel indices [N], through the pixel centres or through
        ``offset`` [N, 2] (in [0, 1), from the pixel's corner)."""
        vid = self.view_id[pix]
        local = pix - self.start[vid]
        w = self.width[vid]
        off = torch.full((len(pix), 2), 0.5, device=pix.device) if offset is None else offset
        uv1 = torch.stack([(local % w).float() + off[:, 0], (local // w).float() + off[:, 1],
                           torch.ones_like(local).float()], -1)  # fmt: skip
        d_cam = (self.K_inv[vid] @ uv1[:, :, None])[:, :, 0]
        c2w = self.c2w[vid]
        d = (c2w[:, :3, :3] @ d_cam[:, :, None])[:, :, 0]
        return c2w[:, :3, 3], d / d.norm(dim=-1, keepdim=True)

    def batch(
        self, n: int, fg_ratio: float, generator: Optional[torch.Generator] = None, jitter: bool = False
    ) -> RayBatch:
        """``n`` random rays; ``fg_ratio`` of them from mask foreground pixels when masks exist; with ``jitter``
        through a uniform random point of each pixel instead of its centre."""
        n_fg = int(round(n * fg_ratio)) if len(self.foreground) else 0
        g = dict(device=self.device, generator=generator)
        pix = torch.randint(len(self), (n - n_fg,), **g)
        if n_fg:
            pix = torch.cat([self.foreground[torch.randint(len(self.foreground), (n_fg,), **g)], pix])
        return self.take(pix, torch.rand(n, 2, **g) if jitter else None)

    def take(self, pix: torch.Tensor, offset: Optional[torch.Tensor] = None) -> RayBatch:
        """The rays of flat pixel indices [N] (through ``offset`` [N, 2] in the pixel, default its centre)."""
        o, d = self.rays(pix, offset)
        vid = self.view_id[pix]
        return RayBatch(
            origins=o,
            dirs=d,
            rgb=self.rgb[pix].float() / 255.0,
            mask=self.mask[pix].float(),
            normal=self.normal[pix].float(),
            normal_valid=self.normal_valid[pix],
            rot=self.c2w[vid, :3, :3],
            weight=self.view_weight[vid] * (self.confidence[pix].float() / 255.0),
        )


class ExtraRays:
    """The training views' pixels and the extra (rendered) views' pixels in two pools: a batch of ``n`` rays draws
    all ``n`` from the training views, as a run without extra views does, and ``extra_rays`` more from the extra
    views, so that the renders add supervision rather than take rays from the real views."""

    def __init__(self, train: PixelPool, extra: PixelPool, extra_rays: int):
        self.train, self.extra, self.extra_rays = train, extra, extra_rays
        self.has_normals = train.has_normals or extra.has_normals

    def batch_size(self, n: int) -> int:
        """Rays in a batch of ``n``."""
        return n + self.extra_rays

    def batch(
        self, n: int, fg_ratio: float, generator: Optional[torch.Generator] = None, jitter: bool = False
    ) -> RayBatch:
        """``n`` training rays, then ``extra_rays`` extra ones (see :meth:`PixelPool.batch`)."""
        a = self.train.batch(n, fg_ratio, generator, jitter)
        b = self.extra.batch(self.extra_rays, fg_ratio, generator, jitter)
        return RayBatch(**{f.name: torch.cat([getattr(a, f.name), getattr(b, f.name)]) for f in fields(RayBatch)})


RaySource = Union[PixelPool, ExtraRays]  # what a trainer draws its ray batches from
