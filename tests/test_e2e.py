"""One tiny end-to-end SurfaceSplat run through Luigi: full cycle, cached rerun, second cycle only, CLI errors."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import errors
from tests.test_report import linked_files

ROOT = Path(__file__).resolve().parent.parent


def cli(workdir: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pipeline.cli", *args, "--workdir", str(workdir)]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if check and res.returncode != 0:
        raise AssertionError(f"{cmd} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
    return res


def stage_folders(workdir: Path) -> set[str]:
    return {str(p.relative_to(workdir)) for p in workdir.glob("demo/*/*") if (p / "manifest.json").exists()}


@pytest.fixture(scope="module")
def one_cycle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    workdir = tmp_path_factory.mktemp("e2e")
    cli(workdir, "run", "SurfaceSplatCycle", "--scene", "demo", "--config", "configs/tiny.yaml")
    return workdir


def test_one_cycle_outputs(one_cycle: Path) -> None:
    result = one_cycle / "demo" / "result"
    for name in ("mesh.ply", "gaussians.ply", "metrics.json", "report/index.html", "report/summary.md"):
        assert (result / name).exists(), name
    metrics = json.loads((result / "metrics.json").read_text())
    assert metrics["mesh"]["chamfer"] > 0 and metrics["images"]["mean"]["psnr"] > 5
    stages = {p.split("/")[1] for p in stage_folders(one_cycle)}
    assert {"PrepareScene", "SparsePoints", "CoarseSDF", "ExtractMesh", "SamplePoints", "TrainGaussians",
            "ExpandPoses", "RenderNovelViews", "FineSDF", "Evaluate", "SurfaceSplatCycle"} <= stages
    assert not list(one_cycle.glob("demo/*/*.partial"))
    report = result / "report"
    links = linked_files(report)
    assert {"../mesh.ply", "../gaussians.ply", "../transform.json", "../metrics.json", "../renders/"} <= set(links)
    assert all((report / link).exists() for link in links), [link for link in links if not (report / link).exists()]
    assert str(one_cycle) not in (report / "index.html").read_text() + (report / "summary.md").read_text()


def test_export_reuses_the_cycle_and_writes_world_frame_files(one_cycle: Path) -> None:
    """``export`` runs nothing new and writes coloured meshes, splats and cameras next to result/'s world files."""
    import numpy as np
    import trimesh

    before = stage_folders(one_cycle)
    out = one_cycle / "exported"
    res = cli(one_cycle, "export", "--scene", "demo", "--config", "configs/tiny.yaml", "--out", str(out),
              "--decimate", "2000")  # fmt: skip
    assert stage_folders(one_cycle) == before and ": started" not in res.stdout + res.stderr
    for name in ("mesh.ply", "mesh.obj", "mesh.glb", "splat.ply", "splat.splat", "transform.json",
                 "cameras/transforms.json", "cameras/sparse/0/images.txt"):  # fmt: skip
        assert (out / name).exists(), name
    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert len(mesh.faces) <= 2000 and mesh.visual.vertex_colors[:, :3].std(0).min() > 1  # coloured by the SDF net
    result = one_cycle / "demo" / "result"
    to_world = np.array(json.loads((result / "transform.json").read_text())["to_world"])
    (fine,) = [one_cycle / p for p in before if p.startswith("demo/FineSDF/")]
    stage = trimesh.load(fine / "mesh.ply", process=False).vertices
    world = trimesh.load(result / "mesh.ply", process=False).vertices
    np.testing.assert_allclose(world, stage @ to_world[:3, :3].T + to_world[:3, 3], atol=1e-5)


def test_identical_rerun_is_fast_and_does_nothing(one_cycle: Path) -> None:
    before = stage_folders(one_cycle)
    start = errors.log_path(one_cycle).stat().st_size
    res = cli(one_cycle, "run", "SurfaceSplatCycle", "--scene", "demo", "--config", "configs/tiny.yaml")
    assert stage_folders(one_cycle) == before
    assert ": started" not in res.stdout + res.stderr  # the console names no stage
    with open(errors.log_path(one_cycle)) as f:  # Luigi's summary of this run, in the log
        log = f.read()[start:]
    assert "ran successfully" not in log  # Luigi's summary lists nothing as run
    assert "complete ones were encountered" in log
    # how long it takes is measured in bench/pipeline.py (a timing here failed on a slow shared host: 12.7 s)


def test_verify_passes_and_then_names_a_mesh_replaced_by_the_ground_truth(one_cycle: Path, tmp_path: Path) -> None:
    args = ("--scene", "demo", "--config", "configs/tiny.yaml")
    res = cli(one_cycle, "verify", *args)
    assert "FAILED" not in res.stdout and " 0 failed" in res.stdout
    work = tmp_path / "copy"
    shutil.copytree(one_cycle, work)
    (mesh,) = work.glob("demo/FineSDF/*/mesh.ply")
    (gt,) = work.glob("demo/PrepareScene/*/gt_mesh.ply")
    shutil.copy(gt, mesh)  # passing the ground truth off as the result
    res = cli(work, "verify", *args, check=False)
    assert res.returncode == 1 and "FAILED" in res.stdout and "mesh.ply: " in res.stdout
    status = {line.split("  ")[0]: line for line in cli(work, "status", *args).stdout.splitlines()}
    assert " invalid " in status["FineSDF[cycle 1]"] and " done " in status["CoarseSDF"]


