"""Benchmark of the whole SurfaceSplat cycle on one scene: wall time per stage, whole cycle, cached rerun, pictures.

    .venv/bin/python bench/pipeline.py [--scene demo] [--config configs/demo.yaml ...] [--workdir /tmp/bench-pipeline]
                                       [--cycles 1] [--target-s 600] [--name pipeline]
    # DTU scan24 on a CPU (configs/dtu_cpu.yaml): target one cycle <= 30 min on 2 cores
    .venv/bin/python bench/pipeline.py --scene ../shared/data/dtu_scan24 --config configs/dtu.yaml \
        --config configs/dtu_cpu.yaml --target-s 1800 --name dtu_cpu

Runs the command in a fresh work directory, reads every stage's manifest (wall_time_s, device, held-out PSNR), then
reruns the identical command and times it (target: no work, < 3 s). Writes bench/results/<name>.md and .json, and
bench/results/<name>.jpg: the coarse and the final mesh from the report's 4 preview directions (ground truth first
when the scene has one) and the first held-out view beside the coarse SDF, fine SDF and 3DGS renders of it.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pictures import mesh_strips, render_strip, write_picture  # noqa: E402
from run_info import stamp, stamp_line  # noqa: E402
from stages.scene.model import Scene  # noqa: E402

RESULTS = ROOT / "bench" / "results"
TARGET_RERUN_S = 3.0
RENDERED = ["CoarseSDF", "FineSDF", "TrainGaussians"]  # stages whose renders/test/ the picture shows


def run(args: list[str]) -> float:
    start = time.time()
    subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.time() - start


def stage_dirs(scene_dir: Path) -> list[tuple[dict[str, Any], Path]]:
    """(manifest, folder) of every finished stage, in the order they finished."""
    found = [(json.loads(m.read_text()), m.parent) for m in scene_dir.glob("*/*/manifest.json")]
    return sorted(found, key=lambda item: item[0]["finished"])


def picture(stages: list[tuple[dict[str, Any], Path]], out: Path) -> None:
    """Coarse and final meshes from 4 directions and the first held-out view vs the renders, as one JPEG."""
    last = {m["stage"]: folder for m, folder in stages}  # the last run of each stage (the final cycle)
    first = {}
    for m, folder in stages:
        first.setdefault(m["stage"], folder)
    # a cycle whose 3DGS starts from random points reads no coarse mesh, so ExtractMesh may not have run
    meshes = [("coarse SDF", first["ExtractMesh"] / "mesh.ply")] if "ExtractMesh" in first else []
    meshes.append(("fine SDF", last["FineSDF"] / "mesh.ply"))
    strips = mesh_strips(last["PrepareScene"], meshes)
    tests = sorted((last["FineSDF"] / "renders" / "test").glob("*.png"))
    if tests:
        view = next(v for v in Scene.load(last["PrepareScene"]).views if v.name == tests[0].stem)
        renders = [("held out: photo", view.image)]
        renders += [(f"{stage} render", last[stage] / "renders" / "test" / tests[0].name) for stage in RENDERED
                    if stage in last and (last[stage] / "renders" / "test" / tests[0].name).exists()]
        strips.append(render_strip(renders, strips[0].shape[0] if strips else 240))
    write_picture(strips, out)


def dtu_alignment(source: Path, mesh_path: Path, views: list[str], scale: float = 0.25) -> dict[str, Any]:
    """How well the world-frame ``result/mesh.ply`` lines up with a DTU source's own cameras: each named view's
    silhouette of the mesh, projected with the source's ``world_mat`` (not the pipeline's cameras) at ``scale`` of the
    image size, against the source's mask, as IoU."""
    import cv2
    import numpy as np
    import trimesh

    cams = np.load(source / "cameras_sphere.npz")
    masks = sorted((source / "mask").iterdir())
    mesh = trimesh.load(mesh_path, process=False)
    homog = np.c_[mesh.vertices, np.ones(len(mesh.vertices))]  # [N, 4] world (DTU millimetres)
    ious = {}
    for name in views:
        i = int(name)
        mask = cv2.imread(str(masks[i]), cv2.IMREAD_GRAYSCALE)
        mask = cv2.resize(mask, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) > 127
        uvw = homog @ cams[f"world_mat_{i}"][:3].T  # [N, 3]
        uv = np.round(uvw[:, :2] / uvw[:, 2:] * scale * 16).astype(np.int32)  # 4 fractional bits for fillPoly
        silhouette = np.zeros(mask.shape, np.uint8)
        cv2.fillPoly(silhouette, list(uv[mesh.faces]), 1, shift=4)
        ious[name] = float((mask & (silhouette > 0)).sum() / max((mask | (silhouette > 0)).sum(), 1))
    return {"mean_iou": float(np.mean(list(ious.values()))), "per_view": ious}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="demo", help="demo or a scene folder")
    parser.add_argument("--config", action="append", help="config files (repeatable; default configs/demo.yaml)")
    parser.add_argument("--workdir", default="/tmp/bench-pipeline")
    parser.add_argument("--cycles", type=int, default=1)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--target-s", type=float, default=600.0, help="target wall time of one cycle (s)")
    parser.add_argument("--name", default="pipeline", help="results stem: bench/results/<name>.md / .json / .jpg")
    args = parser.parse_args()
    configs = args.config or ["configs/demo.yaml"]
    ran_at = stamp()  # before this bench writes into bench/results (which would mark the tree dirty)
    stem = args.name if args.cycles == 1 else f"{args.name}_{args.cycles}cycles"
    workdir = Path(args.workdir)
    shutil.rmtree(workdir, ignore_errors=True)
    cmd = ["run", "SurfaceSplatCycle", "--scene", args.scene, "--workdir", str(workdir), "--cycles", str(args.cycles),
           "--set", f"device={args.device}"]
    for c in configs:
        cmd += ["--config", c]
    total = run(cmd)
    rerun = run(cmd)

    scene_dir = next(p.parent for p in workdir.glob("*/result"))
    stages = stage_dirs(scene_dir)
    rows = [{"stage": m["stage"], "signature": m["signature"], "wall_time_s": m["wall_time_s"], "device": m["device"],
             "test_psnr": m["figures"].get("test_psnr")} for m, _ in stages]
    metrics = json.loads((scene_dir / "result" / "metrics.json").read_text())
    target = args.target_s * args.cycles
    summary = {
        "scene": args.scene,
        "config": configs,
        "cycles": args.cycles,
        "total_s": round(total, 1),
        "rerun_s": round(rerun, 2),
        "target_cycle_s": target,
        "target_rerun_s": TARGET_RERUN_S,
        "stages": rows,
        "metrics": {"chamfer": (metrics.get("mesh") or {}).get("chamfer"),
                    "psnr": ((metrics.get("images") or {}).get("mean") or {}).get("psnr")},
    }
    picture(stages, RESULTS / f"{stem}.jpg")
    source = Path(args.scene)
    if (source / "cameras_sphere.npz").exists():  # a DTU source: check the world-frame mesh against its own cameras
        prepared = [folder for m, folder in stages if m["stage"] == "PrepareScene"][-1]
        held_out = [v.name for v in Scene.load(prepared).test_views]
        summary["dtu_alignment"] = dtu_alignment(source, scene_dir / "result" / "mesh.ply", held_out)
    psnr = [f"{r['test_psnr']:.2f}" if r["test_psnr"] is not None else "" for r in rows]
    lines = [
        f"# Pipeline benchmark ({args.scene}, {' + '.join(configs)}, {args.cycles} cycle(s), device {args.device})",
        "",
        "| stage | signature | wall time (s) | held-out PSNR | device |",
        "|---|---|---|---|---|",
        *[f"| {r['stage']} | {r['signature']} | {r['wall_time_s']:.1f} | {p} | {r['device']} |"
          for r, p in zip(rows, psnr)],
        "",
        f"- whole run (fresh, incl. start-up): **{total:.1f} s** (target <= {target:.0f} s:"
        f" {'met' if total <= target else 'NOT met'})",
        f"- identical rerun: **{rerun:.2f} s** (target < {TARGET_RERUN_S:.0f} s:"
        f" {'met' if rerun < TARGET_RERUN_S else 'NOT met'})",
        f"- final metrics: Chamfer {summary['metrics']['chamfer']}, PSNR {summary['metrics']['psnr']}",
        f"- picture: `bench/results/{stem}.jpg`",
        *([f"- `result/mesh.ply` (world frame) projected with the source's own cameras (`cameras_sphere.npz`"
           f" `world_mat`) onto the {len(summary['dtu_alignment']['per_view'])} held-out views: silhouette IoU with"
           f" their masks {summary['dtu_alignment']['mean_iou']:.3f} (mean)"] if "dtu_alignment" in summary else []),
        "",
        "Machine: shared 2-core CPU; numbers are single runs. " + stamp_line(ran_at),
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{stem}.md").write_text(text)
    (RESULTS / f"{stem}.json").write_text(json.dumps({**ran_at, **summary}, indent=1))


if __name__ == "__main__":
    main()
