"""Benchmark of the SDF stages: training throughput at the coarse and fine settings, demo-preset wall times, memory.

1. Demo presets (configs/demo.yaml over configs/default.yaml) on the built-in demo scene (128 px, 10 training views):
   CoarseSDF, ExtractMesh, FineSDF without extra views (``fine_plain``) and with 10 extra views (rendered from the
   coarse SDF at jittered training poses, standing in for the 3DGS novel views). Wall time, test PSNR and Chamfer
   distance to the GT mesh of each stage.
2. Throughput of one training step at the paper settings (coarse: 96^3, 8192 rays; fine: 256^3, 8192 rays, dual
   colour net) and at the demo settings, started from the demo's coarse SDF at mid-schedule sharpness: rays/s,
   evaluated samples/s (after empty-space skipping and weight culling), marched candidates per ray.
Each measurement runs in a fresh subprocess; memory is its peak RSS (CPU) or peak allocated CUDA memory.

Usage: ``.venv/bin/python bench/sdf.py [--device cuda] [--threads N] [--steps 5] [--skip-demo]``
Writes bench/results/sdf.md and bench/results/sdf.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.config import load_config  # noqa: E402
from stages.common import config_from_dict  # noqa: E402
from stages.scene.model import Scene, View  # noqa: E402
from stages.sdf import CoarseSDFConfig, FineSDFConfig, MeshConfig, load_model, render_sdf  # noqa: E402
from stages.sdf import render as R  # noqa: E402
from stages.sdf import run_coarse_sdf, run_extract_mesh, run_fine_sdf  # noqa: E402
from stages.sdf.coarse import with_start_sharpness  # noqa: E402
from stages.sdf.color import ColorModel  # noqa: E402
from stages.sdf.fine import initial_model as fine_initial_model  # noqa: E402
from stages.sdf.rays import PixelPool  # noqa: E402
from stages.sdf.train import Trainer  # noqa: E402
from run_info import stamp, stamp_line  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


def preset(name: str, section: str) -> dict:
    """Section ``section`` of configs/<name>.yaml loaded over the defaults (``FOLLOWS`` keys resolved)."""
    return dict(load_config(f"configs/{name}.yaml")[section])


def demo_scene(work: Path) -> Path:
    """Prepared demo scene (stages/scene/demo.py) with the demo preset's generator settings."""
    from stages.scene.config import DemoSceneConfig, SceneConfig
    from stages.scene.prepare import run_prepare_scene

    out = work / "scene"
    if not (out / "scene.json").exists():
        out.mkdir(parents=True, exist_ok=True)
        run_prepare_scene(
            "demo",
            config_from_dict(SceneConfig, preset("demo", "scene")),
            config_from_dict(DemoSceneConfig, preset("demo", "demo")),
            out,
        )
    return out


