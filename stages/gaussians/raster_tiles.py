"""Fast tiled compositing: 8x8 pixel tiles, padded chunks of tiles, one matmul + exp per chunk, custom backward.

Layout: each depth-sorted Gaussian is listed for every tile its footprint box touches ((tile, Gaussian) pairs packed
with ``repeat_interleave`` and stably sorted by tile, so each tile's list stays front to back). Tiles are grouped by
list length into padded chunks ``[tiles, 64 pixels, list]`` under an element budget; long lists are walked in depth
chunks that carry the transmittance and stop once every pixel of the chunk has terminated.

The exponent of a pair is a quadratic form in tile-local pixel coordinates (l = pixel centre - tile centre):
``log alpha = log o - q / 2 = phi(l) . psi`` with ``phi = [lx^2, lx ly, ly^2, lx, ly, 1]``, so a chunk's alphas are one
matmul and one exp. The backward uses suffix sums, written as (total - prefix) so depth chunks run in forward order,
and keeps the weights from the forward pass when they fit a memory budget (recomputed otherwise).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from stages.gaussians.raster_project import ALPHA_MAX, ALPHA_MIN, T_MIN, pixel_range

TILE = 8  # tile side in pixels (8x8 beat 16x16 by 1.5-3x on CPU; 4x4 loses to binning)
PIX = TILE * TILE
CHUNK_ELEMENTS = 1 << 20  # target size of one [tiles, 64, list] chunk tensor
MIN_CHUNK_ELEMENTS = 1 << 17  # merge short-list tiles into chunks at least this big (per-chunk overhead)
PAD_RATIO = 0.6  # a chunk holds tiles whose list is at least this fraction of its longest
DEPTH_CHUNK = 256  # longest list slice processed at once
KEEP_ELEMENTS = 1 << 25  # keep the forward weights for backward when their total size is below this (else recompute)
NEG = -1e4  # log-alpha of padding entries
LOG_T_MIN = math.log(T_MIN)


@dataclass
class Chunk:
    """A group of tiles processed together."""

    tiles: Tensor  # [T] tile ids
    pairs: Tensor  # [T, L] pair index per list slot (P = padding)
    gauss: Tensor  # [T, L] Gaussian index per list slot (M = padding)


def _phi(device: torch.device, dtype: torch.dtype) -> Tensor:
    """[64, 6] quadratic-form features of the tile-local pixel centres."""
    i = torch.arange(PIX, device=device)
    lx = (i % TILE).to(dtype) - (TILE - 1) / 2
    ly = (i // TILE).to(dtype) - (TILE - 1) / 2
    return torch.stack([lx * lx, lx * ly, ly * ly, lx, ly, torch.ones_like(lx)], dim=-1)


def bin_pairs(
    means2d: Tensor, extent: Tensor, width: int, height: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """List every depth-sorted Gaussian for each tile its footprint box touches.

    Args:
        means2d: [M, 2] centres (depth sorted, all visible); extent: [M, 2] footprint half sizes.

    Returns:
        gid [P] Gaussian of each pair, tile [P] tile id of each pair (pairs sorted by tile, front to back within a
        tile), counts [TT] pairs per tile, starts [TT] first pair of each tile.
    """
    tw = (width + TILE - 1) // TILE
    th = (height + TILE - 1) // TILE
    lo, hi = pixel_range(means2d, extent, width, height)
    t0 = torch.div(lo, TILE, rounding_mode="floor")
    n = torch.div(hi, TILE, rounding_mode="floor") - t0 + 1  # [M, 2] tiles along x, y
    cnt = n[:, 0] * n[:, 1]
    gid = torch.repeat_interleave(torch.arange(len(cnt), device=cnt.device), cnt)
    off = torch.arange(len(gid), device=cnt.device) - (torch.cumsum(cnt, 0) - cnt)[gid]
    nx = n[gid, 0]
    tile = (t0[gid, 1] + torch.div(off, nx, rounding_mode="floor")) * tw + t0[gid, 0] + off % nx
    tile, perm = torch.sort(tile, stable=True)
    gid = gid[perm]
    counts = torch.bincount(tile, minlength=tw * th)
    starts = torch.cumsum(counts, 0) - counts
    return gid, tile, counts, starts


def plan_chunks(gid: Tensor, counts: Tensor, starts: Tensor) -> list[Chunk]:
    """Group non-empty tiles by list length into padded chunks under the element budget."""
    P, M = len(gid), int(gid.max()) + 1 if len(gid) else 0
    order = torch.argsort(counts, descending=True, stable=True)
    order = order[counts[order] > 0]
    lens = counts[order].cpu().numpy()
    gid_pad = torch.cat([gid, gid.new_full((1,), M)])
    chunks, i = [], 0
    while i < len(lens):
        lmax = int(lens[i])
        per_tile = PIX * min(lmax, DEPTH_CHUNK)
        j_ratio = int(np.searchsorted(-lens, -PAD_RATIO * lmax, side="right"))
        j_min = i + -(-MIN_CHUNK_ELEMENTS // per_tile)
        j = min(max(j_ratio, j_min), i + max(1, CHUNK_ELEMENTS // per_tile), len(lens))
        tiles = order[i:j]
        slot = torch.arange(lmax, device=gid.device)
        pairs = starts[tiles, None] + slot
        pairs = torch.where(slot < counts[tiles, None], pairs, P)
        chunks.append(Chunk(tiles, pairs, gid_pad[pairs]))
        i = j
    return chunks


def _weights(
    psi: Tensor, phi: Tensor, log_T0: Tensor | None, may_clamp: bool
) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
    """Blend weights of one depth slice.

    Args:
        psi: [T, L, 6] pair coefficients; phi: [64, 6]; log_T0: [T, 64, 1] log transmittance before the slice
            (None = 0); may_clamp: whether any alpha can exceed ALPHA_MAX.

    Returns:
        w [T, 64, L] = alpha_i T_i (zero where skipped or terminated); r [T, 64, L] = alpha_i / (1 - alpha_i),
        so that d w_j / d log alpha_i = w_i [i = j] - r_i w_j [j > i] where alpha_i is not clamped;
        clamped [T, 64, L] bool where alpha was clamped at ALPHA_MAX (None if nowhere);
        log_T_end [T, 64, 1] log transmittance after the slice (below log T_MIN where terminated).
    """
    T, L = psi.shape[:2]
    # one GEMM for the whole slice: [64, 6] x [6, T L], read back tile-major
    alpha = torch.exp((phi @ psi.reshape(-1, 6).T).view(PIX, T, L).transpose(0, 1), out=psi.new_empty(T, PIX, L))
    F.threshold_(alpha, ALPHA_MIN, 0.0)
    clamped = None
    if may_clamp:
        clamped = alpha > ALPHA_MAX
        clamped = clamped if bool(clamped.any()) else None
        alpha.clamp_(max=ALPHA_MAX)
    one_minus = 1.0 - alpha
    log_T = torch.cumsum(torch.log(one_minus), dim=2)  # inclusive
    if log_T0 is not None:
        log_T += log_T0
    log_T_end = log_T[..., -1:].clone()
    if bool((log_T_end < LOG_T_MIN).any()):
        alpha.mul_(log_T >= LOG_T_MIN)  # early termination: drop the pair that would push T below T_MIN, and all after
    r = alpha.div_(one_minus)
    w = log_T.exp_().mul_(r)  # T_incl alpha / (1 - alpha) = T_excl alpha
    return w, r, clamped, log_T_end


class _TiledComposite(torch.autograd.Function):
    """sum_i w_i [f_i, 1] per pixel for all tiles; inputs are pair coefficients psi and per-Gaussian features."""

    @staticmethod
    def forward(ctx, psi: Tensor, features: Tensor, chunks: list[Chunk], n_tiles: int, may_clamp: bool) -> Tensor:
        phi = _phi(psi.device, psi.dtype)
        psi_pad = torch.cat([psi, psi.new_tensor([0, 0, 0, 0, 0, NEG])[None]])
        f_pad = _pad_features(features)  # [M + 1, C + 1]
        out = psi.new_zeros(n_tiles, PIX, f_pad.shape[1])
        grad = any(ctx.needs_input_grad)
        keep = grad and sum(c.pairs.numel() for c in chunks) * PIX <= KEEP_ELEMENTS
        saved, steps = [], []
        for ch in chunks:
            log_T0, acc = None, 0.0
            for k, s in enumerate(range(0, ch.pairs.shape[1], DEPTH_CHUNK)):
                sl = slice(s, s + DEPTH_CHUNK)
                w, r, clamped, log_T0 = _weights(_rows(psi_pad, ch.pairs[:, sl]), phi, log_T0, may_clamp)
                acc = acc + torch.bmm(w, _rows(f_pad, ch.gauss[:, sl]))
                if keep:
                    saved.append((w, r, clamped))
                if not bool((log_T0 >= LOG_T_MIN).any()):
                    break
            steps.append(k + 1)
            out.index_copy_(0, ch.tiles, acc)
        ctx.chunks, ctx.steps, ctx.saved_steps, ctx.may_clamp = chunks, steps, saved if keep else None, may_clamp
        ctx.save_for_backward(psi, features, out)
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        psi, features, out = ctx.saved_tensors
        phi = _phi(psi.device, psi.dtype)
        psi_pad = torch.cat([psi, psi.new_tensor([0, 0, 0, 0, 0, NEG])[None]])
        f_pad = _pad_features(features)
        d_psi = psi.new_zeros(len(psi) + 1, 6)
        d_f = features.new_zeros(f_pad.shape)
        saved = iter(ctx.saved_steps) if ctx.saved_steps is not None else None
        for ch, n_steps in zip(ctx.chunks, ctx.steps):
            G = grad_out.index_select(0, ch.tiles)  # [T, 64, C + 1]
            rest = (G * out.index_select(0, ch.tiles)).sum(dim=-1, keepdim=True)  # [T, 64, 1] sum_j w_j g_j still ahead
            log_T0 = None
            for k in range(n_steps):
                sl = slice(k * DEPTH_CHUNK, (k + 1) * DEPTH_CHUNK)
                pairs, gauss = ch.pairs[:, sl], ch.gauss[:, sl]
                f = _rows(f_pad, gauss)  # [T, L, C + 1]
                if saved is not None:
                    w, r, clamped = next(saved)
                else:
                    w, r, clamped, log_T0 = _weights(_rows(psi_pad, pairs), phi, log_T0, ctx.may_clamp)
                wg = torch.bmm(G, f.transpose(1, 2)).mul_(w)  # [T, 64, L] w_i dL/dw_i
                suffix = rest - torch.cumsum(wg, dim=2)  # sum_{j > i} w_j dL/dw_j
                rest = suffix[..., -1:].clone()
                d_log_alpha = torch.addcmul(wg, suffix, r, value=-1.0)
                if clamped is not None:
                    d_log_alpha.masked_fill_(clamped, 0.0)
                d_psi.index_copy_(0, pairs.reshape(-1), torch.matmul(d_log_alpha.transpose(1, 2), phi).reshape(-1, 6))
                d_f.index_add_(0, gauss.reshape(-1), torch.bmm(w.transpose(1, 2), G).reshape(-1, G.shape[-1]))
        return d_psi[:-1], d_f[:-1, :-1], None, None, None


def _rows(x: Tensor, index: Tensor) -> Tensor:
    """x[index] for a 2D x and an index of any shape (index_select is faster than advanced indexing)."""
    return x.index_select(0, index.reshape(-1)).view(*index.shape, x.shape[1])


def _pad_features(features: Tensor) -> Tensor:
    """[M + 1, C + 1]: features with a ones column (accumulates alpha) and a zero padding row."""
    f = torch.cat([features, features.new_ones(len(features), 1)], dim=1)
    return torch.cat([f, f.new_zeros(1, f.shape[1])])


def composite_tiled(
    means2d: Tensor,  # [M, 2] depth-sorted visible Gaussians
    conics: Tensor,  # [M, 3]
    opacities: Tensor,  # [M]
    features: Tensor,  # [M, C]
    extent: Tensor,  # [M, 2] footprint half sizes (no grad)
    width: int,
    height: int,
) -> tuple[Tensor, Tensor]:
    """Tiled front-to-back compositing, same result as ``composite_dense``.

    Returns:
        feats [H, W, C] = sum_i w_i f_i and alpha [H, W] = sum_i w_i.
    """
    tw = (width + TILE - 1) // TILE
    th = (height + TILE - 1) // TILE
    C = features.shape[1]
    if len(means2d) == 0:
        z = features.new_zeros(height, width, C + 1) + 0.0 * features.sum() + 0.0 * means2d.sum()
        return z[..., :C], z[..., C]
    with torch.no_grad():
        gid, tile, counts, starts = bin_pairs(means2d.detach(), extent, width, height)
        chunks = plan_chunks(gid, counts, starts)
        centre = torch.stack([tile % tw, torch.div(tile, tw, rounding_mode="floor")], dim=-1)
        centre = centre.to(means2d.dtype) * TILE + TILE / 2  # [P, 2]
    per_pair = torch.cat([means2d, conics, torch.log(opacities)[:, None]], dim=1).index_select(0, gid)  # [P, 6]
    mx, my, a, b, c, log_o = (per_pair - F.pad(centre, (0, 4))).unbind(-1)  # centre relative to the tile centre
    bx = a * mx + b * my
    by = b * mx + c * my
    psi = torch.stack([-0.5 * a, -b, -0.5 * c, bx, by, log_o - 0.5 * (bx * mx + by * my)], dim=-1)  # [P, 6]
    may_clamp = bool(opacities.max() > ALPHA_MAX)
    out = _TiledComposite.apply(psi, features, chunks, tw * th, may_clamp)  # [TT, 64, C + 1]
    img = out.reshape(th, tw, TILE, TILE, C + 1).permute(0, 2, 1, 3, 4).reshape(th * TILE, tw * TILE, C + 1)
    img = img[:height, :width]
    return img[..., :C], img[..., C]
