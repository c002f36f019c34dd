"""Benchmark of the Gaussian rasterizer: forward + backward time and peak memory, tiled vs a per-tile dense baseline.

Scene (a fresh 3DGS start): N points on the unit sphere seen from distance 3 (focal 1.2 x width), isotropic scale =
mean distance to the 3 nearest neighbours, opacity 0.1, SH degree 3 (random DC, zero higher bands).
Each measurement runs in a fresh subprocess; memory is the peak RSS (``ru_maxrss``) minus the RSS once the scene is
built (before the warm-up render), i.e. everything render + backward allocated at its worst moment.

Usage: ``.venv/bin/python bench/rasterizer.py [--device cuda] [--runs 5]``
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stages.gaussians.raster_project import ALPHA_MAX, ALPHA_MIN, T_MIN, project, thin_axis_normals, view_colors  # noqa: E402,E501
from stages.gaussians.raster_tiles import PIX, TILE, bin_pairs, plan_chunks  # noqa: E402
from stages.gaussians.rasterize import rasterize  # noqa: E402
from stages.gaussians.sh import RGB2SH  # noqa: E402
from run_info import stamp, stamp_line  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = [(128, 5_000), (128, 20_000), (128, 50_000), (256, 5_000), (256, 20_000), (256, 50_000)]
TARGETS = {(128, 20_000): 0.15, (256, 50_000): 0.40}  # seconds, 2-core CPU, float32


def make_scene(n: int, size: int, device: torch.device, seed: int = 0) -> dict:
    """Fresh-start scene: points on the unit sphere, kNN scales, opacity 0.1, SH degree 3."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    dist, _ = cKDTree(pts).query(pts, k=4)
    scale = dist[:, 1:].mean(axis=1)
    f32 = dict(dtype=torch.float32, device=device)
    sh = torch.zeros(n, 16, 3, **f32)
    sh[:, 0] = RGB2SH(torch.as_tensor(rng.uniform(size=(n, 3)), **f32))
    viewmat = torch.eye(4, **f32)
    viewmat[2, 3] = 3.0  # camera at (0, 0, -3) looking along +z at the origin
    focal = 1.2 * size
    return dict(
        means=torch.as_tensor(pts, **f32),
        quats=torch.as_tensor(rng.normal(size=(n, 4)), **f32),
        scales=torch.as_tensor(np.repeat(scale[:, None], 3, axis=1), **f32),
        opacities=torch.full((n,), 0.1, **f32),
        sh=sh,
        sh_degree=3,
        viewmat=viewmat,
        K=torch.tensor([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1]], **f32),
        width=size,
        height=size,
    )


