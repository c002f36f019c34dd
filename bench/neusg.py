"""Benchmark of NeuSG on the demo scene: mesh quality of the joint SDF + Gaussian optimisation against the SDF-only
fine stage with the same SDF budget, the guidance ablation (L_pt only / + L_scale / + L_scale + L_align), wall times.

    .venv/bin/python bench/neusg.py [--config configs/demo.yaml] [--workdir /tmp/bench-neusg] [--set "k=v ..."]

Calls the stage functions directly (no Luigi): PrepareScene -> CoarseSDF, SparsePoints -> SamplePoints (COLMAP
points only) -> TrainGaussians, then from the same coarse SDF: FineSDF (SDF-only) and NeuSG (``run_joint_sdf``) per
ablation row, each evaluated against the demo's ground-truth mesh. Upstream folders are reused when complete (delete
the work directory to start over). Target on 2 cores: one NeuSG run <= ~4 min. Writes bench/results/neusg.md/.json.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.config import load_config, section  # noqa: E402
from run_info import stamp, stamp_line  # noqa: E402
from stages.evaluate.run import run_evaluate  # noqa: E402
from stages.gaussians.sample import run_sample_points  # noqa: E402
from stages.gaussians.train import run_train_gaussians  # noqa: E402
from stages.neusg.run import run_joint_sdf  # noqa: E402
from stages.scene.prepare import run_prepare_scene  # noqa: E402
from stages.sdf.coarse import run_coarse_sdf  # noqa: E402
from stages.sdf.fine import run_fine_sdf  # noqa: E402
from stages.sdf.mesh import run_extract_mesh  # noqa: E402
from stages.sparse import run_sparse_points  # noqa: E402

RESULTS = ROOT / "bench" / "results"
TARGET_NEUSG_S = 240.0
# (label, neusg overrides) of the guidance ablation; the last row is NeuSG as configured. The first row is the joint
# stage with every guidance term and the Gaussian phases off (the fine SDF with NeuSG's L_eik only), the one before
# the last NeuSG without L_eik (the guidance alone on top of the SDF-only baseline).
ABLATION = [
    ("fine SDF + 0.1 L_eik (no guidance)", {"pt_weight": 0.0, "scale_weight": 0.0, "align_weight": 0.0,
                                            "gaussian_phase_steps_frac": 0.0}),
    ("NeuSG: L_pt only", {"scale_weight": 0.0, "align_weight": 0.0}),
    ("NeuSG: L_pt + L_scale", {"align_weight": 0.0}),
    ("NeuSG: L_pt + L_scale + L_align, w_eik = 0", {"eikonal_weight": 0.0}),
    ("NeuSG: L_pt + L_scale + L_align", {}),
]


LOADS: dict[str, float] = {}  # folder -> load average when its run ended


def stage(folder: Path, fn: Callable[[Path], Any]) -> tuple[dict, float]:
    """Run ``fn(folder)`` unless ``folder/result.json`` exists; returns the result dict and its wall time."""
    done = folder / "result.json"
    if done.exists():
        data = json.loads(done.read_text())
        if "load" in data:
            LOADS[str(folder)] = data["load"]
        return data["result"], data["seconds"]
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    start = time.perf_counter()
    result = fn(folder)
    seconds = time.perf_counter() - start
    result = asdict(result) if result is not None else {}
    LOADS[str(folder)] = os.getloadavg()[1]
    done.write_text(json.dumps({"result": result, "seconds": seconds, "load": LOADS[str(folder)]}, indent=1))
    return result, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/demo.yaml")
    parser.add_argument("--workdir", default="/tmp/bench-neusg")
    parser.add_argument("--set", default="", help="config overrides, e.g. 'fine_sdf.iterations=500'")
    parser.add_argument("--rows", default="all", help="'all', 'full' (the last ablation row) or indices, e.g. 1,4")
    args = parser.parse_args()
    cfg = load_config(args.config, args.set)
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    sec = lambda name: section(cfg, name)  # noqa: E731
    scene = work / "scene"
    times: dict[str, float] = {}

    _, times["PrepareScene"] = stage(scene, lambda o: run_prepare_scene("demo", sec("scene"), sec("demo"), o))
    _, times["CoarseSDF"] = stage(work / "coarse", lambda o: run_coarse_sdf(scene, sec("coarse_sdf"), o))
    _, times["SparsePoints"] = stage(work / "sparse", lambda o: run_sparse_points(scene, sec("sparse"), o))
    sample_cfg = replace(sec("sample_points"), init="colmap")
    _, times["SamplePoints"] = stage(
        work / "points", lambda o: run_sample_points(None, scene, work / "sparse" / "points3D.ply", sample_cfg, o)
    )
    init_points = work / "points" / "init_points.ply"
    gs, times["TrainGaussians"] = stage(
        work / "gaussians", lambda o: run_train_gaussians(scene, init_points, sec("gaussians"), o)
    )
    evaluate = lambda mesh: lambda o: run_evaluate(scene, sec("evaluate"), o, mesh=mesh)  # noqa: E731

    rows = []
    coarse_mesh, _ = stage(work / "coarse_mesh", lambda o: run_extract_mesh(work / "coarse" / "sdf.h5", sec("mesh"), o))
    metrics, _ = stage(work / "coarse_mesh" / "eval", evaluate(work / "coarse_mesh" / "mesh.ply"))
    rows.append({"label": "coarse SDF (start of both)", "metrics": metrics, "seconds": times["CoarseSDF"],
                 "load": LOADS.get(str(work / "coarse"))})  # fmt: skip
    fine, seconds = stage(
        work / "fine", lambda o: run_fine_sdf(scene, work / "coarse" / "sdf.h5", sec("fine_sdf"), sec("mesh"), o)
    )
    metrics, _ = stage(work / "fine" / "eval", evaluate(work / "fine" / "mesh.ply"))
    rows.append({"label": "SDF only (coarse + fine)", "metrics": metrics, "seconds": seconds,
                 "test_psnr": fine["test_psnr"], "load": LOADS.get(str(work / "fine"))})  # fmt: skip

    chosen = {"all": range(len(ABLATION)), "full": [len(ABLATION) - 1]}.get(args.rows)
    chosen = chosen if chosen is not None else [int(i) for i in args.rows.split(",")]
    for i in chosen:
        label, overrides = ABLATION[i]
        ncfg = replace(sec("neusg"), **overrides)
        folder = work / f"neusg_{i}"
        gaussians = work / "gaussians" / "gaussians.ply"
        res, seconds = stage(folder, lambda o: run_joint_sdf(
            scene, work / "coarse" / "sdf.h5", gaussians, ncfg, sec("fine_sdf"), sec("mesh"), o
        ))  # fmt: skip
        metrics, _ = stage(folder / "eval", evaluate(folder / "mesh.ply"))
        rows.append({"label": label, "metrics": metrics, "seconds": seconds, "test_psnr": res["test_psnr"],
                     "l_pt": res["l_pt"], "l_scale": res["l_scale"], "l_align": res["l_align"],
                     "gaussian_seconds": res["gaussian_seconds"], "phases": res["gaussian_phases"],
                     "gaussian_steps": res["gaussian_steps"], "load": LOADS.get(str(folder))})  # fmt: skip
    write_report(rows, times, gs, args, cfg)


def write_report(rows: list[dict], times: dict[str, float], gs: dict, args, cfg: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    thresholds = rows[0]["metrics"]["thresholds"]
    head = ["method", "Chamfer", "accuracy", "completeness", "normal cons."]
    head += [f"F1@{t:.3g}" for t in thresholds] + ["SDF test PSNR", "L_pt", "L_scale", "L_align", "wall s", "load"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        m = r["metrics"]
        cells = [r["label"], fmt(m["chamfer"], ".4f"), fmt(m["accuracy"], ".4f"), fmt(m["completeness"], ".4f"),
                 fmt(m["normal_consistency"], ".3f")] + [fmt(f, ".3f") for f in m["f1"]]  # fmt: skip
        cells += [fmt(r.get("test_psnr"), ".2f"), fmt(r.get("l_pt"), ".2e"), fmt(r.get("l_scale"), ".2e"),
                  fmt(r.get("l_align"), ".3f"), f"{r['seconds']:.0f}", fmt(r.get("load"), ".1f")]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    neusg = [r for r in rows if "phases" in r]
    ran_at = stamp()  # before this bench writes into bench/results (which would mark the tree dirty)
    text = [
        "# NeuSG on the demo scene",
        "",
        stamp_line(ran_at),
        "",
        f"`.venv/bin/python bench/neusg.py --config {args.config}" + (f" --set '{args.set}'" if args.set else "") + "`",
        "",
        "Mesh metrics against the demo's ground-truth mesh (world units, lower is better except F1 / normal "
        "consistency). SDF-only and every NeuSG row start from the same coarse SDF with the same fine_sdf budget; "
        f"NeuSG's Gaussians are standard 3DGS from COLMAP points ({gs.get('n_gaussians')} Gaussians, "
        f"train PSNR {gs.get('train_psnr')}).",
        "",
        *lines,
        "",
        "Upstream wall times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items()),
        "",
        "Wall times are of the machine the bench ran on; `load` is its 5-minute load average when each run ended "
        "(other jobs share the CPU cores): compare times across rows with care.",
        "",
    ]
    if neusg:
        r = neusg[-1]
        text.append(f"NeuSG schedule: {r['phases']} Gaussian phases, {r['gaussian_steps']} Gaussian steps "
                    f"({r['gaussian_seconds']:.0f} s of {r['seconds']:.0f} s). Target: <= {TARGET_NEUSG_S:.0f} s "
                    "per NeuSG run on 2 CPU cores.")  # fmt: skip
    (RESULTS / "neusg.md").write_text("\n".join(text) + "\n")
    (RESULTS / "neusg.json").write_text(json.dumps({**ran_at, "rows": rows, "upstream_seconds": times,
                                                     "neusg": cfg["neusg"], "fine_sdf": cfg["fine_sdf"]}, indent=1))
    print("\n".join(text))


if __name__ == "__main__":
    main()
