"""Surface quality against ground truth and against the visual hull of the same masks.

    .venv/bin/python bench/quality.py [--scenes demo cow ...] [--views 10 5] [--methods ...] [--workdir DIR]
                                      [--workers 1] [--set key=value ...]

Scenes: the built-in ``demo`` (128 px) and the four ground-truth shapes of ``../shared/data/gt_shapes/`` (read in
place, at 1/3 resolution: 133 px), with 10 and with 5 training views (``scene.n_train``), on ``configs/demo.yaml``.
Methods (each one Evaluate task through the pipeline, so the cache makes a rerun cost only what changed):
``visual_hull``, ``coarse`` (the coarse SDF's cleaned mesh), ``sdf_only`` (coarse + fine SDF on the training views),
``surfacesplat_1`` / ``surfacesplat_2`` (cycles), ``gaussians_only`` (3DGS from the sparse points, TSDF mesh) and
``fine_from_truth`` (a diagnostic, not run by default: the fine SDF started from the ground-truth mesh's signed
distance, one coarse step at a learning rate of 1e-9, so that Adam's first step, which moves every entry a ray reads
by about ``lr`` whatever its gradient, leaves the truth where it is; how far training moves the truth, apart from what
the start gets wrong).

Per row: Chamfer (mean of accuracy and completeness, world units), the observed Chamfer (the completeness of only
the ground truth some training view sees: what the photographs can tell), F1 at 0.5 / 1 / 2 % of the ground-truth bbox
diagonal, normal consistency, roughness (the RMS of the bumps narrower than ~10 % of that diagonal where the truth
is smooth, world units: ``stages/evaluate/mesh_metrics.roughness``), held-out PSNR of the method's renders, the
Chamfer ratio to the visual hull, and the wall time of the method's own stages. One picture per scene and view
count (every mesh from the report's 4 preview directions, ground truth first) goes to ``bench/results/quality/``.
Writes ``bench/results/quality.md`` and ``.json`` with the commit it ran at; rows of other scenes / view counts /
methods already in the JSON are kept.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
SHAPES = ROOT.parent / "shared" / "data" / "gt_shapes"
sys.path.insert(0, str(ROOT))

from pictures import mesh_strips, write_picture  # noqa: E402
from run_info import stamp  # noqa: E402

SCENES = ["demo", "cow", "fandisk", "rocker_arm", "homer"]
# method -> (Evaluate method, cycle, extra overrides)
METHODS: dict[str, tuple[str, int, str]] = {
    "visual_hull": ("visual_hull", 1, ""),
    "coarse": ("coarse_sdf", 1, ""),
    "sdf_only": ("sdf_only", 1, ""),
    "fine_from_truth": ("sdf_only", 1, "coarse_sdf.init=ground_truth coarse_sdf.iterations=1 coarse_sdf.lr_sdf=1e-9"),
    "surfacesplat_1": ("surfacesplat", 1, ""),
    "surfacesplat_2": ("surfacesplat", 2, ""),
    "gaussians_only": ("gaussians_only", 1, "sample_points.init=colmap"),
}
COLUMNS = ["chamfer", "vs_hull", "chamfer_obs", "f1_0.5", "f1_1", "f1_2", "nc", "rough", "psnr", "seconds"]


def scene_args(name: str, views: int) -> tuple[str, list[str]]:
    """(scene argument, overrides) of a bench scene at a training-view count."""
    overrides = [f"scene.n_train={views}"]
    if name == "demo":
        return "demo", overrides
    folder = SHAPES / name
    if not (folder / "transforms_train.json").exists():
        raise SystemExit(f"bench/quality.py: {folder}: ground-truth scene not found (see ../shared/data/gt_shapes)")
    return str(folder), ["scene.downscale=3", *overrides]


def own_seconds(task: Any, shared: set[str]) -> float:
    """Wall time of the stages of ``task``'s graph, each counted once, excluding those in ``shared``."""
    from pipeline.base import StageTask
    from pipeline.cli import walk

    total = 0.0
    for t in walk(task):
        if isinstance(t, StageTask) and type(t).__name__ not in shared and t.folder.is_complete():
            total += float(json.loads(t.folder.manifest.read_text()).get("wall_time_s", 0.0))
    return total


