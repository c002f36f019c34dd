"""The ablation table on the demo scene: SurfaceSplat 1/2 cycles, SDF-only, 3DGS-only, init ablation, NeuSG rows.

    .venv/bin/python bench/ablation.py [--config configs/demo.yaml] [--workdir workdir] [--workers 2]

Runs the ``Ablation`` task (shared stages are computed once through the cache) and copies its table to
bench/results/ablation.md / .csv / .json, with each method's wall time summed from its stages' manifests.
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
RESULTS = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT))

from run_info import stamp, stamp_line  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/demo.yaml")
    parser.add_argument("--workdir", default="workdir")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], help="extra overrides")
    args = parser.parse_args()
    sets = [a for s in args.set for a in ("--set", s)]
    ran_at = stamp()  # before this bench writes into bench/results (which would mark the tree dirty)
    start = time.time()
    subprocess.run([sys.executable, "-m", "pipeline.cli", "run", "Ablation", "--scene", "demo", "--config",
                    args.config, "--workdir", args.workdir, "--workers", str(args.workers), *sets], cwd=ROOT,
                   check=True)
    elapsed = time.time() - start

    import pipeline

    task = pipeline.Ablation(scene="demo", config=args.config, set=" ".join(args.set), workdir=args.workdir)
    folder = task.folder.root
    RESULTS.mkdir(parents=True, exist_ok=True)
    shutil.copy2(folder / "ablation.csv", RESULTS / "ablation.csv")
    data = json.loads((folder / "ablation.json").read_text())
    (RESULTS / "ablation.json").write_text(json.dumps({**ran_at, "config": args.config, "rows": data}, indent=1))
    text = (f"# Ablation on the demo scene ({args.config})\n\n{stamp_line(ran_at)}\n\n" + (folder / "ablation.md").read_text()
            + f"\nChamfer in normalised units (mug ~1 unit tall); F1 / precision / recall at 1% of the GT bbox "
              f"diagonal; PSNR of 3DGS renders (SDF renders for SDF-only and NeuSG) on the held-out views.\n"
              f"Wall time of this run: {elapsed / 60:.1f} min with {args.workers} workers on a shared 2-core CPU.\n")
    (RESULTS / "ablation.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
