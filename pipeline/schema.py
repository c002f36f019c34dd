"""Types and limits of every config key, checked when a config is loaded (before anything runs).

Types come from the type hints of the section dataclasses (``int``, ``float``, ``bool``, ``str``, ``Literal[...]``
enumerations, ``Optional``, ``tuple[int, ...]``, ``dict``), read from the dataclass *source* with ``ast`` so that
loading a config never imports a stage module (torch, pycolmap, open3d). ``LIMITS`` adds the ranges a stage needs.
"""
from __future__ import annotations

import ast
import fnmatch
import functools
import math
import re
from pathlib import Path
from typing import Any, Literal, Mapping, Optional, Union, get_args, get_origin

# Inclusive (minimum, maximum) of numeric keys; "*" matches any section. None = unbounded. A key listed in POSITIVE
# must also be > 0 (floats whose 0 would divide or stall).
LIMITS: dict[str, tuple[Optional[float], Optional[float]]] = {
    "*.iterations": (1, None),
    "*.resolution": (2, None),
    "*.resolution_start": (2, None),
    "*.hull_resolution": (0, None),  # 0 = from the SDF grid's resolution
    "demo.resolution": (8, None),
    "*.batch_rays": (1, None),
    "*.anchor_batch": (1, None),
    "*.*chunk": (1, None),
    "*.render_supersample": (1, 8),
    "*.edge_rays": (1, 8),
    "*.*_every": (1, None),
    "*.log_every": (0, None),  # 0 = auto
    "*.checkpoint_every": (0, None),  # 0 = auto
    "*.*_frac": (0, 1),  # schedules as fractions of the run (0 = never / from the start)
    "*.*_weight": (0, None),
    "*.seed": (0, None),
    "*.net_width": (1, None),
    "*.net_depth": (0, None),
    "*.feature_channels": (1, None),
    "*.*_freqs": (0, None),
    "*.fg_ratio": (0, 1),
    "fine_sdf.extra_rays": (0, None),
    "*.*sigma": (0, None),  # blur widths in voxels (0 = off)
    "*.*fairing_*": (0, None),  # fairing times and widths in voxels (tau 0 = off)
    "*.lr_final_ratio": (0, 1),
    "*.bbox_padding": (0, None),
    "*.mask_dilation": (0, None),
    "*.alpha_threshold": (0, 1),
    "novel_views.mask_coverage": (0, 0.5),
    "novel_views.max_translucent": (0, 1),
    "novel_views.alpha_floor": (0, 0.99),  # the coverage divides by 1 - floor
    "novel_views.confidence_depth": (0, None),  # 0 = off
    "novel_views.confidence_angle_deg": (0, 180),  # 0 = off
    "novel_views.confidence_photo": (0, None),  # 0 = off
    "novel_views.confidence_photo_views": (1, None),
    "novel_views.confidence_photo_radius": (0, None),
    "scene.downscale": (1, None),
    "scene.n_train": (2, None),  # SurfaceSplat needs at least two training views
    "scene.n_test": (0, None),
    "scene.*_views": (0, None),  # view indices
    "scene.holdout_every": (0, None),  # 0 = no held-out views by default
    "demo.n_train": (2, None),
    "demo.n_test": (0, None),
    "sparse.max_image_size": (16, None),
    "sparse.max_num_features": (1, None),
    "sparse.min_track_length": (2, None),
    "stereo.depth_planes": (2, None),
    "stereo.window": (1, None),
    "stereo.sources": (1, None),
    "stereo.slants": (0, None),
    "stereo.best_sources": (0, None),
    "gaussians.sh_degree": (0, 3),
    "gaussians.sh_views_per_coefficient": (0, None),  # 0 = no cap
    "gaussians.init_opacity": (0, 1),
    "gaussians.lambda_dssim": (0, 1),
    "gaussians.max_gaussians": (0, None),
    "sample_points.points_per_view": (1, None),
    "sample_points.n_random": (0, None),
    "expand_poses.n_views": (1, None),
    "expand_poses.parallax_deg": (0, 90),
    "expand_poses.max_elevation_deg": (0, 90),
    "evaluate.n_samples": (1, None),
    "evaluate.roughness_points": (2, None),
    "tsdf.n_interpolated": (0, None),
    "cycle.cycles": (1, None),
    "cluster.cpus": (1, None),
    "cluster.gpus": (0, None),
    "threads": (0, None),
}
POSITIVE = ("*.lr*", "*.step_ratio", "*.inv_s_*", "demo.focal", "demo.radius", "tsdf.sdf_trunc",
            "*.position_lr_*", "*.feature_lr", "*.opacity_lr", "*.scaling_lr", "*.rotation_lr", "*.percent_dense",
            "*.gaussian_*_lr*", "fine_sdf.extra_rays", "visual_hull.truncation", "cluster.poll_seconds",
            "evaluate.thresholds_*", "evaluate.roughness_radius_rel")
DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")
TOP_LEVEL: dict[str, Any] = {"device": str, "threads": int}  # keys outside sections


ROOT = Path(__file__).resolve().parents[1]
BASE_NAMES: dict[str, Any] = {"Literal": Literal, "Optional": Optional, "Union": Union, "tuple": tuple, "dict": dict,
                              "list": list, "int": int, "float": float, "bool": bool, "str": str}