def metrics_row(task: Any) -> dict[str, Optional[float]]:
    data = json.loads((task.folder.root / "metrics.json").read_text())
    mesh = data.get("mesh") or {}
    f1 = {e.get("relative"): e.get("f1") for e in mesh.get("fscore") or []}
    images = (data.get("images") or {}).get("mean") or {}
    return {
        "chamfer": mesh.get("chamfer"),
        "accuracy": mesh.get("accuracy"),
        "completeness": mesh.get("completeness"),
        "chamfer_obs": mesh.get("chamfer_observed"),
        "observed": mesh.get("observed_share"),
        "f1_0.5": f1.get(0.005),
        "f1_1": f1.get(0.01),
        "f1_2": f1.get(0.02),
        "nc": mesh.get("normal_consistency"),
        "rough": mesh.get("roughness"),
        "psnr": images.get("psnr"),
    }


def fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "–"
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Surface quality vs ground truth and the visual hull (`bench/quality.py`)", "",
        f"Commit {meta['commit']}, {meta['date']}, config `{meta['config']}` {' '.join(meta['set'])}, "
        f"{meta['machine']}; {meta.get('packages') or 'packages not recorded'}. Chamfer = (accuracy + "
        "completeness) / 2 in world units; `vs_hull` = Chamfer / the visual hull's at the same scene and views; "
        "chamfer_obs = the same with the completeness of the observed truth only (the GT samples at least one "
        "training view sees, unoccluded: `stages/evaluate/observed.py`; the share per scene under each table); "
        "F1 at 0.5 / 1 / 2 % of the GT bbox diagonal; nc = normal "
        "consistency; rough = RMS of the bumps narrower than ~10 % of the GT bbox diagonal on the truth's smooth "
        "parts (world units; the mesh's offset from the truth less its mean within 5 % of the diagonal); "
        "psnr = held-out views (SDF renders for coarse / sdf_only, 3DGS renders for the cycles); "
        "seconds = wall time of the method's own stages (scene preparation excluded, shared stages counted in each "
        "method that uses them).", "",
    ]  # fmt: skip
    for views in sorted({r["views"] for r in rows}, reverse=True):
        sub = [r for r in rows if r["views"] == views]
        lines += [f"## {views} training views", "", "| scene | method | " + " | ".join(COLUMNS) + " |",
                  "|---|---|" + "---|" * len(COLUMNS)]  # fmt: skip
        for r in sub:  # a row kept from an earlier run names its commit
            method = r["method"] if r.get("commit") == meta["commit"] else f"{r['method']} ({r.get('commit')})"
            lines.append(f"| {r['scene']} | {method} | " + " | ".join(fmt(r.get(c)) for c in COLUMNS) + " |")
        lines.append("")
        shares = {r["scene"]: r["observed"] for r in sub if r.get("observed") is not None}
        if shares:
            lines.append("- share of the truth observed: " + ", ".join(f"{k} {v:.3f}" for k, v in shares.items()))
        for method in METHODS:
            ratios = [r["vs_hull"] for r in sub if r["method"] == method and r.get("vs_hull") is not None]
            if ratios and method != "visual_hull":
                lines.append(f"- {method}: Chamfer / hull, mean of {len(ratios)} scenes {np.mean(ratios):.3f}, "
                             f"worst {max(ratios):.3f}")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=SCENES, help="demo and/or gt_shapes scene names")
    parser.add_argument("--views", nargs="+", type=int, default=[10, 5], help="training-view counts")
    parser.add_argument("--methods", nargs="+", default=[m for m in METHODS if m != "fine_from_truth"],
                        choices=list(METHODS))  # fmt: skip
    parser.add_argument("--config", default="configs/demo.yaml")
    parser.add_argument("--workdir", default="workdir/bench_quality", help="artifact root (stages are cached)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], help="extra overrides (key=value)")
    parser.add_argument("--no-pictures", action="store_true")
    parser.add_argument("--results", type=Path, default=RESULTS, help="folder of quality.md / .json / pictures")
    args = parser.parse_args()

    import pipeline
    from pipeline.cli import run_tasks

    run_stamp = stamp()  # before anything is written: the pictures would make the tree look dirty

    # parallel workers: one torch thread each (two workers at torch's default thread count oversubscribe a 2-core
    # machine: the fine stage ran at 1.4 s a step instead of 7 steps a second); ``threads`` is in no signature
    threads = [] if args.workers == 1 or any(s.startswith("threads=") for s in args.set) else ["threads=1"]
    jobs = []  # (scene, views, method, task)
    for name in args.scenes:
        for views in args.views:
            scene, overrides = scene_args(name, views)
            for method in args.methods:
                kind, cycle, extra = METHODS[method]
                sets = " ".join([*overrides, *threads, *args.set, *([extra] if extra else [])])
                task = pipeline.Evaluate(scene=scene, config=args.config, set=sets, workdir=args.workdir,
                                         method=kind, cycle=cycle)  # fmt: skip
                jobs.append((name, views, method, task))
    start = time.time()
    code = run_tasks([t for *_, t in jobs], argparse.Namespace(workers=args.workers, scheduler_host=None))
    elapsed = time.time() - start

    rows = []
    for name, views, method, task in jobs:
        if not task.folder.is_complete():
            print(f"{name} / {views} views / {method}: not complete, left out")
            continue
        row = {"scene": name, "views": views, "method": method, **metrics_row(task),
               "seconds": round(own_seconds(task, {"PrepareScene", "Evaluate"}), 1)}  # fmt: skip
        rows.append(row)
    hull = {(r["scene"], r["views"]): r["chamfer"] for r in rows if r["method"] == "visual_hull"}
    for r in rows:
        ref = hull.get((r["scene"], r["views"]))
        r["vs_hull"] = r["chamfer"] / ref if ref and r["chamfer"] is not None else None

    if not args.no_pictures:
        for name in args.scenes:
            for views in args.views:
                done = [(m, t) for n, v, m, t in jobs if n == name and v == views and t.folder.is_complete()]
                if not done:
                    continue
                meshes = [(m, t.upstream()["mesh"].folder.root / "mesh.ply") for m, t in done
                          if "mesh" in t.upstream()]  # fmt: skip
                strips = mesh_strips(done[0][1].upstream()["scene"].folder.root, meshes)
                if strips:
                    write_picture(strips, args.results / "quality" / f"{name}_{views}.jpg")

    meta = {**run_stamp, "config": args.config, "set": args.set,
            "machine": "shared 2-core CPU", "wall_s": round(elapsed, 1)}  # fmt: skip
    path = args.results / "quality.json"
    old = json.loads(path.read_text()) if path.exists() else {"rows": []}
    fresh = {(r["scene"], r["views"], r["method"]) for r in rows}
    kept = [r for r in old.get("rows", []) if (r["scene"], r["views"], r["method"]) not in fresh]
    for r in rows:
        r["commit"] = meta["commit"]
    order = {s: i for i, s in enumerate(SCENES)}
    merged = sorted(kept + rows, key=lambda r: (-r["views"], order.get(r["scene"], 99), list(METHODS).index(r["method"])))
    args.results.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"meta": meta, "rows": merged}, indent=1))
    text = markdown(merged, meta)
    (args.results / "quality.md").write_text(text)
    print(text)
    print(f"wall time of this run: {elapsed / 60:.1f} min")
    sys.exit(code)


if __name__ == "__main__":
    main()
