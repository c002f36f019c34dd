"""Report: one offline HTML page (and a markdown summary) comparing the methods / cycles of a scene.

``out_dir/index.html`` holds an interactive 3D viewer of the final mesh and the others (three.js,
``stages/report_viewer.py``), a metrics table (one row per entry), links to the result files, the training curves
of every ``log.csv`` as inline SVG, a grid of ground-truth vs rendered held-out views and shaded previews of the
meshes (open3d ray casting, a few viewpoints around the object, the ground-truth mesh first when the scene has one).
Images are PNG files under ``out_dir/images/``, the viewer's scripts and data under ``out_dir/viewer/``, all
referenced by relative paths; CSS is inline, so the folder opens anywhere without a network.
``out_dir/summary.md`` repeats the metrics table in markdown and links the files. Paths of the inputs are shown
relative to a root folder, never as absolute paths. Missing inputs (no renders, no log, no mesh, unreadable metrics)
are noted and skipped, never fatal.
"""
from __future__ import annotations

import csv
import html
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import cv2
import numpy as np
import open3d as o3d
import trimesh

from stages import logger
from stages.common import InputError, ProgressFn, no_progress, write_image
from stages.meshfile import load_mesh
from stages.poses import average_up, look_at
from stages.report_viewer import write_viewer
from stages.scene.model import Scene, View

MAX_TEST_VIEWS = 6  # held-out views shown in the image grid
THUMBNAIL = 256  # longest side of the image-grid thumbnails, in pixels
PREVIEW = 240  # width = height of the mesh previews, in pixels
PREVIEW_AZIMUTHS = (0.0, 90.0, 180.0, 270.0)  # preview viewpoints (degrees from the first training camera)
PREVIEW_ELEVATION = 25.0  # preview elevation above the horizon, degrees
METRIC_ORDER = (
    "chamfer", "chamfer_observed", "chamfer_sum", "accuracy", "completeness", "completeness_observed", "f1",
    "precision", "recall", "normal_consistency",
    "psnr", "psnr_f", "ssim", "lpips",
)  # fmt: skip
DETAIL_METRICS = ("chamfer_sum", "completeness_observed", "precision", "recall")  # shown in a second table of the HTML page
LOWER_IS_BETTER = ("chamfer", "chamfer_observed", "chamfer_sum", "accuracy", "completeness", "completeness_observed",
                   "lpips")
NON_METRIC_KEYS = {"scale", "gt_diagonal", "threshold", "relative", "views", "missing", "n_views", "observed_share"}
NOT_PLOTTED = ("iter", "step", "epoch", "lr", "second", "time", "elapsed", "n_", "count", "degree", "samples")


@dataclass
class ReportEntry:
    """One row of the report: a method or cycle and its artifacts (any of them may be missing)."""

    label: str  # row name, e.g. "SurfaceSplat cycle 1"
    metrics: Path  # metrics.json of the Evaluate stage
    mesh: Optional[Path] = None  # mesh to preview
    renders: Optional[Path] = None  # folder of <test view name>.png renders
    logs: dict[str, Path] = field(default_factory=dict)  # curve title -> log.csv (first column = iteration)
    sdf: Optional[Path] = None  # sdf.h5 (color.pt beside it) whose colour network colours the mesh in the 3D viewer


@dataclass
class ResultFile:
    """A result file or folder the report links to."""

    path: str  # relative to the report folder where it is read, e.g. "../mesh.ply" (a folder ends with "/")
    description: str  # what it is, e.g. "final mesh (world frame)"


@dataclass
class ReportResult:
    """Key figures of the report."""

    n_entries: int  # rows of the metrics table
    metrics: list[str]  # columns of the metrics table
    n_plots: int  # training-curve plots drawn
    n_test_views: int  # held-out views in the image grid
    n_mesh_previews: int  # meshes previewed (ground truth included)
    viewer: bool  # the 3D viewer was written (three.js available, a mesh to show)
    missing: list[str]  # inputs that were absent or unreadable


