"""Benchmark of the whole SurfaceSplat cycle on the demo scene: wall time per stage, whole cycle, cached rerun.

    .venv/bin/python bench/pipeline.py [--config configs/demo.yaml] [--workdir /tmp/bench-pipeline] [--cycles 1]

Runs the demo command in a fresh work directory, reads every stage's manifest (wall_time_s, device, key figures),
then reruns the identical command and times it (target: no work, < 3 s). Target on 2 cores: one cycle <= 10 min.
Writes bench/results/pipeline.md and pipeline.json.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

from run_info import stamp, stamp_line  # noqa: E402
RESULTS = ROOT / "bench" / "results"
TARGET_CYCLE_S = 600.0
TARGET_RERUN_S = 3.0


def run(args: list[str]) -> float:
    start = time.time()
    subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/demo.yaml")
    parser.add_argument("--workdir", default="/tmp/bench-pipeline")
    parser.add_argument("--cycles", type=int, default=1)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args()
    workdir = Path(args.workdir)
    shutil.rmtree(workdir, ignore_errors=True)
    cmd = ["run", "SurfaceSplatCycle", "--scene", "demo", "--config", args.config, "--workdir", str(workdir),
           "--cycles", str(args.cycles), "--set", f"device={args.device}"]
    total = run(cmd)
    rerun = run(cmd)

    rows = []
    for manifest in sorted(workdir.glob("demo/*/*/manifest.json"), key=lambda p: json.loads(p.read_text())["finished"]):
        m = json.loads(manifest.read_text())
        rows.append({"stage": m["stage"], "signature": m["signature"], "wall_time_s": m["wall_time_s"],
                     "device": m["device"]})
    metrics = json.loads((workdir / "demo" / "result" / "metrics.json").read_text())
    summary = {
        "config": args.config,
        "cycles": args.cycles,
        "total_s": round(total, 1),
        "rerun_s": round(rerun, 2),
        "target_cycle_s": TARGET_CYCLE_S * args.cycles,
        "target_rerun_s": TARGET_RERUN_S,
        "stages": rows,
        "metrics": {"chamfer": (metrics.get("mesh") or {}).get("chamfer"),
                    "psnr": ((metrics.get("images") or {}).get("mean") or {}).get("psnr")},
    }
    lines = [
        f"# Pipeline benchmark ({args.config}, {args.cycles} cycle(s), device {args.device})",
        "",
        "| stage | signature | wall time (s) | device |",
        "|---|---|---|---|",
        *[f"| {r['stage']} | {r['signature']} | {r['wall_time_s']:.1f} | {r['device']} |" for r in rows],
        "",
        f"- whole run (fresh, incl. start-up): **{total:.1f} s** (target <= {TARGET_CYCLE_S * args.cycles:.0f} s:"
        f" {'met' if total <= TARGET_CYCLE_S * args.cycles else 'NOT met'})",
        f"- identical rerun: **{rerun:.2f} s** (target < {TARGET_RERUN_S:.0f} s:"
        f" {'met' if rerun < TARGET_RERUN_S else 'NOT met'})",
        f"- final metrics: Chamfer {summary['metrics']['chamfer']}, PSNR {summary['metrics']['psnr']}",
        "",
        "Machine: shared 2-core CPU; numbers are single runs. " + stamp_line(),
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "pipeline" if args.cycles == 1 else f"pipeline_{args.cycles}cycles"
    (RESULTS / f"{stem}.md").write_text(text)
    (RESULTS / f"{stem}.json").write_text(json.dumps({**stamp(), **summary}, indent=1))


if __name__ == "__main__":
    main()
