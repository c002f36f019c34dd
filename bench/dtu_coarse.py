"""Quality check of the coarse SDF on a real sparse-view scene: DTU, 5 training views at 1/4 resolution.

Runs CoarseSDF + ExtractMesh through the pipeline (configs/dtu.yaml + configs/demo.yaml, CPU-sized overrides) once
per variant, side by side on the same prepared scene:

- ``plain``: the coarse stage as configured for synthetic scenes (view-dependent colour, unblurred grid, the default
  TV weight, no anchor);
- ``sfm_anchor``: the sparse-view coarse settings (view-independent colour, Voxurf's smoothed SDF rendering, a
  stronger TV term) with the anchor and its free-space term on the SfM points of SparsePoints;
- ``stereo_anchor``: configs/dtu.yaml as shipped: the same, anchored to the plane-sweep points of StereoPoints;
- ``stereo_anchor_96`` (on request): the same on the paper's 96^3 grid, 3000 iterations, dtu.yaml's TV weight.

Reports the held-out-view PSNR of the SDF renders (the scene's test views), the mesh's size, components and
watertightness, and the distance to the mesh from two point sets (inside the unit sphere): the SfM points
(SparsePoints) and the stereo points (StereoPoints). No ground-truth surface ships with the scene, and these are the
only 3D references; a variant anchored to one set trains on it, so only the other set is held out for it. Writes a picture per variant (mesh shaded from the
training cameras under the photos) to ``<workdir>/dtu_coarse_<variant>.png``.

Usage: ``.venv/bin/python bench/dtu_coarse.py [--scene ../shared/data/dtu_scan24] [--workdir workdir] [--variants ...]``
(default: plain, sfm_anchor, stereo_anchor; ``stereo_anchor_96`` is the same at the paper's 96^3 grid)
Writes bench/results/dtu_coarse.md and bench/results/dtu_coarse.json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT))

from run_info import stamp, stamp_line  # noqa: E402

# CPU budget: a 40^3 grid, 2000 iterations of 1024 rays (~3 min per variant on one core), sharpness to Voxurf's 205
# TV is tuned per grid: 1.0 at 40^3 (3.0: 19.39 dB), dtu.yaml's 3.0 at 96^3 (1.0 with 4000 iterations: 19.48 dB)
CPU = ["coarse_sdf.resolution=40", "coarse_sdf.iterations=2000", "coarse_sdf.hull_resolution=96",
       "coarse_sdf.inv_s_end=205", "coarse_sdf.checkpoint_every=500", "coarse_sdf.tv_sdf_weight=1.0",
       "threads=1"]  # fmt: skip
VARIANTS = {
    "plain": ["coarse_sdf.view_dependent=true", "coarse_sdf.smooth_render=false", "coarse_sdf.point_weight=0",
              "coarse_sdf.free_space_weight=0", "coarse_sdf.tv_sdf_weight=0.1"],
    "sfm_anchor": ["coarse_sdf.anchor_points=sparse"],
    "stereo_anchor": [],
    # the paper's 96^3 grid on a shortened schedule (~20 min on one core): run with --variants stereo_anchor_96
    "stereo_anchor_96": ["coarse_sdf.resolution=96", "coarse_sdf.iterations=3000", "coarse_sdf.tv_sdf_weight=3.0"],
}
DEFAULT_VARIANTS = ["plain", "sfm_anchor", "stereo_anchor"]
REFERENCES = {"sfm": "SparsePoints", "stereo": "StereoPoints"}  # point set -> the stage that makes it


def overrides_args(overrides: list[str]) -> list[str]:
    return ["--config", "configs/dtu.yaml", "--config", "configs/demo.yaml", *sum((["--set", o] for o in overrides), [])]


def stage_dirs(workdir: Path, scene: Path, overrides: list[str], task: str) -> dict[str, Path]:
    """Stage name -> cached folder of the graph of ``task`` for these overrides."""
    from pipeline.cli import build_parser, make_task, walk

    args = build_parser().parse_args(["status", "--scene", str(scene), "--workdir", str(workdir), "--task", task,
                                      *overrides_args(overrides)])  # fmt: skip
    return {type(t).__name__: t.folder.root for t in walk(make_task(task, args))}


def run_variant(workdir: Path, scene: Path, overrides: list[str]) -> float:
    """Run CoarseSDF + ExtractMesh (and both point stages) through the pipeline; returns the wall time."""
    cmd = [sys.executable, "-m", "pipeline.cli", "run", "ExtractMesh", "--scene", str(scene), "--workdir", str(workdir),
           *overrides_args(overrides)]  # fmt: skip
    t = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
    for stage in REFERENCES.values():
        subprocess.run(cmd[:4] + [stage] + cmd[5:], cwd=ROOT, check=True, capture_output=True)
    return time.perf_counter() - t


def point_distance(points_ply: Path, mesh_ply: Path) -> dict:
    """Distances from the points inside the unit sphere to the mesh surface (normalised units)."""
    import open3d as o3d
    import trimesh

    from stages.sparse import load_points

    xyz, _ = load_points(points_ply)
    xyz = xyz[np.linalg.norm(xyz, axis=1) < 1.0].astype(np.float32)
    mesh = trimesh.load(mesh_ply, process=False)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                     o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))  # fmt: skip
    d = rc.compute_distance(o3d.core.Tensor(xyz)).numpy()
    return {"n_points": int(len(d)), "median": float(np.median(d)), "mean": float(d.mean()),
            "within_0.02": float((d < 0.02).mean())}  # fmt: skip


def picture(scene_dir: Path, mesh_ply: Path, out: Path) -> None:
    """The training photos over the mesh shaded from the same cameras and one held-out view, then the mesh from the
    report's preview cameras all around it (the back, which no training view sees, included)."""
    import cv2
    import trimesh

    from stages.report import preview_cameras, shade_mesh
    from stages.scene.model import Scene

    scene = Scene.load(scene_dir)
    mesh = trimesh.load(mesh_ply, process=False)
    views = scene.train_views + scene.test_views[:1]
    h = 150
    cols = []
    for v, s in zip(views, shade_mesh(mesh, views)):
        w = int(v.width * h / v.height)
        photo = cv2.resize((v.load_rgb() * 255).astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA)
        cols.append(np.concatenate([photo, cv2.resize(s, (w, h), interpolation=cv2.INTER_AREA)], 0))
    cols += shade_mesh(mesh, preview_cameras(scene, np.stack([mesh.vertices.min(0), mesh.vertices.max(0)]), 2 * h))
    cv2.imwrite(str(out), cv2.cvtColor(np.concatenate(cols, 1), cv2.COLOR_RGB2BGR))