def test_second_cycle_runs_only_cycle_two_stages(one_cycle: Path) -> None:
    before = stage_folders(one_cycle)
    cli(one_cycle, "run", "SurfaceSplatCycle", "--scene", "demo", "--config", "configs/tiny.yaml", "--cycles", "2")
    new = {p.split("/")[1] for p in stage_folders(one_cycle) - before}
    assert new == {"SamplePoints", "TrainGaussians", "RenderNovelViews", "FineSDF", "Evaluate", "SurfaceSplatCycle"}
    status = cli(one_cycle, "status", "--scene", "demo", "--config", "configs/tiny.yaml", "--cycles", "2").stdout
    assert "FineSDF[cycle 2]" in status and "missing" not in status


def test_unknown_config_key_fails_clearly(tmp_path: Path) -> None:
    res = cli(tmp_path, "run", "SurfaceSplatCycle", "--scene", "demo", "--set", "fine_sdf.iteratons=3", check=False)
    assert res.returncode != 0 and "unknown config key 'fine_sdf.iteratons'" in res.stderr
    assert not (tmp_path / "demo").exists()


def test_bad_scene_fails_with_file_named(tmp_path: Path) -> None:
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "notes.txt").write_text("no cameras here")
    res = cli(tmp_path / "w", "run", "PrepareScene", "--scene", str(scene), check=False)
    assert res.returncode != 0
    assert str(scene) in res.stdout + res.stderr
    assert not list((tmp_path / "w").glob("scene/PrepareScene/*"))


# files whose bytes record wall times or the machine (timings, SQLite pages): compared by presence only
TIMED = {"manifest.json", "log.csv", "checkpoint.pt", "database.db"}


def stage_files(workdir: Path) -> dict[str, bytes]:
    """Every file of every complete stage folder (relative path -> bytes, the workdir path masked)."""
    out = {}
    for folder in workdir.glob("demo/*/*"):
        if not (folder / "manifest.json").exists():
            continue
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                data = b"" if p.name in TIMED else p.read_bytes().replace(str(workdir).encode(), b"<workdir>")
                out[str(p.relative_to(workdir))] = data
    return out


def test_cycle_killed_at_five_points_resumes_to_identical_artifacts(one_cycle: Path, tmp_path: Path) -> None:
    """SIGKILL the tiny cycle inside 5 successive stages (each relaunch is killed when a stage not killed yet has
    a partial folder); every rerun keeps the finished stages, and the final artifacts are byte for byte those of
    the uninterrupted run (timing-bearing files excepted)."""
    import os
    import signal

    cmd = [sys.executable, "-m", "pipeline.cli", "run", "SurfaceSplatCycle", "--scene", "demo", "--config",
           "configs/tiny.yaml", "--workdir", str(tmp_path)]
    killed: list[str] = []
    while len(killed) < 5:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        finished = {p: p.stat().st_mtime_ns for p in tmp_path.glob("demo/*/*/manifest.json")}
        stage = None
        deadline = time.time() + 300
        while stage is None and proc.poll() is None and time.time() < deadline:
            partials = {p.parent.name for p in tmp_path.glob("demo/*/*.partial")} - set(killed)
            stage = min(partials) if partials else None
            time.sleep(0.01)
        if stage is None:  # the run finished before another stage could be caught
            break
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        killed.append(stage)
        assert not list(tmp_path.glob(f"demo/{stage}/*/manifest.json")) or stage == "SurfaceSplatCycle"
        for manifest, mtime in finished.items():  # stages done before this launch were not redone
            assert manifest.stat().st_mtime_ns == mtime, manifest
    assert len(killed) >= 5, killed
    cli(tmp_path, "run", "SurfaceSplatCycle", "--scene", "demo", "--config", "configs/tiny.yaml")
    assert not list(tmp_path.glob("demo/*/*.partial"))
    expect, got = stage_files(one_cycle), stage_files(tmp_path)  # (one_cycle may hold more: cycle 2, ablation)
    assert set(got) <= set(expect) and {k.split("/")[1] for k in got} >= set(killed)
    assert [k for k in got if got[k] != expect[k]] == [], killed


def test_ablation_table_has_every_row(one_cycle: Path) -> None:
    """The Ablation task reuses the cached cycle and writes one table with baselines, init and NeuSG rows."""
    cli(one_cycle, "run", "Ablation", "--scene", "demo", "--config", "configs/tiny.yaml")
    (table,) = one_cycle.glob("demo/Ablation/*/ablation.csv")
    import csv

    rows = {r["method"]: r for r in csv.DictReader(table.open())}
    import pipeline
    from pipeline.workflows import NORMAL_ROW

    expected = pipeline.Ablation(scene="demo", config="configs/tiny.yaml", workdir=str(one_cycle)).rows()
    assert set(rows) == {label for label, *_ in expected} and NORMAL_ROW in rows  # the demo: simulated priors
    for label, method, *_ in expected:
        if method != "visual_hull":  # the hull has a mesh, no renders
            assert float(rows[label]["psnr"]) > 5, label
        if method != "gaussians":
            assert float(rows[label]["chamfer"]) > 0, label
            assert 0 < float(rows[label]["chamfer_observed"]) <= 1.5 * float(rows[label]["chamfer"]), label


