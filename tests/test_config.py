"""Config loading: merging, overrides, unknown keys, and default.yaml in sync with the stage dataclasses."""
from __future__ import annotations

import dataclasses
import importlib.util
import typing
from pathlib import Path

import pytest
import yaml

from pipeline.config import (
    CONFIG_DIR, DEFAULT_CONFIG, FOLLOWS, SECTIONS, ConfigError, load_config, parse_overrides, section, section_class,
)
from pipeline.schema import field_types


def test_override_and_files_merge() -> None:
    cfg = load_config("configs/demo.yaml", "scene.train_views=[1,2,3] scene.downscale=2")
    assert cfg["scene"]["train_views"] == [1, 2, 3] and cfg["scene"]["downscale"] == 2
    assert parse_overrides("a.b=1 c='x y'") == [("a.b", 1), ("c", "x y")]


def test_derived_defaults_reproduce_the_presets_values() -> None:
    """The rules behind ``null`` defaults give the values the presets used to set by hand."""
    demo = load_config("configs/demo.yaml")
    assert section(demo, "fine_sdf").geometry_freqs == 4  # 96^3: the preset's old explicit 4
    assert section(load_config(""), "fine_sdf").geometry_freqs == 6  # 256^3: the old default 6
    assert section(load_config("", "fine_sdf.position_freqs=3"), "fine_sdf").geometry_freqs == 3
    assert section(demo, "coarse_sdf").carving_resolution == 48 and section(load_config(""), "coarse_sdf").carving_resolution == 64


def test_fine_batch_follows_the_coarse_batch_unless_set(tmp_path: Path) -> None:
    """``FOLLOWS``: a budget set once reaches both stages; a value set for the follower itself wins."""
    defaults = yaml.safe_load(DEFAULT_CONFIG.read_text())
    for follower, leader in FOLLOWS.items():  # the rule changes nothing where no config sets the leader
        (fs, fk), (ls, lk) = follower.split("."), leader.split(".")
        assert defaults[fs][fk] == defaults[ls][lk], follower
    assert load_config("configs/demo.yaml")["fine_sdf"]["batch_rays"] == 1024  # the preset's coarse 1024
    assert load_config("configs/demo.yaml")["tsdf"]["resolution"] == 96  # the preset's fine grid
    assert load_config("configs/demo.yaml", "coarse_sdf.batch_rays=2048")["fine_sdf"]["batch_rays"] == 2048
    both = load_config("configs/demo.yaml", "coarse_sdf.batch_rays=2048 fine_sdf.batch_rays=512")
    assert (both["coarse_sdf"]["batch_rays"], both["fine_sdf"]["batch_rays"]) == (2048, 512)
    own = tmp_path / "own.yaml"
    own.write_text("fine_sdf:\n  batch_rays: 300\n")
    assert load_config(["configs/demo.yaml", str(own)])["fine_sdf"]["batch_rays"] == 300
    assert load_config([str(own), "configs/demo.yaml"])["fine_sdf"]["batch_rays"] == 300  # set is set, in any file


def test_exponent_without_dot_is_a_number() -> None:
    cfg = load_config("", "coarse_sdf.lr_sdf=1e-3")  # YAML 1.1 reads this as the string "1e-3"
    assert section(cfg, "coarse_sdf").lr_sdf == 1e-3
    with pytest.raises(ConfigError, match="'coarse_sdf.lr_sdf' expected a number, got 'fast'"):
        load_config("", "coarse_sdf.lr_sdf=fast")


def test_one_setting_written_two_ways_has_one_signature(tmp_path: Path) -> None:
    """A float field's ``10`` and ``10.0``, ``1e-3`` and ``0.001`` are one setting: the same config tree and the
    same stage signature (so the cache is reused); an integer field keeps its integers."""
    import pipeline

    ways = [("fine_sdf.inv_s_end=500", "fine_sdf.inv_s_end=500.0"), ("coarse_sdf.lr_sdf=1e-3", "coarse_sdf.lr_sdf=0.001"),
            ("fine_sdf.upsample_at_frac=[1]", "fine_sdf.upsample_at_frac=[1.0]")]
    for a, b in ways:
        assert load_config("configs/tiny.yaml", a) == load_config("configs/tiny.yaml", b), a
        tasks = [pipeline.FineSDF(scene="demo", config="configs/tiny.yaml", set=s, workdir=str(tmp_path)) for s in (a, b)]
        assert tasks[0].signature == tasks[1].signature, a
    cfg = load_config("configs/tiny.yaml", "fine_sdf.inv_s_end=500")
    assert type(cfg["fine_sdf"]["inv_s_end"]) is float and cfg["fine_sdf"]["upsample_at_frac"] == [0.5]
    assert type(cfg["fine_sdf"]["iterations"]) is int and yaml.safe_load(yaml.safe_dump(cfg)) == cfg


def test_unknown_key_names_closest() -> None:
    with pytest.raises(ConfigError, match="did you mean 'scene.n_train'"):
        load_config("", "scene.n_trian=3")


def test_unknown_key_in_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("scene:\n  downscal: 2\n")
    with pytest.raises(ConfigError, match=r"bad.yaml.*scene.downscale"):
        load_config(str(bad))


def test_missing_config_file() -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config("nope.yaml")


@pytest.mark.parametrize("name", sorted(SECTIONS))
def test_default_yaml_matches_dataclass(name: str) -> None:
    defaults = yaml.safe_load(DEFAULT_CONFIG.read_text())
    assert name in defaults, f"section {name} missing from default.yaml"
    module = SECTIONS[name].split(":")[0]
    assert importlib.util.find_spec(module) is not None, f"{module} missing"
    obj = section(defaults, name)
    fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    assert set(fields) == set(defaults[name] or {}), f"{name}: yaml keys differ from dataclass fields"
    for key, value in (defaults[name] or {}).items():
        want = tuple(value) if isinstance(value, list) else value
        assert fields[key] == want, f"{name}.{key}: yaml default {value!r} != dataclass default {fields[key]!r}"


@pytest.mark.parametrize("preset", sorted(p.name for p in CONFIG_DIR.glob("*.yaml")))
def test_every_preset_loads(preset: str) -> None:
    cfg = load_config(preset)
    for name in SECTIONS:
        section(cfg, name)


@pytest.mark.parametrize("name", sorted(SECTIONS))
def test_schema_types_are_the_dataclass_type_hints(name: str) -> None:
    """The types read from the dataclass source (no import) are what the imported dataclass declares."""
    assert field_types(SECTIONS[name]) == typing.get_type_hints(section_class(name))


def test_fine_meshes_take_the_fine_fairing_time() -> None:
    cfg = load_config("configs/demo.yaml", "fine_sdf.mesh_fairing_tau=6")
    mesh = section(cfg, "mesh")
    fine_mesh = section(cfg, "fine_sdf").mesh_config(mesh)
    assert mesh.fairing_tau == 2.0 and fine_mesh.fairing_tau == 6.0
    assert dataclasses.replace(fine_mesh, fairing_tau=mesh.fairing_tau) == mesh
