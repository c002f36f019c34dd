"""Configuration: one YAML tree = configs/default.yaml <- --config FILE(s) <- --set key.path=value overrides.

Every key must exist in ``default.yaml``; an unknown key is an error naming the closest valid key, and every value
must have its field's type and range (``pipeline.schema``), checked per file / override so the error names it. Each
stage reads its own section(s) as a typed dataclass (see ``SECTIONS``), so a stage's signature covers exactly what it
depends on.
"""
from __future__ import annotations

import copy
import difflib
import importlib
import shlex
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional

import yaml

from pipeline.schema import canonical_tree, check_tree
from stages.common import config_from_dict

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "default.yaml"

# section name -> "module:DataclassName" (imported lazily: reading configs must not import torch-heavy modules).
SECTIONS: dict[str, str] = {
    "scene": "stages.scene.config:SceneConfig",
    "demo": "stages.scene.config:DemoSceneConfig",
    "sparse": "stages.sparse:SparseConfig",
    "stereo": "stages.stereo:StereoConfig",
    "visual_hull": "stages.visual_hull:VisualHullConfig",
    "coarse_sdf": "stages.sdf.config:CoarseSDFConfig",
    "mesh": "stages.sdf.config:MeshConfig",
    "fine_sdf": "stages.sdf.config:FineSDFConfig",
    "sample_points": "stages.gaussians.config:SamplePointsConfig",
    "gaussians": "stages.gaussians.config:GaussiansConfig",
    "expand_poses": "stages.poses:ExpandPosesConfig",
    "novel_views": "stages.gaussians.config:NovelViewsConfig",
    "evaluate": "stages.evaluate.config:EvaluateConfig",
    "tsdf": "stages.tsdf:TSDFConfig",
    "neusg": "stages.neusg.config:NeuSGConfig",
    "cycle": "pipeline.settings:CycleConfig",
    "cluster": "pipeline.settings:ClusterConfig",
}


# Keys that follow another key unless a config file or override sets them: a budget set once reaches both stages.
# default.yaml gives the two the same default (tests/test_config.py).
FOLLOWS: dict[str, str] = {
    "fine_sdf.batch_rays": "coarse_sdf.batch_rays",  # photograph rays a step: the fine stage's as the coarse stage's
    "tsdf.resolution": "fine_sdf.resolution",  # the 3DGS-only mesh at the SDF methods' grid (a like-for-like baseline)
}


class ConfigError(ValueError):
    """A configuration file or override is invalid (unknown key, bad value, unreadable file)."""


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: invalid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections")
    return data


def _check_known(tree: Mapping[str, Any], defaults: Mapping[str, Any], origin: str) -> None:
    valid = _flatten(defaults)
    sections = {k for k in valid} | {k.rsplit(".", 1)[0] for k in valid if "." in k}
    free = tuple(k + "." for k, v in valid.items() if isinstance(v, Mapping))  # `{}` defaults: free-form mappings
    for key, value in _flatten(tree).items():
        if key in valid or (isinstance(value, Mapping) and key in sections) or key.startswith(free):
            continue
        close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.0)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ConfigError(f"{origin}: unknown config key '{key}'{hint}")


def _check_values(tree: Mapping[str, Any], origin: str) -> None:
    """Types (from the section dataclasses), enumerations and ranges of the values a file or override sets."""
    for key, problem in check_tree(tree, SECTIONS):
        raise ConfigError(f"{origin}: '{key}' {problem}")


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)
    return base


def parse_overrides(text: str | Iterable[str]) -> list[tuple[str, Any]]:
    """Parse ``key.path=value`` items (a whitespace-separated string or a list); values are YAML scalars/lists."""
    items = shlex.split(text) if isinstance(text, str) else list(text)
    out = []
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key.path=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw != "" else None
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {item!r}: invalid value: {e}") from None
        out.append((key.strip(), value))
    return out


def load_config(config_files: str | Iterable[str] = "", overrides: str | Iterable[str] = "") -> dict[str, Any]:
    """Merge default.yaml, the given config files (comma-separated string or list) and the overrides; then each
    ``FOLLOWS`` key that none of them sets takes its leader's value, and every value takes its field's type
    (``pipeline.schema.canonical_tree``: one setting written two ways has one signature)."""
    defaults = _read_yaml(DEFAULT_CONFIG)
    cfg = copy.deepcopy(defaults)
    explicit: set[str] = set()
    files = [f for f in (config_files.split(",") if isinstance(config_files, str) else config_files) if f]
    for f in files:
        path = Path(f)
        if not path.exists() and (CONFIG_DIR / f).exists():
            path = CONFIG_DIR / f
        data = _read_yaml(path)
        _check_known(data, defaults, str(path))
        _check_values(data, str(path))
        _merge(cfg, data)
        explicit |= set(_flatten(data))
    for key, value in parse_overrides(overrides):
        tree: dict[str, Any] = {}
        node = tree
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
        _check_known(tree, defaults, f"--set {key}")
        _check_values(tree, "--set")
        _merge(cfg, tree)
        explicit.add(key)
    for follower, leader in FOLLOWS.items():
        if follower not in explicit:
            (fs, fk), (ls, lk) = follower.split("."), leader.split(".")
            cfg[fs] = {**(cfg.get(fs) or {}), fk: copy.deepcopy((cfg.get(ls) or {}).get(lk))}
    try:
        return canonical_tree(cfg, SECTIONS)
    except ValueError as e:  # only default.yaml itself can get here: every file and override is checked above
        raise ConfigError(f"{DEFAULT_CONFIG}: {e}") from None


def section_class(name: str) -> type:
    """The dataclass that types section ``name``."""
    module, cls = SECTIONS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def section(cfg: Mapping[str, Any], name: str) -> Any:
    """Build the typed dataclass of section ``name`` from a merged config tree."""
    values = cfg.get(name) or {}
    try:
        return config_from_dict(section_class(name), dict(values))
    except (KeyError, TypeError) as e:
        raise ConfigError(f"section '{name}': {e}") from None


def dump(cfg: Mapping[str, Any], path: Optional[Path] = None) -> str:
    text = yaml.safe_dump(dict(cfg), sort_keys=False)
    if path is not None:
        Path(path).write_text(text)
    return text