def test_coarse_sdf_needs_anchor_points_only_with_the_anchor(tmp_path: Path) -> None:
    import pipeline

    plain = pipeline.CoarseSDF(scene="demo", config="configs/tiny.yaml", workdir=str(tmp_path))
    anchored = pipeline.CoarseSDF(scene="demo", config="configs/tiny.yaml", set="coarse_sdf.point_weight=0.1",
                                  workdir=str(tmp_path))  # fmt: skip
    stereo = pipeline.CoarseSDF(scene="demo", config="configs/tiny.yaml", workdir=str(tmp_path),
                                set="coarse_sdf.free_space_weight=0.1 coarse_sdf.anchor_points=stereo")  # fmt: skip
    assert set(plain.upstream()) == {"scene", "hull"}  # coarse_sdf.init: auto starts from the hull
    sphere = pipeline.CoarseSDF(scene="demo", config="configs/tiny.yaml", set="coarse_sdf.init=sphere",
                                workdir=str(tmp_path))  # fmt: skip
    assert set(sphere.upstream()) == {"scene"}
    assert isinstance(anchored.upstream()["anchor"], pipeline.SparsePoints)
    assert isinstance(stereo.upstream()["anchor"], pipeline.StereoPoints)
    assert len({plain.signature, anchored.signature, stereo.signature}) == 3


def test_fine_sdf_and_neusg_read_the_anchor_only_with_a_fine_anchor_weight(tmp_path: Path) -> None:
    import pipeline

    def make(cls, sets: str = ""):
        return cls(scene="demo", config="configs/tiny.yaml", set=sets, workdir=str(tmp_path))

    plain = make(pipeline.FineSDF)
    anchored = make(pipeline.FineSDF, "fine_sdf.free_space_weight=0.1 fine_sdf.anchor_points=stereo")
    assert "anchor" not in plain.upstream() and "anchor" not in make(pipeline.NeuSG).upstream()
    assert isinstance(anchored.upstream()["anchor"], pipeline.StereoPoints)
    assert isinstance(make(pipeline.NeuSG, "fine_sdf.point_weight=0.1").upstream()["anchor"], pipeline.SparsePoints)
    assert "anchor" not in make(pipeline.CoarseSDF, "fine_sdf.point_weight=0.1").upstream()  # each stage its own
    assert plain.signature != anchored.signature


def test_sample_points_needs_the_mesh_and_the_sparse_points_its_init_names(tmp_path: Path) -> None:
    import pipeline

    def upstream(init: str) -> set[str]:
        task = pipeline.SamplePoints(scene="demo", config="configs/tiny.yaml", set=f"sample_points.init={init}",
                                     workdir=str(tmp_path))  # fmt: skip
        return set(task.upstream())

    assert upstream("mesh+colmap") == {"scene", "mesh", "sparse"}
    assert upstream("mesh") == {"scene", "mesh"}
    assert upstream("colmap") == {"scene", "sparse"}
    assert upstream("random") == {"scene"}  # owes nothing to the SDF: no coarse stage runs for it


def test_render_novel_views_reads_the_mesh_only_with_the_depth_confidence(tmp_path: Path) -> None:
    import pipeline

    def upstream(sets: str = "") -> set[str]:
        task = pipeline.RenderNovelViews(scene="demo", config="configs/tiny.yaml", set=sets, workdir=str(tmp_path))
        return set(task.upstream())

    assert upstream() == {"scene", "gaussians", "poses"}
    assert upstream("novel_views.confidence_depth=0.05") == {"scene", "gaussians", "poses", "mesh"}


def test_coarse_sdf_anchored_to_stereo_points_runs_through_the_cli(tmp_path: Path) -> None:
    overrides = ["--set", "coarse_sdf.point_weight=0.1", "--set", "coarse_sdf.free_space_weight=0.1",
                 "--set", "coarse_sdf.anchor_points=stereo", "--set", "stereo.depth_planes=32"]  # fmt: skip
    cli(tmp_path, "run", "CoarseSDF", "--scene", "demo", "--config", "configs/tiny.yaml", *overrides)
    stages = {p.split("/")[1]: tmp_path / p for p in stage_folders(tmp_path)}
    assert "StereoPoints" in stages and "SparsePoints" not in stages
    stereo = json.loads((stages["StereoPoints"] / "manifest.json").read_text())["figures"]
    assert stereo["num_points"] > 0 and (stages["StereoPoints"] / "observations.npz").exists()
    coarse = json.loads((stages["CoarseSDF"] / "manifest.json").read_text())
    assert "anchor" in coarse["upstream"] and coarse["figures"]["iterations"] == 30