def write_report(rows: dict, ran_at: dict[str, str]) -> None:
    """Merge ``rows`` into the stored results (variants not run keep their last rows, each with the commit it ran at)
    and write both tables."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    stored = RESULTS / "dtu_coarse.json"
    rows = {**(json.loads(stored.read_text()) if stored.is_file() else {}), **rows}
    rows = {name: rows[name] for name in VARIANTS if name in rows}  # (the stored "run" stamp is replaced)
    stored.write_text(json.dumps({**rows, "run": ran_at}, indent=1))
    lines = [
        "# Coarse SDF on DTU scan24: 5 training views (25, 22, 28, 40, 44) at 1/4 resolution, 25 held-out views",
        "",
        stamp_line(ran_at) + " Each row names the commit it ran at (rows of variants not run this time are kept).",
        "",
        "`.venv/bin/python bench/dtu_coarse.py [--variants ...]` (CPU budget: " + ", ".join(CPU) + "; a variant's"
        " own overrides come after these)",
        "",
        "| variant | grid | iterations | held-out PSNR | train PSNR | train s | faces | components | watertight |"
        " SfM pts median dist | SfM pts < 0.02 | stereo pts median dist | stereo pts < 0.02 | commit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        dist = " | ".join(f"{r[k]['median']:.4f} | {r[k]['within_0.02']:.2f}" for k in REFERENCES)
        given = dict(o.split("=", 1) for o in r["overrides"])  # the last override of a key wins, as in the run
        lines.append(
            f"| {name} | {given['coarse_sdf.resolution']}^3 | {given['coarse_sdf.iterations']} "
            f"| {r['test_psnr']:.2f} | {r['train_psnr']:.2f} | {r['train_seconds']:.0f} | {r['faces']} "
            f"| {r['components']} | {r['watertight']} | {dist} | {r.get('commit', 'before stamps')} |"
        )
    lines += ["", "Distances in normalised units (the object fits the unit sphere; a voxel is about 0.05 at 40^3, 0.02 at 96^3). A",
              "variant anchored to a point set trains on it: for sfm_anchor only the stereo distance is held out, for",
              "stereo_anchor only the SfM distance. Pictures: `<workdir>/dtu_coarse_<variant>.png`."]  # fmt: skip
    (RESULTS / "dtu_coarse.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default=str(ROOT.parent / "shared" / "data" / "dtu_scan24"), help="DTU scene folder")
    ap.add_argument("--workdir", default=str(ROOT / "workdir"), help="pipeline artifact root")
    ap.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=list(VARIANTS), help="variants to run")
    args = ap.parse_args()
    workdir, scene = Path(args.workdir), Path(args.scene)
    ran_at = stamp()  # before this bench writes into bench/results (which would mark the tree dirty)
    rows = {}
    for name in args.variants:
        overrides = CPU + VARIANTS[name]
        wall = run_variant(workdir, scene, overrides)
        dirs = stage_dirs(workdir, scene, overrides, "ExtractMesh")
        coarse = json.loads((dirs["CoarseSDF"] / "manifest.json").read_text())["figures"]
        mesh = json.loads((dirs["ExtractMesh"] / "manifest.json").read_text())["figures"]
        mesh_ply = dirs["ExtractMesh"] / "mesh.ply"
        picture(dirs["PrepareScene"], mesh_ply, workdir / f"dtu_coarse_{name}.png")
        rows[name] = {
            "overrides": overrides, "wall_seconds": wall, "test_psnr": coarse["test_psnr"],
            "train_psnr": coarse["final_psnr"], "train_seconds": coarse["train_seconds"], "faces": mesh["n_faces"],
            "components": mesh["n_components"], "watertight": mesh["watertight"], "commit": ran_at["commit"],
        }  # fmt: skip
        for key, stage in REFERENCES.items():
            points_ply = stage_dirs(workdir, scene, overrides, stage)[stage] / "points3D.ply"
            rows[name][key] = point_distance(points_ply, mesh_ply)
    write_report(rows, ran_at)


if __name__ == "__main__":
    main()