def _module_tree(module: str) -> ast.Module:
    """Parsed source of a project module (no import: finding a spec would import its package)."""
    base = ROOT.joinpath(*module.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return ast.parse(path.read_text(), str(path))
    raise ImportError(f"config section module {module} not found under {ROOT}")


def _eval(node: ast.expr, names: dict[str, Any]) -> Any:
    """Value of a type expression of our own source, with only typing constructs in scope (no builtins)."""
    return eval(compile(ast.Expression(node), "<type hint>", "eval"), {"__builtins__": {}, **names})


@functools.lru_cache(maxsize=None)
def _names(module: str) -> dict[str, Any]:
    """Typing names and module-level type aliases (``Backend = Literal[...]``, also imported from project modules)."""
    names = dict(BASE_NAMES)
    for node in _module_tree(module).body:
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in ("stages", "pipeline"):
            try:
                found = _names(node.module)
            except ImportError:
                continue
            names.update({a.asname or a.name: found[a.name] for a in node.names if a.name in found})
        elif (isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name)
              and isinstance(node.value, ast.Subscript)):
            try:
                names[node.targets[0].id] = _eval(node.value, names)
            except Exception:  # a subscript that is not a type alias
                pass
    return names


@functools.lru_cache(maxsize=None)
def field_types(spec: str) -> dict[str, Any]:
    """``{field: type}`` of the dataclass ``"module:Class"``, from its source (bases in the same module included)."""
    module, name = spec.split(":")
    names = _names(module)
    classes = {n.name: n for n in _module_tree(module).body if isinstance(n, ast.ClassDef)}

    def collect(cls: ast.ClassDef) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for base in cls.bases:
            if isinstance(base, ast.Name) and base.id in classes:
                out.update(collect(classes[base.id]))
        for stmt in cls.body:
            if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
                try:
                    out[stmt.target.id] = _eval(stmt.annotation, names)
                except Exception:
                    out[stmt.target.id] = Any  # a type we do not check
        return out

    return collect(classes[name])


def _describe(t: Any) -> str:
    if get_origin(t) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(t))
    names = {int: "an integer", float: "a number", bool: "true or false", str: "a string", dict: "a mapping"}
    if t in names:
        return names[t]
    if get_origin(t) is tuple:
        return f"a list of {_describe(get_args(t)[0]).replace('an ', '').replace('a ', '')}s"
    return str(t)


def check_type(key: str, value: Any, t: Any) -> Any:
    """``value`` converted to type ``t`` (an integer or a number string such as YAML's ``1e-3`` to float, a list to a
    tuple).

    Raises:
        ValueError: the value does not have the type; the message says what was expected.
    """
    origin, args = get_origin(t), get_args(t)
    if t is Any:
        return value
    if origin is Union:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return check_type(key, value, inner[0] if len(inner) == 1 else Any)
    bad = ValueError(f"expected {_describe(t)}, got {value!r}")
    if origin is Literal:
        if value not in args:
            raise bad
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise bad
        return tuple(check_type(key, v, args[0]) for v in value)
    if t is bool:
        if not isinstance(value, bool):
            raise bad
    elif t is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
    elif t is float:
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise bad from None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"expected a finite number, got {value!r}")
        value = float(value)  # 10 and 10.0 (and YAML's 1e1) are one setting
    elif t is str:  # None: an empty `--set key=`; a YAML number is its text (cluster.time: 10)
        if isinstance(value, bool) or not (value is None or isinstance(value, (str, int, float))):
            raise bad
    elif t is dict:
        if not isinstance(value, Mapping):
            raise bad
    return value


def _plain(value: Any) -> Any:
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value


def canonical_tree(tree: Mapping[str, Any], sections: Mapping[str, str]) -> dict[str, Any]:
    """A checked config tree with every value in its field's type (floats as floats, lists as lists), so that one
    setting written two ways (``10`` / ``10.0``, ``1e-3`` / ``0.001``) has one stage signature.

    Raises:
        ValueError: a value does not have its field's type (``check_tree`` names it first).
    """
    out: dict[str, Any] = {}
    for name, value in tree.items():
        if name in sections and isinstance(value, Mapping):
            types = field_types(sections[name])
            out[name] = {k: _plain(check_type(f"{name}.{k}", v, types.get(k, Any))) for k, v in value.items()}
        else:
            out[name] = _plain(check_type(name, value, TOP_LEVEL.get(name, Any)))
    return out


def _matches(key: str, patterns: Any) -> list[str]:
    return [p for p in patterns if fnmatch.fnmatchcase(key, p)]


def check_limits(key: str, value: Any) -> None:
    """Range of a numeric (or list of numbers) value; the most specific matching ``LIMITS`` entry wins."""
    values = value if isinstance(value, (list, tuple)) else [value]
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        matches = _matches(key, LIMITS)
        if matches:
            lo, hi = LIMITS[max(matches, key=lambda p: (p.count("*") == 0, len(p) - 2 * p.count("*")))]
            if lo is not None and v < lo:
                raise ValueError(f"must be >= {lo:g}, got {v!r}")
            if hi is not None and v > hi:
                raise ValueError(f"must be <= {hi:g}, got {v!r}")
        if _matches(key, POSITIVE) and v <= 0:
            raise ValueError(f"must be > 0, got {v!r}")


def check_tree(tree: Mapping[str, Any], sections: Mapping[str, str]) -> list[tuple[str, str]]:
    """``[(key, problem)]`` of every value of a (partial) config tree that has the wrong type or is out of range."""
    problems = []
    for name, value in tree.items():
        if name in sections and isinstance(value, Mapping):
            types = field_types(sections[name])
            items = [(f"{name}.{k}", v, types.get(k, Any)) for k, v in value.items()]
        else:
            items = [(name, value, TOP_LEVEL.get(name, Any))]
        for key, v, t in items:
            try:
                v = check_type(key, v, t)
                check_limits(key, v)
                if key == "device" and not DEVICE.fullmatch(v):
                    raise ValueError(f"expected auto, cpu, cuda or cuda:N, got {v!r}")
            except ValueError as e:
                problems.append((key, str(e)))
    return problems
