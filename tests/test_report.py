"""Report: the HTML page and markdown summary hold the 3D viewer, metrics, links, plots, image grid and mesh previews;
missing inputs are tolerated; headless Chromium shows the viewer's mesh and every link resolves.

The Chromium test needs Debian's ``chromium`` (installed here with apt-get when missing and root, else skipped) and
the three.js of ``scripts/fetch-three.sh`` (run when missing; bootstrap runs it too).
"""
from __future__ import annotations

import base64
import json
import logging
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from stages.export.mesh import with_colors
from stages.poses import look_at
from stages.report import (ReportEntry, ResultFile, nice_ticks, plotted_columns, read_log, read_metrics, run_report,
                           svg_plot)
from stages.report_viewer import THREE_DIR_ENV, THREE_FILES, three_dir
from stages.scene.model import Scene, View
from tests.test_export import tiny_sdf

REPO = Path(__file__).resolve().parent.parent
RESULT_FILES = [ResultFile("../mesh.ply", "final mesh"), ResultFile("../metrics.json", "metrics"),
                ResultFile("../renders/", "held-out renders")]  # fmt: skip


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
    box = trimesh.creation.box(extents=(1.0, 0.8, 0.6)).subdivide().subdivide()
    with_colors(box, (box.vertices - box.vertices.min(0)) / np.ptp(box.vertices, 0)).export(root / "mesh.ply")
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
    assert svg.startswith("<svg") and svg.endswith("</svg>") and "(log scale)" in svg
    pts = re.search(r'points="([^"]+)"', svg).group(1).split()
    assert len(pts) == 2 and float(pts[0].split(",")[1]) < float(pts[1].split(",")[1])  # 1.0 is drawn above 0.1


def test_nice_ticks():
    assert nice_ticks(0, 490) == [0, 200, 400]
    assert nice_ticks(19.8, 25.1) == [20, 22, 24]
    assert nice_ticks(0.0011, 0.0013, 3) == [0.0011, 0.0012, 0.0013]
    assert nice_ticks(1.0, 1.0) == [1.0]


@pytest.fixture
def stub_three(tmp_path, monkeypatch):
    """A three.js folder of placeholder files: the report copies them without reading them."""
    folder = tmp_path / "three"
    folder.mkdir()
    for name in THREE_FILES:
        (folder / name).write_text(f"// {name}\n")
    (folder / "VERSION").write_text("0.0.0\n")
    monkeypatch.setenv(THREE_DIR_ENV, str(folder))
    return folder


def write_report(root: Path) -> tuple[Path, object]:
    """A report of two cycles of a toy scene in ``root/result/report``, with the result files it links."""
    scene = make_scene(root / "scene")
    entries = [make_entry(root / "a", scene, "cycle 1", 0.0123), make_entry(root / "b", scene, "cycle 2", 0.0101)]
    result_dir = root / "result"
    (result_dir / "renders").mkdir(parents=True)
    shutil.copy(entries[-1].mesh, result_dir / "mesh.ply")
    shutil.copy(entries[-1].metrics, result_dir / "metrics.json")
    out = result_dir / "report"
    return out, run_report(root / "scene", entries, out, files=RESULT_FILES, root=root)


