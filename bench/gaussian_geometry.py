"""Where the cycle's 3DGS puts its geometry, against the ground truth and the coarse mesh it was seeded from.

    .venv/bin/python bench/gaussian_geometry.py [--scenes demo cow ...] [--views 5 10] [--workdir DIR]

It measures what a geometric target taken from the Gaussians would carry into the fine SDF (issue 14: "optionally
the 3DGS depth and normal renders as geometric targets"), before any such loss is built. Runs (or finds cached in
``--workdir``, the same layout as ``bench/quality.py``'s) the one-cycle SurfaceSplat graph of each scene, then reads
its artifacts:

- Gaussian centres: the signed distance to the true surface of the SamplePoints initialisation and of the trained
  Gaussians (median, and the share inside the object), and the trained Gaussians' median smallest scale;
- the cycle's novel poses (RenderNovelViews' cameras): the median |z - z_true| of the 3DGS expected depth (alpha
  > 0.5 pixels), of the coarse mesh (SamplePoints' mesh) and of the SDF-only fine mesh, on the pixels where all
  of them and the truth see the object;
- the same poses' silhouettes: IoU with the truth's of the 3DGS alpha > 0.5 and of the coarse mesh, and the share
  of the truth's pixels each leaves out.

Distances are in world units (the quality table's). Writes ``bench/results/gaussian_geometry.md`` and ``.json``
with the commit it ran at.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT))

from quality import SCENES, scene_args  # noqa: E402
from run_info import stamp  # noqa: E402

COLUMNS = [
    ("init_sd", "init centres: median signed distance"),
    ("trained_sd", "trained centres: median signed distance"),
    ("trained_inside", "trained centres inside"),
    ("min_scale", "median smallest scale"),
    ("depth_3dgs", "novel poses: median depth error, 3DGS"),
    ("depth_3dgs_signed", "... signed (+ = behind the truth)"),
    ("depth_coarse", "... coarse mesh"),
    ("depth_fine", "... SDF-only mesh"),
    ("iou_3dgs", "silhouette IoU, 3DGS alpha > 0.5"),
    ("iou_coarse", "... coarse mesh"),
    ("missed_3dgs", "truth pixels missed, 3DGS"),
    ("missed_coarse", "... coarse mesh"),
]


def signed_distance(rc: Any, points: np.ndarray) -> np.ndarray:
    """[N] signed distance (negative inside) of ``points`` [N, 3] to the mesh of the raycasting scene ``rc``."""
    import open3d as o3d

    return rc.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def near_median(d: np.ndarray, band: float) -> float:
    """Median of the distances within ``band`` of the surface (the background points of the init are left out)."""
    return float(np.median(d[np.abs(d) < band]))


def measure(cycle: Any, fine: Any) -> dict[str, float]:
    """The row of one scene: ``cycle`` is a one-cycle Evaluate task, ``fine`` the SDF-only one (both complete)."""
    from pipeline.cli import walk
    from stages.gaussians.confidence import mesh_depth
    from stages.gaussians.novel import render_gaussians
    from stages.gaussians.ply import read_ply
    from stages.gaussians.train import load_init_points
    from stages.meshfile import load_mesh, raycasting_scene
    from stages.scene.model import Scene

    tasks = {type(t).__name__: t for t in walk(cycle)}
    samples, gaussians, novel = tasks["SamplePoints"], tasks["TrainGaussians"], tasks["RenderNovelViews"]
    scene = Scene.load(tasks["PrepareScene"].folder.root)
    scale = float(np.cbrt(np.linalg.det(scene.to_world[:3, :3])))  # normalised -> world units
    band = 0.1  # normalised units: centres farther from the truth are background points, not the surface's
    row: dict[str, float] = {}

    rc_true = raycasting_scene(load_mesh(scene.gt_mesh))
    init, _ = load_init_points(samples.folder.root / "init_points.ply")
    model = read_ply(gaussians.folder.root / "gaussians.ply")
    trained = signed_distance(rc_true, model.means.detach().numpy())
    row["init_sd"] = scale * near_median(signed_distance(rc_true, init), band)
    row["trained_sd"] = scale * near_median(trained, band)
    row["trained_inside"] = float(np.mean(trained[np.abs(trained) < band] < 0))
    row["min_scale"] = scale * float(np.median(model.scales.detach().numpy().min(axis=1)))

    rc_coarse = raycasting_scene(load_mesh(samples.upstream()["mesh"].folder.root / "mesh.ply"))
    rc_fine = raycasting_scene(load_mesh(fine.upstream()["mesh"].folder.root / "mesh.ply"))
    views = Scene.load(novel.folder.root).views
    err: dict[str, list[np.ndarray]] = {"3dgs": [], "3dgs_signed": [], "coarse": [], "fine": []}
    counts = dict.fromkeys(["i3", "u3", "ic", "uc", "m3", "mc", "truth"], 0)
    for r in render_gaussians(model, views, scene.background_rgb):
        z_true, z_coarse, z_fine = (mesh_depth(rc, r.view) for rc in (rc_true, rc_coarse, rc_fine))
        seen, coarse, splat = np.isfinite(z_true), np.isfinite(z_coarse), r.alpha > 0.5
        both = seen & coarse & np.isfinite(z_fine) & splat
        err["3dgs"].append(np.abs(r.depth - z_true)[both])
        err["3dgs_signed"].append((r.depth - z_true)[both])
        err["coarse"].append(np.abs(z_coarse - z_true)[both])
        err["fine"].append(np.abs(z_fine - z_true)[both])
        counts["i3"] += int((splat & seen).sum())
        counts["u3"] += int((splat | seen).sum())
        counts["ic"] += int((coarse & seen).sum())
        counts["uc"] += int((coarse | seen).sum())
        counts["m3"] += int((seen & ~splat).sum())
        counts["mc"] += int((seen & ~coarse).sum())
        counts["truth"] += int(seen.sum())
    for key, parts in err.items():
        row[f"depth_{key}"] = scale * float(np.median(np.concatenate(parts)))
    row["iou_3dgs"] = counts["i3"] / counts["u3"]
    row["iou_coarse"] = counts["ic"] / counts["uc"]
    row["missed_3dgs"] = counts["m3"] / counts["truth"]
    row["missed_coarse"] = counts["mc"] / counts["truth"]
    return row


def markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Where the cycle's 3DGS puts its geometry (`bench/gaussian_geometry.py`)", "",
        f"Commit {meta['commit']}, {meta['date']}, config `{meta['config']}`, {meta['machine']}; "
        f"{meta.get('packages') or 'packages not recorded'}. One SurfaceSplat cycle per scene; distances in world "
        "units, signed distances negative inside the object; depth errors at the cycle's 10 novel poses.", "",
        "| scene | views | " + " | ".join(label for _, label in COLUMNS) + " |",
        "|---|---|" + "---|" * len(COLUMNS),
    ]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['scene']} | {r['views']} | " + " | ".join(f"{r[k]:.4g}" for k, _ in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=SCENES, help="demo and/or gt_shapes scene names")
    parser.add_argument("--views", nargs="+", type=int, default=[5, 10], help="training-view counts")
    parser.add_argument("--config", default="configs/demo.yaml")
    parser.add_argument("--workdir", default="workdir/bench_quality", help="artifact root (bench/quality.py's)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--results", type=Path, default=RESULTS, help="folder of gaussian_geometry.md / .json")
    args = parser.parse_args()

    import pipeline
    from pipeline.cli import run_tasks

    run_stamp = stamp()
    threads = [] if args.workers == 1 else ["threads=1"]
    jobs = []  # (scene, views, one-cycle task, SDF-only task)
    for name in args.scenes:
        for views in args.views:
            scene, overrides = scene_args(name, views)
            sets = " ".join([*overrides, *threads])
            pair = [pipeline.Evaluate(scene=scene, config=args.config, set=sets, workdir=args.workdir, method=m,
                                      cycle=1) for m in ("surfacesplat", "sdf_only")]  # fmt: skip
            jobs.append((name, views, *pair))
    code = run_tasks([t for *_, a, b in jobs for t in (a, b)],
                     argparse.Namespace(workers=args.workers, scheduler_host=None))  # fmt: skip
    rows = []
    for name, views, cycle, fine in jobs:
        if not (cycle.folder.is_complete() and fine.folder.is_complete()):
            print(f"{name} / {views} views: not complete, left out")
            continue
        rows.append({"scene": name, "views": views, **measure(cycle, fine)})
        print(name, views, {k: round(v, 5) for k, v in rows[-1].items() if isinstance(v, float)}, flush=True)
    meta = {**run_stamp, "config": args.config, "machine": "shared 2-core CPU"}
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "gaussian_geometry.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    text = markdown(rows, meta)
    (args.results / "gaussian_geometry.md").write_text(text)
    print(text)
    sys.exit(code)


if __name__ == "__main__":
    main()