# -- metrics -------------------------------------------------------------------------------------------------------
def _number(v: Any) -> Optional[float]:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def _flatten_metrics(data: dict, out: dict[str, float]) -> None:
    """Numeric leaves of an Evaluate-style dict, named by their own key; F-score lists become ``f1@<threshold>``."""
    for key, value in data.items():
        if key in NON_METRIC_KEYS:
            continue
        if isinstance(value, dict):
            _flatten_metrics(value, out)
        elif isinstance(value, list) and value and all(isinstance(e, dict) and "threshold" in e for e in value):
            for e in value:
                rel = _number(e.get("relative"))
                tag = f"{100 * rel:g}%" if rel is not None else f"{e['threshold']:g}"
                for name in ("f1", "precision", "recall"):
                    if _number(e.get(name)) is not None:
                        out[f"{name}@{tag}"] = float(e[name])
        elif _number(value) is not None:
            out.setdefault(key, float(value))


def read_metrics(path: Path) -> dict[str, float]:
    """Scalar metrics of a ``metrics.json``: its ``summary`` dict when present, else every numeric leaf.

    Tolerant: a missing or unreadable file gives ``{}``; non-numeric values are skipped.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        logger.warning("report: cannot read metrics %s (%s)", path, e)
        return {}
    if not isinstance(data, dict):
        return {}
    source = data["summary"] if isinstance(data.get("summary"), dict) else data
    out: dict[str, float] = {}
    _flatten_metrics(source, out)
    return out


def metric_columns(rows: list[dict[str, float]]) -> list[str]:
    """Union of the metric names, in METRIC_ORDER (F-score variants after their base name), then alphabetical."""
    names = {k for r in rows for k in r}

    def rank(name: str) -> tuple[int, str]:
        base = name.split("@")[0]
        return (METRIC_ORDER.index(base) if base in METRIC_ORDER else len(METRIC_ORDER), name)

    return sorted(names, key=rank)


def best_values(rows: list[dict[str, float]], columns: list[str]) -> dict[str, float]:
    """The best value of each column over the rows (lower for distances / LPIPS, higher otherwise)."""
    best = {}
    for c in columns:
        values = [r[c] for r in rows if c in r]
        if len(set(values)) > 1:  # nothing to single out when all agree
            best[c] = min(values) if c.split("@")[0] in LOWER_IS_BETTER else max(values)
    return best


def fmt(v: Optional[float]) -> str:
    """4 significant digits, '–' for a missing value."""
    return "–" if v is None else f"{v:.4g}"


def shown(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` (POSIX separators): how the report names an input, never absolutely."""
    return Path(os.path.relpath(Path(path).absolute(), Path(root).absolute())).as_posix()


