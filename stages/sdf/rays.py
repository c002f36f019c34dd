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
    """A batch of training pixels, what they should render, and the rays that render them (one a pixel, or
    several on a supersampled pixel, averaged by :meth:`pixel_mean`)."""

    origins: torch.Tensor  # [R, 3]
    dirs: torch.Tensor  # [R, 3] unit
    pixel: torch.Tensor  # [R] long: the pixel (row of the fields below) each ray belongs to
    rgb: torch.Tensor  # [N, 3] target colour
    mask: torch.Tensor  # [N] object coverage in [0, 1] / -1 unknown (view without a mask)
    normal: torch.Tensor  # [N, 3] camera-frame normal prior (zero where none)
    normal_valid: torch.Tensor  # [N] bool
    rot: torch.Tensor  # [N, 3, 3] camera-to-world rotation of each pixel's view
    weight: torch.Tensor  # [N] per-pixel loss weight

    def pixel_mean(self, values: torch.Tensor) -> torch.Tensor:
        """Per-ray ``values`` [R, ...] averaged over each pixel's rays: [N, ...]."""
        n = len(self.rgb)
        if len(values) == n:  # one ray a pixel, in pixel order
            return values
        count = torch.bincount(self.pixel, minlength=n).to(values.dtype)  # [N]
        total = values.new_zeros((n, *values.shape[1:])).index_add(0, self.pixel, values)
        return total / count.view(-1, *[1] * (values.dim() - 1))


def _check_shape(path, arr: np.ndarray, view: View, what: str) -> None:
    if arr.shape[:2] != (view.height, view.width):
        raise InputError(path, f"{what} is {arr.shape[1]}x{arr.shape[0]}, expected {view.width}x{view.height}")


class PixelPool:
    """All pixels of some views (colours as uint8, masks, normal priors, per-pixel confidence) and their cameras, on
    ``device``. A ray's loss weight is its view's weight times its pixel's confidence (1 where a view has none).

    With ``edge_rays`` f > 1, a pixel on the anti-aliased edge of its mask (coverage strictly between 0 and 1) is
    rendered by f x f rays on a regular sub-pixel grid (its box filter, as the photograph integrates it) and its mask
    target is the coverage; every other pixel by one ray, its mask target 0 or 1 (coverage above one half)."""

    def __init__(self, views: Sequence[View], weights: Sequence[float], device: torch.device, edge_rays: int = 1):
        if not views:
            raise ValueError("no views to train on")
        if edge_rays < 1:
            raise ValueError(f"edge_rays must be >= 1, not {edge_rays}")
        rgb, mask, coverage, normal, nvalid, view_id, confidence = [], [], [], [], [], [], []
        for i, v in enumerate(views):
            img = v.load_rgb()
            _check_shape(v.image, img, v, "image")
            rgb.append(torch.from_numpy(np.round(img * 255).astype(np.uint8)).view(-1, 3))
            c = v.load_coverage()
            if c is not None:
                _check_shape(v.mask, c, v, "mask")
                mask.append(torch.from_numpy((c > 0.5).astype(np.int8)).view(-1))
                coverage.append(torch.from_numpy(np.round(c * 255).astype(np.uint8)).view(-1))
            else:
                mask.append(torch.full((v.height * v.width,), -1, dtype=torch.int8))
                coverage.append(torch.zeros(v.height * v.width, dtype=torch.uint8))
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
        self.coverage = torch.cat(coverage).to(device)  # [P] uint8, 255 = covered (0 without a mask)
        self.edge_rays = edge_rays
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

    def rays(self, pix: torch.Tensor, off: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Origins [N, 3] and unit directions [N, 3] of flat pixel indices [N], through ``off`` [N, 2] (in [0, 1),
        from the pixel's corner; 0.5 = its centre)."""
        vid = self.view_id[pix]
        local = pix - self.start[vid]
        w = self.width[vid]
        uv1 = torch.stack([(local % w).float() + off[:, 0], (local // w).float() + off[:, 1],
                           torch.ones_like(local).float()], -1)  # fmt: skip
        d_cam = (self.K_inv[vid] @ uv1[:, :, None])[:, :, 0]
        c2w = self.c2w[vid]
        d = (c2w[:, :3, :3] @ d_cam[:, :, None])[:, :, 0]
        return c2w[:, :3, 3], d / d.norm(dim=-1, keepdim=True)

    def batch(
        self, n: int, fg_ratio: float, generator: Optional[torch.Generator] = None, jitter: bool = False
    ) -> RayBatch:
        """``n`` random pixels and their rays; ``fg_ratio`` of them from mask foreground pixels when masks exist;
        with ``jitter`` through a uniform random point of each pixel instead of its centre (edge pixels with
        ``edge_rays`` > 1: their sub-pixel grid)."""
        n_fg = int(round(n * fg_ratio)) if len(self.foreground) else 0
        g = dict(device=self.device, generator=generator)
        pix = torch.randint(len(self), (n - n_fg,), **g)
        if n_fg:
            pix = torch.cat([self.foreground[torch.randint(len(self.foreground), (n_fg,), **g)], pix])
        return self.take(pix, torch.rand(n, 2, **g) if jitter else None)

    def take(self, pix: torch.Tensor, offset: Optional[torch.Tensor] = None) -> RayBatch:
        """The pixels of flat pixel indices [N] and their rays (through ``offset`` [N, 2] in the pixel, default its
        centre; an edge pixel with ``edge_rays`` > 1 through its sub-pixel grid instead)."""
        n = len(pix)
        mask = self.mask[pix].float()
        ray_pixel = torch.arange(n, device=pix.device)
        off = torch.full((n, 2), 0.5, device=pix.device) if offset is None else offset
        f = self.edge_rays
        if f > 1:
            cov = self.coverage[pix]
            edge = ((cov > 0) & (cov < 255)).nonzero().squeeze(1)  # [E]
            mask[edge] = cov[edge].float() / 255.0
            sub = (torch.arange(f, device=pix.device).float() + 0.5) / f
            grid = torch.stack(torch.meshgrid(sub, sub, indexing="xy"), -1).view(-1, 2)  # [f*f, 2]
            keep = torch.ones(n, dtype=torch.bool, device=pix.device)
            keep[edge] = False
            ray_pixel = torch.cat([ray_pixel[keep], edge.repeat_interleave(f * f)])
            off = torch.cat([off[keep], grid.repeat(len(edge), 1)])
        o, d = self.rays(pix[ray_pixel], off)
        vid = self.view_id[pix]
        return RayBatch(
            origins=o,
            dirs=d,
            pixel=ray_pixel,
            rgb=self.rgb[pix].float() / 255.0,
            mask=mask,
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

    def batch(
        self, n: int, fg_ratio: float, generator: Optional[torch.Generator] = None, jitter: bool = False
    ) -> RayBatch:
        """``n`` training pixels, then ``extra_rays`` extra ones (see :meth:`PixelPool.batch`)."""
        a = self.train.batch(n, fg_ratio, generator, jitter)
        b = self.extra.batch(self.extra_rays, fg_ratio, generator, jitter)
        b.pixel = b.pixel + len(a.rgb)
        return RayBatch(**{f.name: torch.cat([getattr(a, f.name), getattr(b, f.name)]) for f in fields(RayBatch)})


RaySource = Union[PixelPool, ExtraRays]  # what a trainer draws its ray batches from