class Links(HTMLParser):
    """Every href / src of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.links += [v for k, v in attrs if k in ("href", "src") and v]


def viewer_data(out: Path) -> dict:
    """The JSON of ``viewer/meshes.js``."""
    return json.loads(re.search(r"= (.*);$", (out / "viewer" / "meshes.js").read_text().strip()).group(1))


def decoded(record: dict, key: str, dtype: type) -> np.ndarray:
    """[N, 3] array of a base64 field of a viewer mesh."""
    return np.frombuffer(base64.b64decode(record[key]), dtype).reshape(-1, 3)


def linked_files(out: Path) -> list[str]:
    """Links of index.html and summary.md (relative to the report folder)."""
    parser = Links()
    parser.feed((out / "index.html").read_text())
    return parser.links + re.findall(r"\]\(([^)]+)\)", (out / "summary.md").read_text())


def test_report_full(tmp_path, stub_three):
    out, result = write_report(tmp_path)
    page = (out / "index.html").read_text()
    for text in ("cycle 1", "cycle 2", "0.0123", "0.0101", "25.5", "f1@1%", "normal_<wbr>consistency"):
        assert text in page
    assert '<td class="best">0.0101</td>' in page  # lower Chamfer is better
    assert page.count("<svg") == result.n_plots == 2  # loss and psnr; lr_factor / seconds are not plotted
    assert page.count("<polyline") == 4  # one line per entry in each plot
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert srcs and all((out / s).is_file() for s in srcs)  # relative links into out_dir/images
    assert result.n_test_views == 3 and result.n_mesh_previews == 3  # GT mesh + two entries
    assert result.viewer and all((out / "viewer" / name).is_file() for name in THREE_FILES)
    data = viewer_data(out)
    assert [m["label"] for m in data["meshes"]] == ["cycle 2", "ground truth", "cycle 1"]  # the final mesh first
    final = data["meshes"][0]
    positions, faces = decoded(final, "positions", np.float32), decoded(final, "index", np.uint16)
    colors = decoded(final, "colors", np.uint8)
    assert len(positions) == len(colors) == final["n_vertices"] and len(faces) == final["n_faces"] == 192
    assert np.allclose(positions.max(0), [0.5, 0.4, 0.3]) and colors.max() == 255 and faces.max() < len(positions)
    assert data["meshes"][1]["colors"] is None  # the GT sphere has no colours
    links = linked_files(out)
    assert {"../mesh.ply", "../metrics.json", "../renders/", "summary.md", "viewer/viewer.js"} <= set(links)
    assert all((out / link).exists() for link in links), [link for link in links if not (out / link).exists()]
    assert str(tmp_path) not in page + (out / "summary.md").read_text()  # relative paths only
    assert page.count("no render") == 2  # the last test view has no render in either entry
    mesh_png = cv2.imread(str(out / "images" / "mesh_gt_0.png"))
    assert mesh_png.shape == (240, 240, 3) and (mesh_png < 250).any() and (mesh_png == 255).any()
    summary = (out / "summary.md").read_text()
    assert "| method | chamfer |" in summary and "| cycle 2 | 0.0101 |" in summary and "(index.html)" in summary
    assert "metrics `b/metrics.json`" in summary  # inputs relative to the root
    assert "2 training views, 3 held-out views (held out: the format's test split)" in summary
    assert "3 held-out views (held out: the format's test split)" in page
    assert result.metrics[0] == "chamfer" and "psnr_f" not in result.metrics


def test_viewer_colours_from_the_sdf(tmp_path, stub_three, caplog):
    """An entry with an SDF shows its mesh coloured by the colour network; an unreadable SDF leaves it uncoloured."""
    make_scene(tmp_path / "scene")
    sdf = tiny_sdf(tmp_path / "fine")  # colour at p: sigmoid(4 p)
    entries = [ReportEntry("broken", tmp_path / "none.json", mesh=sdf.with_name("mesh.ply"), sdf=tmp_path / "x.h5"),
               ReportEntry("fine", tmp_path / "none.json", mesh=sdf.with_name("mesh.ply"), sdf=sdf)]  # fmt: skip
    with caplog.at_level(logging.WARNING, logger="stages"):
        run_report(tmp_path / "scene", entries, tmp_path / "report")
    fine, _, broken = viewer_data(tmp_path / "report")["meshes"]
    assert fine["label"] == "fine" and fine["n_faces"] == 5120  # under the viewer's face budget: not decimated
    expected = 255 / (1 + np.exp(-4 * decoded(fine, "positions", np.float32)))
    np.testing.assert_allclose(decoded(fine, "colors", np.uint8), expected, atol=2)
    assert broken["colors"] is None and any("viewer mesh not coloured" in r.message for r in caplog.records)


def test_report_tolerates_missing_inputs(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv(THREE_DIR_ENV, str(tmp_path / "no_three"))
    make_scene(tmp_path / "scene", n_test=0)
    entries = [
        ReportEntry("nothing", tmp_path / "none" / "metrics.json", mesh=tmp_path / "none.ply",
                    renders=tmp_path / "none", logs={"3DGS": tmp_path / "none.csv"}),
        ReportEntry("bare", tmp_path / "none2.json"),
    ]  # fmt: skip
    with caplog.at_level(logging.WARNING, logger="stages"):
        result = run_report(tmp_path / "scene", entries, tmp_path / "report")
    page = (tmp_path / "report" / "index.html").read_text()
    assert "nothing" in page and "no metrics" in page and "no training logs" in page
    assert "3D viewer unavailable" in page and not result.viewer and not (tmp_path / "report" / "viewer").exists()
    assert [r.message for r in caplog.records if "three.js" in r.message] == [
        f"report: no 3D viewer: three.js not found in {tmp_path / 'no_three'} (run scripts/fetch-three.sh)"
    ]
    assert str(tmp_path) not in page
    assert result.n_plots == 0 and result.n_test_views == 0 and result.n_mesh_previews == 1  # the GT mesh only
    assert len(result.missing) == 5
    assert "No metrics." in (tmp_path / "report" / "summary.md").read_text()


# -- in a browser ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def chromium() -> str:
    """Debian's headless Chromium, installed with apt-get when missing (root only, as the local Slurm cluster)."""
    found = shutil.which("chromium")
    if found:
        return found
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        pytest.fail("chromium missing, and installing it needs root and apt-get: install Debian's chromium")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    subprocess.run(["apt-get", "update", "-qq"], check=True, env=env, timeout=600)
    subprocess.run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", "chromium"], check=True, env=env,
                   stdout=subprocess.DEVNULL, timeout=900)  # fmt: skip
    return shutil.which("chromium") or pytest.fail("apt-get installed no chromium")


