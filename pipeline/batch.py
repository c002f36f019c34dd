"""One workflow over many scenes: ``Batch --scenes-file scenes.yaml`` (or ``surfacesplat batch scenes.yaml``).

The YAML is a list of entries ``{scene: PATH_OR_NAME, task: SurfaceSplatCycle, config: FILE, set: "a.b=1"}``
(``task``/``config``/``set`` optional; ``defaults:`` at the top level applies to every entry), e.g.::

    defaults: {task: SurfaceSplatCycle, config: configs/dtu.yaml}
    scenes:
      - {scene: data/dtu/scan24}
      - {scene: data/dtu/scan37, set: "scene.train_views=[25,22,28]"}
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import luigi
import yaml

from pipeline.base import DEFAULT_WORKDIR
from stages.common import InputError


def read_batch(path: Path) -> list[dict[str, Any]]:
    """Entries of a batch file, defaults applied; errors name the file."""
    data = yaml.safe_load(Path(path).read_text()) or {}
    if isinstance(data, list):
        data = {"scenes": data}
    defaults = data.get("defaults", {}) or {}
    entries = []
    for i, item in enumerate(data.get("scenes") or []):
        entry = {"task": "SurfaceSplatCycle", "config": "", "set": "", **defaults, **(item or {})}
        if "scene" not in entry:
            raise InputError(path, f"entry {i} has no 'scene'")
        entries.append(entry)
    if not entries:
        raise InputError(path, "no scenes listed")
    return entries


class Batch(luigi.WrapperTask):
    """Run one workflow task per scene listed in a YAML file (parallel with --workers N)."""

    scenes_file = luigi.Parameter(description="YAML list of {scene, task, config, set}")
    workdir = luigi.Parameter(default=DEFAULT_WORKDIR, description="artifact root (env SURFACESPLAT_WORKDIR)")

    def requires(self) -> list[luigi.Task]:
        import pipeline

        tasks = []
        for entry in read_batch(Path(self.scenes_file)):
            cls = getattr(pipeline, entry["task"], None)
            if cls is None:
                raise InputError(self.scenes_file, f"unknown task {entry['task']!r}")
            tasks.append(cls(scene=str(entry["scene"]), config=entry["config"], set=entry["set"],
                             workdir=self.workdir))
        return tasks