# -- training curves -----------------------------------------------------------------------------------------------
def read_log(path: Path) -> tuple[str, dict[str, np.ndarray]]:
    """(x column name, {column: [N] values}) of a CSV log; non-numeric cells become NaN. Raises OSError/ValueError."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if len(rows) < 2 or not rows[0]:
        raise ValueError("no data rows")
    header, body = rows[0], rows[1:]

    def num(s: str) -> float:
        try:
            return float(s)
        except ValueError:
            return float("nan")

    table = np.array([[num(c) for c in r[: len(header)]] + [np.nan] * (len(header) - len(r)) for r in body])
    return header[0], {h: table[:, i] for i, h in enumerate(header)}


def plotted_columns(x_name: str, columns: dict[str, np.ndarray]) -> list[str]:
    """Loss-like columns: numeric, not constant, not bookkeeping (step counters, learning rates, timings, counts)."""
    out = []
    for name, values in columns.items():
        low = name.lower()
        if name == x_name or any(low.startswith(p) if p.endswith("_") else p in low for p in NOT_PLOTTED):
            continue
        finite = values[np.isfinite(values)]
        if len(finite) >= 2 and np.ptp(finite) > 0:
            out.append(name)
    return out


COLORS = ("#1f6fb5", "#d9480f", "#2b8a3e", "#862e9c", "#e67700", "#0b7285", "#5c940d", "#a61e4d")


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round tick values (steps of 1, 2 or 5 times a power of ten) inside [lo, hi]."""
    if not hi > lo:
        return [lo]
    raw = (hi - lo) / max(n - 1, 1)
    step = 10 ** math.floor(math.log10(raw))
    step *= next(m for m in (1, 2, 5, 10) if m * step >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    return [round(first + k * step, 12) for k in range(int((hi - first) / step + 1e-9) + 1)]


def svg_plot(
    series: list[tuple[str, np.ndarray, np.ndarray]],
    title: str,
    x_label: str,
    colors: Optional[list[str]] = None,
    legend: bool = True,
    width: int = 380,
    height: int = 240,
) -> str:
    """An inline-SVG line plot of one or more (label, x [N], y [N]) series on shared axes, with grid lines, tick
    labels on both axes and both axes named (``title`` names the y-axis).

    The y-axis is logarithmic when all values are positive and span a decade or more (ticks at powers of ten when
    two or more fall inside, else at round values of log10); long series are thinned to 400 points. ``colors`` (one
    per series) default to a fixed palette; a legend is drawn below the axes when ``legend`` and there are several
    series.
    """
    colors = colors or [COLORS[k % len(COLORS)] for k in range(len(series))]
    clean = []
    for (label, x, y), color in zip(series, colors):
        ok = np.isfinite(x) & np.isfinite(y)
        x, y = x[ok], y[ok]
        if len(x) > 400:
            keep = np.unique(np.linspace(0, len(x) - 1, 400).round().astype(int))
            x, y = x[keep], y[keep]
        if len(x):
            clean.append((label, color, x, y))
    xs = np.concatenate([c[2] for c in clean])
    ys = np.concatenate([c[3] for c in clean])
    log = bool(ys.min() > 0 and ys.max() / ys.min() >= 10)

    def ty(y: np.ndarray) -> np.ndarray:
        return np.log10(y) if log else y

    legend_h = 14 * len(clean) if legend and len(clean) > 1 else 0
    left, right, top, bottom = 62, 12, 22, 36 + legend_h
    x0, x1 = float(xs.min()), float(xs.max())
    y0, y1 = float(ty(ys).min()), float(ty(ys).max())
    if y1 > y0:  # a little room above and below the curves
        y0, y1 = y0 - 0.04 * (y1 - y0), y1 + 0.04 * (y1 - y0)
    x1, y1 = (x1 if x1 > x0 else x0 + 1), (y1 if y1 > y0 else y0 + 1)
    h, w = height - bottom, width - right

    def px(x: Any) -> Any:
        return left + (x - x0) / (x1 - x0) * (w - left)

    def py(y: Any) -> Any:
        return top + (1 - (y - y0) / (y1 - y0)) * (h - top)

    decades = [float(k) for k in range(math.ceil(y0), math.floor(y1) + 1)]
    y_ticks = decades if log and len(decades) >= 2 else nice_ticks(y0, y1)
    parts = [
        f'<svg class="plot" width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
        f'xmlns="http://www.w3.org/2000/svg" role="img" aria-label="{html.escape(title)}">',
        f'<rect x="{left}" y="{top}" width="{w - left}" height="{h - top}" fill="#fafafa" stroke="#bbb"/>',
        f'<text x="{(left + w) / 2}" y="15" text-anchor="middle" class="pt">{html.escape(title)}'
        f'{" (log scale)" if log else ""}</text>',
    ]
    for t in y_ticks:
        y = py(t)
        parts.append(f'<line x1="{left}" y1="{y:.1f}" x2="{w}" y2="{y:.1f}" class="gl"/>')
        parts.append(f'<text x="{left - 4}" y="{y + 3.5:.1f}" text-anchor="end" class="pl">'
                     f'{fmt(10**t if log else t)}</text>')  # fmt: skip
    for t in nice_ticks(x0, x1):
        x = px(t)
        parts.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{h}" class="gl"/>')
        parts.append(f'<text x="{x:.1f}" y="{h + 13}" text-anchor="middle" class="pl">{fmt(t)}</text>')
    parts.append(f'<text x="{(left + w) / 2}" y="{h + 27}" text-anchor="middle" class="pa">'
                 f'{html.escape(x_label)}</text>')  # fmt: skip
    parts.append(f'<text transform="translate(12 {(top + h) / 2}) rotate(-90)" text-anchor="middle" class="pa">'
                 f'{html.escape(title)}</text>')  # fmt: skip
    for k, (label, color, x, y) in enumerate(clean):
        points = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px(x), py(ty(y))))
        parts.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.6" points="{points}"/>')
        if legend_h:
            ly = h + 44 + 14 * k
            parts.append(
                f'<line x1="{left}" y1="{ly - 4}" x2="{left + 16}" y2="{ly - 4}" stroke="{color}" stroke-width="2"/>'
            )
            parts.append(f'<text x="{left + 20}" y="{ly}" class="pl">{html.escape(label)}</text>')
    return "".join(parts) + "</svg>"