def extra_views(scene_dir: Path, coarse_dir: Path, out: Path, n: int = 10, seed: int = 0) -> Path:
    """``n`` views rendered from the coarse SDF at jittered training poses, written as a scene with split extra."""
    import cv2

    scene = Scene.load(scene_dir)
    model = load_model(coarse_dir / "sdf.h5", coarse_dir / "color.pt")
    rng = np.random.default_rng(seed)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(exist_ok=True)
    views = []
    for i in range(n):
        src = scene.train_views[i % len(scene.train_views)]
        angle = rng.uniform(-0.15, 0.15)
        rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
        c2w = src.c2w.copy()
        c2w[:3] = rot @ c2w[:3]
        v = View(f"extra_{i:03d}", src.K, c2w, src.width, src.height, out / "images" / f"extra_{i:03d}.png",
                 out / "masks" / f"extra_{i:03d}.png", split="extra")  # fmt: skip
        img = render_sdf(model, v, scene.background_rgb)
        cv2.imwrite(str(v.image), cv2.cvtColor((img["rgb"] * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(v.mask), ((img["acc"] > 0.5) * 255).astype(np.uint8))
        views.append(v)
    Scene("extra", out, views, scene.bbox, background=scene.background).save()
    return out


def peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_demo(work: Path, device: torch.device) -> dict:
    """Wall times of the demo presets."""
    scene = demo_scene(work)
    coarse_cfg = config_from_dict(CoarseSDFConfig, preset("demo", "coarse_sdf"))
    mesh_cfg = config_from_dict(MeshConfig, preset("demo", "mesh"))
    fine_cfg = config_from_dict(FineSDFConfig, preset("demo", "fine_sdf"))
    out = {}
    for name in ("coarse", "mesh", "fine_plain", "fine"):
        shutil.rmtree(work / name, ignore_errors=True)
        (work / name).mkdir()
    t = time.perf_counter()
    res = run_coarse_sdf(scene, coarse_cfg, work / "coarse", device=device)
    out["coarse"] = {"seconds": time.perf_counter() - t, "test_psnr": res.test_psnr, "train_psnr": res.final_psnr,
                     "grid": res.grid_shape, "iterations": res.iterations, "rays_per_second": res.rays_per_second}
    t = time.perf_counter()
    mesh = run_extract_mesh(work / "coarse" / "sdf.h5", mesh_cfg, work / "mesh")
    out["mesh"] = {"seconds": time.perf_counter() - t, "faces": mesh.n_faces, "components": mesh.n_components,
                   "watertight": mesh.watertight}
    extra = extra_views(scene, work / "coarse", work / "extra")
    for name, dirs in (("fine_plain", []), ("fine", [extra])):  # without / with the extra views
        t = time.perf_counter()
        fine = run_fine_sdf(scene, work / "coarse" / "sdf.h5", fine_cfg, mesh_cfg, work / name, dirs, device=device)
        out[name] = {"seconds": time.perf_counter() - t, "test_psnr": fine.test_psnr, "train_psnr": fine.final_psnr,
                     "grid": fine.grid_shape, "iterations": fine.iterations, "rays_per_second": fine.rays_per_second,
                     "extra_views": fine.n_extra_views, "mesh_faces": fine.mesh["n_faces"],
                     "components": fine.mesh["n_components"], "mesh_watertight": fine.mesh["watertight"]}  # fmt: skip
    for name in ("coarse", "fine_plain", "fine"):
        out[name]["chamfer_gt"] = chamfer_to_gt(scene, work / ("mesh" if name == "coarse" else name) / "mesh.ply")
    return out


def chamfer_to_gt(scene_dir: Path, mesh_path: Path, n: int = 20000) -> float | None:
    """Symmetric mean nearest-surface-point distance to the scene's GT mesh (normalised units)."""
    import trimesh
    from scipy.spatial import cKDTree

    gt = Scene.load(scene_dir).gt_mesh
    if gt is None or not mesh_path.exists():
        return None
    a = trimesh.load(gt).sample(n, seed=0)
    b = trimesh.load(mesh_path).sample(n, seed=0)
    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2)


def measure(kind: str, resolution: int, rays: int, steps: int, work: Path, device: torch.device) -> dict:
    """Mean time of ``steps`` training steps from the demo's coarse SDF at mid-schedule sharpness."""
    scene = Scene.load(work / "scene")
    if kind == "coarse":
        cfg = with_start_sharpness(CoarseSDFConfig(resolution=resolution, batch_rays=rays, iterations=2 * steps), None)
        cfg.inv_s_start = cfg.inv_s_end = (cfg.inv_s_start + cfg.inv_s_end) / 2
        fcfg = FineSDFConfig(resolution_start=resolution, resolution=resolution, upsample_at_frac=())
        model = fine_initial_model(work / "coarse" / "sdf.h5", fcfg, device)  # the demo SDF at this resolution
        model.features = model.features.new_zeros(model.geom.n_points, cfg.feature_channels)
        model.color = ColorModel("feature", cfg.feature_channels, cfg.net_width, cfg.net_depth, cfg.viewdir_freqs)
        model.color.to(device)
    else:
        cfg = FineSDFConfig(resolution_start=resolution, resolution=resolution, batch_rays=rays, upsample_at_frac=(),
                            iterations=2 * steps)  # fmt: skip
        cfg.inv_s_start = cfg.inv_s_end = (cfg.inv_s_start + cfg.inv_s_end) / 2
        model = fine_initial_model(work / "coarse" / "sdf.h5", cfg, device)
    pool = PixelPool(scene.train_views, [1.0] * len(scene.train_views), device, cfg.edge_rays)
    trainer = Trainer(model, pool, cfg, scene.background_rgb, geo_rgb_weight=1.0 if kind == "fine" else 0.0)
    candidates = []
    march = R.march

    def counting_march(*a, **k):
        s = march(*a, **k)
        candidates.append(len(s.t))
        return s

    R.march = counting_march
    for it in range(2):
        trainer.step(it)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    sync()
    candidates.clear()
    samples = 0
    t = time.perf_counter()
    for it in range(steps):
        samples += trainer.step(it).samples
    sync()
    dt = (time.perf_counter() - t) / steps
    return {
        "kind": kind,
        "resolution": resolution,
        "grid": list(model.geom.shape),
        "rays": rays,
        "step_s": dt,
        "rays_per_s": rays / dt,
        "samples_per_s": samples / steps / dt,
        "samples_per_ray": samples / steps / rays,
        "candidates_per_ray": float(np.mean(candidates)) / rays,
        "peak_mb": peak_memory_mb(device),
    }


def subprocess_measure(args, kind: str, resolution: int, rays: int, work: Path) -> dict:
    cmd = [sys.executable, __file__, "--one", f"{kind},{resolution},{rays}", "--work", str(work),
           "--device", args.device, "--steps", str(args.steps)] + (["--threads", str(args.threads)] if args.threads else [])  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def write_report(result: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "sdf.json").write_text(json.dumps({**stamp(), **result}, indent=1))
    lines = [
        "# SDF stages benchmark",
        "",
        stamp_line(),
        "",
        f"Machine: {result['machine']}; torch {result['torch']}; device {result['device']}; threads {result['threads']}.",
        f"Command: `{result['command']}`",
        "",
        "## Training step throughput (from the demo's coarse SDF, mid-schedule sharpness)",
        "",
        "| setting | grid | rays | step (s) | rays/s | samples/s | samples/ray | marched/ray | peak MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in result["throughput"]:
        lines.append(
            f"| {m['kind']} {m['resolution']}^3 | {'x'.join(map(str, m['grid']))} | {m['rays']} | {m['step_s']:.3f} | "
            f"{m['rays_per_s']:.0f} | {m['samples_per_s']:.0f} | {m['samples_per_ray']:.1f} | "
            f"{m['candidates_per_ray']:.1f} | {m['peak_mb']:.0f} |"
        )
    if result.get("demo"):
        d = result["demo"]
        lines += ["", "## Demo presets (configs/demo.yaml, demo scene 128 px, 10 training views)", "",
                  "| stage | wall (s) | details |", "|---|---|---|"]  # fmt: skip
        for name, v in d.items():
            details = ", ".join(f"{k} {v[k]:.3g}" if isinstance(v[k], float) else f"{k} {v[k]}" for k in v if k != "seconds")
            lines.append(f"| {name} | {v['seconds']:.1f} | {details} |")
    lines += ["", "Notes: samples/s counts the samples evaluated with autograd (after empty-space skipping and weight",
              "culling); marched/ray counts the candidates of the cheap first pass. The machine is shared, so",
              "timings vary between runs by up to 2x. chamfer_gt: symmetric mean distance between 20k samples of the",
              "cleaned mesh and of the GT mesh (normalised units, the mug is 1 tall); all cameras look from 21-28 deg",
              "above, so the mug's bottom and inside are barely observed and dominate what is left.", ""]  # fmt: skip
    (RESULTS / "sdf.md").write_text("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    p.add_argument("--steps", type=int, default=5, help="timed training steps per setting")
    p.add_argument("--skip-demo", action="store_true", help="reuse the demo outputs of a previous run in --work")
    p.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "bench_sdf"))
    p.add_argument("--one", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    work = Path(args.work)
    if args.one:
        kind, res, rays = args.one.split(",")
        print(json.dumps(measure(kind, int(res), int(rays), args.steps, work, device)))
        return
    work.mkdir(parents=True, exist_ok=True)
    demo = None
    if not args.skip_demo or not (work / "coarse" / "sdf.h5").exists():
        demo = run_demo(work, device)
        (work / "demo.json").write_text(json.dumps(demo))
    elif (work / "demo.json").exists():
        demo = json.loads((work / "demo.json").read_text())
    coarse_demo = preset("demo", "coarse_sdf")
    fine_demo = preset("demo", "fine_sdf")
    settings = [
        ("coarse", 96, 8192),
        ("fine", 256, 8192),
        ("coarse", coarse_demo.get("resolution", 96), coarse_demo.get("batch_rays", 8192)),
        ("fine", fine_demo.get("resolution", 256), fine_demo.get("batch_rays", 8192)),
    ]
    throughput = [subprocess_measure(args, *s, work) for s in settings]
    write_report({
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "torch": torch.__version__,
        "device": args.device,
        "threads": args.threads or torch.get_num_threads(),
        "command": "python bench/sdf.py " + " ".join(sys.argv[1:]),
        "throughput": throughput,
        "demo": demo,
    })  # fmt: skip
    print((RESULTS / "sdf.md").read_text())


if __name__ == "__main__":
    main()