@pytest.fixture(scope="module")
def three() -> Path:
    """The pinned three.js of scripts/fetch-three.sh (fetched here when missing)."""
    folder = three_dir()
    if not all((folder / name).is_file() for name in THREE_FILES):
        run = subprocess.run(["bash", str(REPO / "scripts" / "fetch-three.sh"), str(folder)], capture_output=True,
                             text=True, timeout=600)  # fmt: skip
        if not all((folder / name).is_file() for name in THREE_FILES):
            pytest.fail(f"scripts/fetch-three.sh gave no three.js in {folder}: {run.stderr.strip()}")
    return folder


def browse(chromium: str, page: Path, *args: str) -> subprocess.CompletedProcess:
    """Headless Chromium on a file:// page, software WebGL, 5 s of virtual time for the scripts."""
    cmd = [chromium, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--hide-scrollbars", "--force-device-scale-factor=1", "--window-size=1000,900",
           "--virtual-time-budget=5000", *args, page.as_uri()]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True)


def test_report_in_chromium(tmp_path, chromium, three):
    """The viewer draws the final mesh in a real browser from file://, and every link of the report resolves."""
    out, result = write_report(tmp_path / "run")
    assert result.viewer
    links = linked_files(out)
    assert all((out / link).exists() for link in links), [link for link in links if not (out / link).exists()]
    dom = browse(chromium, out / "index.html", "--dump-dom").stdout
    drawn = re.search(r'data-drawn="([^"]+)"', dom)
    assert drawn, "the viewer did not draw: " + re.sub(r"\s+", " ", dom[dom.find('id="viewer"'):][:300])
    left, top, width, height = (int(round(float(v))) for v in drawn.group(1).split(","))
    shot = tmp_path / "report.png"
    browse(chromium, out / "index.html", f"--screenshot={shot}")
    canvas = cv2.imread(str(shot))[top : top + height, left : left + width].astype(int)  # [H, W, 3] BGR
    assert canvas.shape[:2] == (height, width) and width >= 600 and height >= 400
    drawn_px = np.abs(canvas - 255).max(-1) > 24  # not the white background
    assert 0.02 < drawn_px.mean() < 0.9, drawn_px.mean()  # the mesh, with background around it
    assert (np.ptp(canvas[drawn_px], axis=0) > 40).any()  # shaded and coloured, not one flat colour