def curves_section(entries: list[ReportEntry], missing: list[str], root: Path) -> tuple[str, int]:
    """HTML of the training curves, one plot per (log title, column) with a line per entry; and the plot count."""
    groups: dict[str, dict[str, list[tuple[str, np.ndarray, np.ndarray]]]] = {}  # title -> column -> series
    x_names: dict[str, str] = {}
    color = {e.label: COLORS[k % len(COLORS)] for k, e in enumerate(entries)}
    for e in entries:
        for title, path in e.logs.items():
            try:
                x_name, cols = read_log(path)
            except (OSError, ValueError) as err:
                why = err.strerror if isinstance(err, OSError) and err.strerror else err  # without the full path
                missing.append(f"{e.label}: {title} log {shown(path, root)} ({why})")
                continue
            x_names.setdefault(title, x_name)
            for c in plotted_columns(x_name, cols):
                groups.setdefault(title, {}).setdefault(c, []).append((e.label, cols[x_name], cols[c]))
    labels = list(dict.fromkeys(s[0] for columns in groups.values() for series in columns.values() for s in series))
    out = "".join(
        f"<span class='key'><span style='background:{color[label]}'></span>{html.escape(label)}</span>"
        for label in labels
    ) if len(labels) > 1 else ""
    n = 0
    for title, columns in groups.items():
        svgs = [
            svg_plot(series, c, x_names[title], colors=[color[s[0]] for s in series], legend=False)
            for c, series in columns.items()
        ]
        n += len(svgs)
        out += f"<h3>{html.escape(title)}</h3><div class='plots'>{''.join(svgs)}</div>"
    return out or '<p class="note">no training logs</p>', n


# -- images --------------------------------------------------------------------------------------------------------
def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write [H, W, 3] uint8 RGB."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def thumbnail(src: Path, dst: Path, size: int = THUMBNAIL) -> bool:
    """Copy image ``src`` to ``dst`` downscaled to at most ``size`` pixels on its long side; False if unreadable."""
    img = cv2.imread(str(src), cv2.IMREAD_COLOR)
    if img is None:
        return False
    scale = size / max(img.shape[:2])
    if scale < 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_image(dst, img)
    return True


def preview_cameras(scene: Scene, box: np.ndarray, size: int = PREVIEW) -> list[View]:
    """Cameras at ``PREVIEW_AZIMUTHS`` (from the first training camera, about the scene's up axis) and
    ``PREVIEW_ELEVATION``, looking at the centre of ``box`` [2, 3] and framing its bounding sphere."""
    center = box.mean(axis=0)
    radius = 0.5 * float(np.linalg.norm(box[1] - box[0]))
    train = scene.train_views or scene.views
    up = average_up(np.stack([v.c2w for v in train])) if train else np.array([0.0, 0.0, 1.0])
    ref = (train[0].center - center) if train else np.eye(3)[np.argmin(np.abs(up))]
    a = ref - np.dot(ref, up) * up
    if np.linalg.norm(a) < 1e-8:
        a = np.cross(up, np.eye(3)[np.argmin(np.abs(up))])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    focal = 1.2 * size
    distance = 1.02 * radius / math.sin(math.atan(0.5 * size / focal))
    K = np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1]])
    el = math.radians(PREVIEW_ELEVATION)
    cams = []
    for i, az in enumerate(np.radians(PREVIEW_AZIMUTHS)):
        direction = math.cos(el) * (math.cos(az) * a + math.sin(az) * b) + math.sin(el) * up
        c2w = look_at(center + distance * direction, center, up)
        cams.append(View(name=f"preview_{i}", K=K, c2w=c2w, width=size, height=size, image=Path()))
    return cams


