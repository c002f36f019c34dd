"""Report: the HTML page and markdown summary hold the metrics, plots, image grid and mesh previews; missing inputs
are tolerated."""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import trimesh

from stages.poses import look_at
from stages.report import ReportEntry, read_log, read_metrics, plotted_columns, run_report, svg_plot
from stages.scene.model import Scene, View


def make_scene(root: Path, n_test: int = 3, size: int = 32) -> Scene:
    """A tiny prepared scene: 2 train + ``n_test`` test views of flat colour and a sphere as ground-truth mesh."""
    (root / "images").mkdir(parents=True)
    K = np.array([[1.2 * size, 0, size / 2], [0, 1.2 * size, size / 2], [0, 0, 1]])
    views = []
    for i in range(2 + n_test):
        a = 2 * np.pi * i / (2 + n_test)
        c2w = look_at(3.0 * np.array([np.cos(a), np.sin(a), 0.5]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
        image = root / "images" / f"{i:03d}.png"
        cv2.imwrite(str(image), np.full((size, size, 3), 40 * i, np.uint8))
        views.append(View(f"{i:03d}", K, c2w, size, size, image, split="train" if i < 2 else "test"))
    trimesh.creation.icosphere(2, radius=0.5).export(root / "gt_mesh.ply")
    scene = Scene("toy", root, views, np.array([[-1.0, -1, -1], [1, 1, 1]]), gt_mesh=root / "gt_mesh.ply",
                  held_out="the format's test split")
    scene.save()
    return scene


def make_entry(root: Path, scene: Scene, label: str, chamfer: float, with_renders: bool = True) -> ReportEntry:
    """Evaluate-style metrics.json, a log.csv, a box mesh and renders of every test view but the last."""
    root.mkdir(parents=True)
    metrics = {
        "scene": "toy", "scale": 1.0,
        "mesh": {"chamfer": chamfer, "normal_consistency": 0.9, "gt_diagonal": 1.7,
                 "fscore": [{"threshold": 0.017, "relative": 0.01, "precision": 0.8, "recall": 0.7, "f1": 0.7467}]},
        "images": {"mean": {"psnr": 25.5, "psnr_f": None, "ssim": 0.91}, "views": {"003": {"psnr": 25.5}}},
    }  # fmt: skip
    (root / "metrics.json").write_text(json.dumps(metrics))
    steps = np.arange(0, 500, 10)
    with open(root / "log.csv", "w") as f:
        f.write("iteration,loss,psnr,lr_factor,seconds\n")
        for s in steps:
            f.write(f"{s},{1.0 / (1 + s)},{20 + s / 100},{0.5},{s * 0.1}\n")
    trimesh.creation.box(extents=(1.0, 0.8, 0.6)).export(root / "mesh.ply")
    renders = root / "renders"
    renders.mkdir()
    if with_renders:
        for v in scene.test_views[:-1]:
            cv2.imwrite(str(renders / f"{v.name}.png"), np.full((v.height, v.width, 3), 128, np.uint8))
    logs = {"SDF": root / "log.csv"}
    return ReportEntry(label, root / "metrics.json", mesh=root / "mesh.ply", renders=renders, logs=logs)


def test_read_metrics_evaluate_layout_and_summary(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"summary": {"chamfer": 1.5, "f1": 0.3, "name": "x"}, "psnr": 9}))
    assert read_metrics(tmp_path / "a.json") == {"chamfer": 1.5, "f1": 0.3}
    (tmp_path / "b.json").write_text(json.dumps({"psnr": 20.0, "ok": True, "nested": {"ssim": 0.5}}))
    assert read_metrics(tmp_path / "b.json") == {"psnr": 20.0, "ssim": 0.5}
    (tmp_path / "c.json").write_text("{broken")
    assert read_metrics(tmp_path / "c.json") == {}
    assert read_metrics(tmp_path / "absent.json") == {}


def test_log_columns_and_svg(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text(
        "step,loss,l1,n_gaussians,position_lr,elapsed_s,const\n0,1.0,0.5,10,1e-3,0,1\n10,0.1,0.2,20,1e-4,1,1\n"
    )
    x_name, cols = read_log(path)
    assert x_name == "step" and plotted_columns(x_name, cols) == ["loss", "l1"]
    svg = svg_plot([("run", cols["step"], cols["loss"])], "loss", "step")
    assert svg.startswith("<svg") and svg.endswith("</svg>") and "(log)" in svg
    pts = re.search(r'points="([^"]+)"', svg).group(1).split()
    assert len(pts) == 2 and float(pts[0].split(",")[1]) < float(pts[1].split(",")[1])  # 1.0 is drawn above 0.1


def test_report_full(tmp_path):
    scene = make_scene(tmp_path / "scene")
    entries = [
        make_entry(tmp_path / "a", scene, "cycle 1", 0.0123),
        make_entry(tmp_path / "b", scene, "cycle 2", 0.0101),
    ]
    out = tmp_path / "report"
    result = run_report(tmp_path / "scene", entries, out)
    page = (out / "index.html").read_text()
    for text in ("cycle 1", "cycle 2", "0.0123", "0.0101", "25.5", "f1@1%", "normal_<wbr>consistency"):
        assert text in page
    assert '<td class="best">0.0101</td>' in page  # lower Chamfer is better
    assert page.count("<svg") == result.n_plots == 2  # loss and psnr; lr_factor / seconds are not plotted
    assert page.count("<polyline") == 4  # one line per entry in each plot
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert srcs and all((out / s).is_file() for s in srcs)  # relative links into out_dir/images
    assert result.n_test_views == 3 and result.n_mesh_previews == 3  # GT mesh + two entries
    assert page.count("no render") == 2  # the last test view has no render in either entry
    mesh_png = cv2.imread(str(out / "images" / "mesh_gt_0.png"))
    assert mesh_png.shape == (240, 240, 3) and (mesh_png < 250).any() and (mesh_png == 255).any()
    summary = (out / "summary.md").read_text()
    assert "| method | chamfer |" in summary and "| cycle 2 | 0.0101 |" in summary and "index.html" in summary
    assert "2 training views, 3 held-out views (held out: the format's test split)" in summary
    assert "3 held-out views (held out: the format's test split)" in page
    assert result.metrics[0] == "chamfer" and "psnr_f" not in result.metrics


def test_report_tolerates_missing_inputs(tmp_path):
    make_scene(tmp_path / "scene", n_test=0)
    entries = [
        ReportEntry("nothing", tmp_path / "none" / "metrics.json", mesh=tmp_path / "none.ply",
                    renders=tmp_path / "none", logs={"3DGS": tmp_path / "none.csv"}),
        ReportEntry("bare", tmp_path / "none2.json"),
    ]  # fmt: skip
    result = run_report(tmp_path / "scene", entries, tmp_path / "report")
    page = (tmp_path / "report" / "index.html").read_text()
    assert "nothing" in page and "no metrics" in page and "no training logs" in page
    assert result.n_plots == 0 and result.n_test_views == 0 and result.n_mesh_previews == 1  # the GT mesh only
    assert len(result.missing) == 5
    assert "No metrics." in (tmp_path / "report" / "summary.md").read_text()