def render_dense_tiles(means, quats, scales, opacities, sh, sh_degree, viewmat, K, width, height):
    """Per-tile dense baseline: every pixel of a tile against every Gaussian listed for it, plain autograd."""
    proj = project(means, quats, scales, opacities, viewmat, K, width, height, 0.01, 0.3)
    idx = torch.nonzero(proj.visible).squeeze(-1)
    idx = idx[torch.argsort(proj.depths.detach()[idx], stable=True)]
    c = proj.cam_center
    feats = torch.cat([view_colors(sh[idx], sh_degree, means[idx], c), proj.depths[idx, None],
                       thin_axis_normals(proj.rotmats[idx], scales[idx], means[idx], c)], dim=-1)
    m2d, con, op = proj.means2d[idx], proj.conics[idx], opacities[idx]
    C, tw, th = feats.shape[1], (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    with torch.no_grad():
        gid, _, counts, starts = bin_pairs(m2d.detach(), proj.extent[idx], width, height)
        chunks = plan_chunks(gid, counts, starts)
    pad = lambda x, v: torch.cat([x, x.new_full((1,) + x.shape[1:], v)])  # noqa: E731
    m2d, con, op, feats = pad(m2d, 0.0), pad(con, 0.0), pad(op, 0.0), pad(feats, 0.0)
    i = torch.arange(PIX, device=means.device)
    local = torch.stack([i % TILE, i // TILE], dim=-1).to(means.dtype) + 0.5  # [64, 2]
    out = means.new_zeros(tw * th, PIX, C + 1)
    for ch in chunks:
        origin = torch.stack([ch.tiles % tw, ch.tiles // tw], dim=-1).to(means.dtype) * TILE  # [T, 2]
        d = (origin[:, None, None] + local[None, :, None]) - m2d[ch.gauss][:, None]  # [T, 64, L, 2]
        c = con[ch.gauss][:, None]  # [T, 1, L, 3]
        q = c[..., 0] * d[..., 0] ** 2 + 2 * c[..., 1] * d[..., 0] * d[..., 1] + c[..., 2] * d[..., 1] ** 2
        a = op[ch.gauss][:, None] * torch.exp(-0.5 * q)
        a = torch.where(a >= ALPHA_MIN, a.clamp(max=ALPHA_MAX), torch.zeros_like(a))
        a = a * (torch.cumprod(1 - a, dim=2).detach() >= T_MIN)
        T = torch.cumprod(torch.cat([torch.ones_like(a[..., :1]), 1 - a[..., :-1]], dim=2), dim=2)
        w = a * T  # [T, 64, L]
        out = out.index_put((ch.tiles,), torch.cat([w @ feats[ch.gauss], w.sum(-1, keepdim=True)], dim=-1))
    img = out.reshape(th, tw, TILE, TILE, C + 1).permute(0, 2, 1, 3, 4).reshape(th * TILE, tw * TILE, C + 1)
    return img[:height, :width]


def check_baseline() -> float:
    """Max abs difference between the tiled renderer and the baseline (they compute the same thing)."""
    scene = make_scene(5000, 128, torch.device("cpu"))
    with torch.no_grad():
        out = rasterize(**scene)
        fast = torch.cat([out.rgb, out.depth[..., None], out.normal, out.alpha[..., None]], dim=-1)
        return float((fast - render_dense_tiles(**scene)).abs().max())


def _loss_fast(scene: dict) -> torch.Tensor:
    out = rasterize(**scene)
    return out.rgb.sum() + out.alpha.sum() + out.depth.sum() + out.normal.sum()


def _loss_baseline(scene: dict) -> torch.Tensor:
    return render_dense_tiles(**scene).sum()


def _measure(method: str, size: int, n: int, device: str, runs: int, threads: int, queue) -> None:
    if threads > 0:
        torch.set_num_threads(threads)
    dev = torch.device(device)
    scene = make_scene(n, size, dev)
    params = [scene[k].requires_grad_(True) for k in ("means", "quats", "scales", "opacities", "sh")]
    loss_fn = _loss_fast if method == "tiled" else _loss_baseline
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    rss0 = psutil.Process().memory_info().rss  # scene built, nothing rendered yet
    loss_fn(scene).backward()  # warm-up
    for p in params:
        p.grad = None
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    times, cpu = [], []
    for _ in range(runs):
        sync()
        t, c = time.perf_counter(), time.process_time()
        loss_fn(scene).backward()
        sync()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        for p in params:
            p.grad = None
    if dev.type == "cuda":
        mem = (torch.cuda.max_memory_allocated() - base) / 2**20
    else:
        mem = max(0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss0) / 2**20
    with torch.no_grad():
        proj = project(**{k: scene[k] for k in ("means", "quats", "scales", "opacities", "viewmat", "K", "width",
                                                "height")}, near=0.01, eps2d=0.3)
        gid, _, _, _ = bin_pairs(proj.means2d[proj.visible], proj.extent[proj.visible], size, size)
    queue.put(dict(time_s=statistics.median(times), cpu_s=statistics.median(cpu), peak_mb=mem, pairs=len(gid), threads=torch.get_num_threads()))


def measure(method: str, size: int, n: int, device: str, runs: int, threads: int) -> dict:
    """Run one measurement in a fresh subprocess (clean peak-memory counter)."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_measure, args=(method, size, n, device, runs, threads, q))
    p.start()
    res = q.get()
    p.join()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--runs", type=int, default=5, help="timed runs per configuration (median reported)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the per-tile dense baseline")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    check = check_baseline()
    rows = []
    for size, n in CONFIGS:
        fast = measure("tiled", size, n, args.device, args.runs, args.threads)
        base = None if args.no_baseline else measure("dense_tiles", size, n, args.device, max(1, args.runs // 2),
                                                     args.threads)
        rows.append(dict(size=size, n=n, pairs=fast["pairs"], tiled_s=fast["time_s"], tiled_cpu_s=fast["cpu_s"],
                         tiled_mb=fast["peak_mb"],
                         baseline_s=base and base["time_s"], baseline_mb=base and base["peak_mb"],
                         target_s=TARGETS.get((size, n)), threads=fast["threads"]))
        print(rows[-1], flush=True)
    threads = rows[-1]["threads"]
    wait = os.environ.get("OMP_WAIT_POLICY", "default")
    dev = args.device if args.device != "cpu" else f"cpu ({psutil.cpu_count()} cores, {threads} threads, OMP_WAIT_POLICY={wait})"
    lines = [
        f"# Rasterizer benchmark ({dev}, torch {torch.__version__}, {platform.processor() or platform.machine()})",
        "",
        stamp_line(),
        "",
        "Forward + backward of rgb/alpha/depth/normal, float32, median of "
        f"{args.runs} runs after a warm-up (baseline: {max(1, args.runs // 2)}). Memory = peak RSS above the",
        "built scene (CPU, ru_maxrss in a fresh subprocess) or peak CUDA allocation delta.",
        "Scene: N points on the unit sphere from distance 3, kNN scales, opacity 0.1, SH degree 3.",
        "Baseline = per-tile dense compositing (every pixel of a tile vs every Gaussian of its list, plain autograd).",
        "The CPU is shared with other engineers' jobs, so wall times are noisy upper bounds; 'CPU s' is the process",
        "CPU time (summed over threads), less sensitive to the load.",
        f"1-min load average at start / end of this run: {load0:.1f} / {os.getloadavg()[0]:.1f}.",
        f"Check: max |tiled - baseline| on 128^2 / 5k = {check:.2e}.",
        "",
        "| image | N | pairs | tiled s | tiled CPU s | baseline s | speed-up | tiled MB | baseline MB | target s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    for r in rows:
        ratio = None if r["baseline_s"] is None else r["baseline_s"] / r["tiled_s"]
        lines.append(
            f"| {r['size']}^2 | {r['n']} | {r['pairs']} | {r['tiled_s']:.3f} | {r['tiled_cpu_s']:.3f} | "
            f"{fmt(r['baseline_s'], '.3f')} | "
            f"{fmt(ratio, '.1f')}x | {r['tiled_mb']:.0f} | {fmt(r['baseline_mb'], '.0f')} | {fmt(r['target_s'], '')} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    RESULTS.mkdir(exist_ok=True)
    suffix = "" if args.device == "cpu" else f"_{args.device.replace(':', '')}"
    (RESULTS / f"rasterizer{suffix}.md").write_text(text)
    (RESULTS / f"rasterizer{suffix}.json").write_text(json.dumps(dict(**stamp(), device=dev, runs=args.runs, rows=rows), indent=2))


if __name__ == "__main__":
    main()