def shade_mesh(mesh: trimesh.Trimesh, cameras: list[View]) -> list[np.ndarray]:
    """Lambertian renders [H, W, 3] uint8 of ``mesh`` (grey-blue on white, light from above the camera)."""
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))
    )
    base = np.array([0.72, 0.76, 0.86], np.float32)
    images = []
    for cam in cameras:
        o, d = cam.rays()  # [H, W, 3] each
        hit = rc.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).reshape(-1, 6)))
        t = hit["t_hit"].numpy()  # [H*W]
        n = hit["primitive_normals"].numpy()  # [H*W, 3]
        d = d.reshape(-1, 3)
        n = np.where((np.sum(n * d, -1) > 0)[:, None], -n, n)  # face the camera
        light = -cam.c2w[:3, 2] - 0.6 * cam.c2w[:3, 1] + 0.3 * cam.c2w[:3, 0]  # from behind-above-right the viewer
        light /= np.linalg.norm(light)
        lambert = np.clip(n @ light, 0, 1)[:, None]
        rgb = np.where(np.isfinite(t)[:, None], base * (0.25 + 0.75 * lambert), 1.0)
        images.append((rgb.reshape(cam.height, cam.width, 3) * 255 + 0.5).astype(np.uint8))
    return images


def load_mesh_or_none(path: Optional[Path]) -> Optional[trimesh.Trimesh]:
    """A triangle mesh, or None when the path is None or the file is missing, unreadable or empty (a warning)."""
    if path is None or not Path(path).is_file():
        return None
    try:
        return load_mesh(path)
    except InputError as e:
        logger.warning("report: %s", e)
        return None


# -- page sections -------------------------------------------------------------------------------------------------
CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px;color:#222}
h1{font-size:22px;margin-bottom:4px} h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ddd;padding-bottom:4px}
h3{font-size:14px;margin:14px 0 4px} .meta{color:#666;font-size:13px} .scroll{overflow-x:auto}
table{border-collapse:collapse;font-size:13px} th,td{border:1px solid #ddd;padding:4px 7px;text-align:right}
th{background:#f2f4f7;max-width:92px;font-weight:600} td:first-child,th:first-child{text-align:left;white-space:nowrap}
td.best{font-weight:bold;background:#e8f4e8}
.plots{display:flex;flex-wrap:wrap;gap:6px}
.plot .pt{font-size:13px;font-weight:600} .plot .pl{font-size:11px;fill:#444} .plot .pa{font-size:12px;fill:#222}
.plot .gl{stroke:#e3e3e3;stroke-width:1}
.grid td,.grid th{border:none;padding:2px;text-align:center;vertical-align:middle;background:none}
.grid img{display:block;width:200px;height:auto;image-rendering:auto} .meshes img{width:240px}
.grid td.label{text-align:right;font-size:12px;padding-right:8px;max-width:140px;white-space:normal}
.missing{display:flex;align-items:center;justify-content:center;width:200px;height:150px;background:#f4f4f4;
color:#999;font-size:12px} .note{color:#a60;font-size:12px}
.key{font-size:12px;margin-right:16px} .key span{display:inline-block;width:18px;height:3px;margin:0 5px 3px 0}
.viewer{display:inline-block;border:1px solid #ddd} .viewer-canvas{background:#fff}
.viewer-bar{font-size:13px;padding:6px 8px;background:#f6f7f9;border-top:1px solid #ddd}
.viewer-off{color:#a60;font-size:12px;padding:8px} .files{font-size:13px;line-height:1.7} .files code{margin-right:8px}
"""


def img_tag(rel: str, alt: str) -> str:
    return f'<img src="{html.escape(rel)}" alt="{html.escape(alt)}">'


def header_cell(name: str) -> str:
    """A table header; long names may wrap after '_' and before '@'."""
    text = html.escape(name)
    return f"<th>{text.replace('_', '_<wbr>').replace('@', '<wbr>@') if len(name) > 10 else text}</th>"


def metrics_table(entries: list[ReportEntry], rows: list[dict[str, float]], columns: list[str]) -> str:
    """One HTML table, a row per entry, the best value of each column in bold."""
    best = best_values(rows, columns)
    body = ""
    for e, r in zip(entries, rows):
        cells = "".join(
            f'<td class="best">{fmt(r[c])}</td>' if c in best and r.get(c) == best[c] else f"<td>{fmt(r.get(c))}</td>"
            for c in columns
        )
        body += f"<tr><td>{html.escape(e.label)}</td>{cells}</tr>"
    head = "".join(header_cell(c) for c in columns)
    return f"<div class='scroll'><table><tr><th>method</th>{head}</tr>{body}</table></div>"


def metrics_section(entries: list[ReportEntry], rows: list[dict[str, float]], columns: list[str]) -> str:
    """The headline metrics table, then a table of the DETAIL_METRICS (precision, recall, ...) when there are any."""
    if not columns:
        return '<p class="note">no metrics</p>'
    detail = [c for c in columns if c.split("@")[0] in DETAIL_METRICS]
    main = [c for c in columns if c not in detail]
    out = metrics_table(entries, rows, main) if main else ""
    if detail:
        out += "<h3>Details</h3>" + metrics_table(entries, rows, detail)
    return out + "<p class='meta'>mesh distances in the source's world units; bold = best of the column</p>"


def views_section(
    scene: Scene, entries: list[ReportEntry], out_dir: Path, missing: list[str], root: Path
) -> tuple[str, int]:
    """HTML grid of up to MAX_TEST_VIEWS held-out views: ground truth, then each entry's render; and the row count."""
    with_renders = [(i, e) for i, e in enumerate(entries) if e.renders is not None]
    missing += [f"{e.label}: renders {shown(e.renders, root)}" for _, e in with_renders if not Path(e.renders).is_dir()]
    test = scene.test_views
    if not test:
        return '<p class="note">the scene has no held-out views</p>', 0
    picked = [test[i] for i in np.unique(np.linspace(0, len(test) - 1, MAX_TEST_VIEWS).round().astype(int))]
    grid = "<tr><th></th><th>ground truth</th>" + "".join(
        f"<th>{html.escape(e.label)}</th>" for _, e in with_renders
    ) + "</tr>"
    for view in picked:
        sources = [("gt", view.image)] + [(f"e{i}", Path(e.renders) / f"{view.name}.png") for i, e in with_renders]
        cells = ""
        for tag, src in sources:
            rel = f"images/test_{view.name}_{tag}.png"
            if Path(src).is_file() and thumbnail(Path(src), out_dir / rel):
                cells += f"<td>{img_tag(rel, f'{view.name} {tag}')}</td>"
            else:
                cells += '<td><div class="missing">no render</div></td>'
        grid += f"<tr><td class='label'>{html.escape(view.name)}</td>{cells}</tr>"
    head = f"<p class='meta'>{len(picked)} of {len(test)} held-out views</p>"
    return f"{head}<div class='scroll'><table class='grid'>{grid}</table></div>", len(picked)


MeshRow = tuple[str, str, trimesh.Trimesh, Optional[Path]]  # label, file tag, mesh, sdf.h5 that colours it (or None)


def load_meshes(scene: Scene, entries: list[ReportEntry], missing: list[str], root: Path) -> list[MeshRow]:
    """The ground truth (when the scene has one) and every entry with a readable mesh."""
    candidates = [("ground truth", "gt", scene.gt_mesh, None)] if scene.gt_mesh is not None else []
    candidates += [(e.label, f"e{i}", e.mesh, e.sdf) for i, e in enumerate(entries) if e.mesh is not None]
    meshes = []
    for label, tag, path, sdf in candidates:
        mesh = load_mesh_or_none(path)
        if mesh is None:
            missing.append(f"{label}: mesh {shown(path, root)}")
        else:
            meshes.append((label, tag, mesh, sdf))
    return meshes


def meshes_section(meshes: list[MeshRow], cams: list[View], out_dir: Path) -> str:
    """HTML table of shaded previews of ``meshes`` from ``cams``, one row per mesh."""
    rows = ""
    for label, tag, mesh, _ in meshes:
        cells = ""
        for k, img in enumerate(shade_mesh(mesh, cams)):
            rel = f"images/mesh_{tag}_{k}.png"
            write_png(out_dir / rel, img)
            cells += f"<td>{img_tag(rel, f'{label} view {k}')}</td>"
        stats = f"{len(mesh.vertices):,} vertices<br>{len(mesh.faces):,} faces"
        rows += f"<tr><td class='label'><b>{html.escape(label)}</b><br>{stats}</td>{cells}</tr>"
    return f"<div class='scroll'><table class='grid meshes'>{rows}</table></div>"


def files_section(files: list[ResultFile]) -> str:
    """HTML list of links to the result files and the report's summary."""
    items = "".join(
        f"<li><a href='{html.escape(f.path)}'><code>{html.escape(f.path)}</code></a> {html.escape(f.description)}</li>"
        for f in [*files, ResultFile("summary.md", "this report in markdown, with the inputs of every row")]
    )
    return f"<ul class='files'>{items}</ul>"


# -- stage ---------------------------------------------------------------------------------------------------------
def run_report(
    scene_dir: Path,
    entries: list[ReportEntry],
    out_dir: Path,
    files: Sequence[ResultFile] = (),
    root: Optional[Path] = None,
    progress: ProgressFn = no_progress,
) -> ReportResult:
    """Write ``out_dir/index.html`` (+ ``images/``, ``viewer/``) and ``out_dir/summary.md`` for ``entries`` of a
    prepared scene.

    Args:
        scene_dir: prepared scene folder (test views, ground-truth mesh, bbox).
        entries: the rows to compare (metrics, mesh, renders, logs; missing parts are noted and skipped); the last
            one with a mesh is the final result, shown first in the 3D viewer.
        out_dir: output folder (created when absent).
        files: result files to link, by paths relative to where the report is read (they need not exist yet).
        root: inputs are named relative to this folder (default: the parent of ``out_dir``).
        progress: progress callback.

    Returns:
        Key figures: rows, metric columns, plots, image-grid views, mesh previews, viewer and what was missing.
    """
    out_dir = Path(out_dir)
    root = Path(root) if root is not None else out_dir.parent
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    scene = Scene.load(Path(scene_dir))
    missing: list[str] = []

    progress(0.0, "report: metrics")
    missing += [f"{e.label}: metrics {shown(e.metrics, root)}" for e in entries if not Path(e.metrics).is_file()]
    rows = [read_metrics(e.metrics) for e in entries]
    columns = metric_columns(rows)
    progress(0.2, "report: training curves")
    curves, n_plots = curves_section(entries, missing, root)
    progress(0.4, "report: held-out views")
    views, n_views = views_section(scene, entries, out_dir, missing, root)
    progress(0.6, "report: mesh previews and viewer")
    meshes = load_meshes(scene, entries, missing, root)
    previews, viewer, has_viewer = '<p class="note">no meshes</p>', '<p class="note">no mesh to view</p>', False
    if meshes:
        box = np.clip(meshes[0][2].bounds, scene.bbox[0], scene.bbox[1])  # frame the GT (or first) mesh, same for all
        box = box if np.all(box[1] > box[0]) else scene.bbox
        cams = preview_cameras(scene, box)
        previews = meshes_section(meshes, cams, out_dir)
        final = [(label, mesh, sdf) for label, _, mesh, sdf in meshes]
        final.insert(0, final.pop())  # the last entry's mesh first (the GT when no entry has one)
        center, radius = box.mean(axis=0), 0.5 * float(np.linalg.norm(box[1] - box[0]))
        viewer, has_viewer = write_viewer(final, cams[0], center, radius, out_dir)

    notes = "".join(f"<li>{html.escape(m)}</li>" for m in missing)
    source = f", source {html.escape(scene.source)}" if scene.source else ""
    page = (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>SurfaceSplat report: {html.escape(scene.name)}</title><style>{CSS}</style></head><body>"
        f"<h1>SurfaceSplat report: {html.escape(scene.name)}</h1>"
        f"<p class='meta'>{len(scene.train_views)} training views, {len(scene.test_views)} held-out views"
        f"{held_out_note(scene)}, format {html.escape(scene.format or '?')}{source}</p>"
        f"<h2>Final mesh</h2>{viewer}"
        f"<h2>Metrics</h2>{metrics_section(entries, rows, columns)}"
        f"<h2>Files</h2>{files_section(list(files))}"
        f"<h2>Training curves</h2>{curves}<h2>Held-out views</h2>{views}<h2>Mesh previews</h2>{previews}"
        + (f"<h2>Missing inputs</h2><ul class='note'>{notes}</ul>" if missing else "")
        + "</body></html>"
    )
    (out_dir / "index.html").write_text(page, encoding="utf-8")
    write_summary(out_dir, scene, entries, rows, columns, list(files), missing, root)
    progress(1.0, "report: done")
    logger.info("report written to %s (%d rows, %d plots, %d meshes)", out_dir, len(entries), n_plots, len(meshes))
    return ReportResult(
        n_entries=len(entries),
        metrics=columns,
        n_plots=n_plots,
        n_test_views=n_views,
        n_mesh_previews=len(meshes),
        viewer=has_viewer,
        missing=missing,
    )


def held_out_note(scene: Scene) -> str:
    """`` (held out: <why>)`` from the prepared scene, or nothing when it does not say."""
    return f" (held out: {html.escape(scene.held_out, quote=False)})" if scene.held_out else ""


def write_summary(
    out_dir: Path,
    scene: Scene,
    entries: list[ReportEntry],
    rows: list[dict[str, float]],
    columns: list[str],
    files: list[ResultFile],
    missing: list[str],
    root: Path,
) -> Path:
    """``summary.md``: the metrics table in markdown, links to the result files and the report's own files, and the
    input artifacts of each entry (relative to ``root``)."""
    lines = [f"# SurfaceSplat report: {scene.name}", "",
             f"{len(scene.train_views)} training views, {len(scene.test_views)} held-out views{held_out_note(scene)}",
             ""]
    if columns:
        lines += ["| method | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
        lines += [f"| {e.label} | " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for e, r in zip(entries, rows)]
    else:
        lines.append("No metrics.")
    lines += ["", "## Results", ""] + [f"- [`{f.path}`]({f.path}): {f.description}" for f in files]
    report_files = {p.relative_to(out_dir).as_posix() for p in out_dir.rglob("*") if p.is_file()} | {"summary.md"}
    lines += ["", "## Report files", ""] + [f"- [`{f}`]({f})" for f in sorted(report_files)]
    lines += ["", "## Inputs", "", f"Paths relative to the folder `{root.name}/` (the scene's folder of the workdir).", ""]
    for e in entries:
        parts = [f"metrics `{shown(e.metrics, root)}`"]
        parts += [f"mesh `{shown(e.mesh, root)}`"] if e.mesh is not None else []
        parts += [f"renders `{shown(e.renders, root)}`"] if e.renders is not None else []
        parts += [f"{title} log `{shown(p, root)}`" for title, p in e.logs.items()]
        lines.append(f"- **{e.label}**: " + ", ".join(parts))
    if missing:
        lines += ["", "## Missing inputs", ""] + [f"- {m}" for m in missing]
    path = out_dir / "summary.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
