"""The one base class of every cached stage task.

``StageTask`` computes the stage signature, finds its inputs through the upstream tasks' folders, runs the stage
function into ``<signature>.partial/``, writes ``manifest.json`` and renames the folder into place. Its Luigi target is
the manifest: a stage is complete when its manifest exists and the files of its folder have the sizes it lists.
"""
from __future__ import annotations

import functools
import logging
import os
import time
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, Mapping, Optional

import luigi

from pipeline import artifacts, errors
from pipeline.config import load_config, section
from pipeline.fingerprint import code_fingerprint
from stages.common import CONSOLE, InputError, ProgressFn, duration

logger = logging.getLogger("pipeline")

DEFAULT_WORKDIR = os.environ.get("SURFACESPLAT_WORKDIR", "workdir")


@functools.lru_cache(maxsize=64)
def _cached_config(config: str, overrides: str) -> dict[str, Any]:
    return load_config(config, overrides)


class PipelineTask(luigi.Task):
    """Parameters shared by every task of the workflow."""

    scene = luigi.Parameter(description="built-in scene name ('demo') or a scene folder (DTU, MobileBrick, Blender, "
                                        "instant-ngp / nerfstudio, LLFF, COLMAP)")
    config = luigi.Parameter(default="", description="comma-separated YAML files merged over configs/default.yaml")
    set = luigi.Parameter(default="", description="overrides 'a.b=1 c.d=[1,2]' (whitespace-separated key=value)")
    workdir = luigi.Parameter(default=DEFAULT_WORKDIR, description="artifact root (env SURFACESPLAT_WORKDIR)")

    @property
    def cfg(self) -> dict[str, Any]:
        """The merged configuration tree (cached per (config, set))."""
        return _cached_config(self.config, self.set)

    @property
    def scene_name(self) -> str:
        return self.scene if self.is_builtin_scene else Path(self.scene).resolve().name

    @property
    def is_builtin_scene(self) -> bool:
        return self.scene == "demo"

    @property
    def scene_root(self) -> Path:
        return Path(self.workdir) / self.scene_name

    def variant(self, cls: type["PipelineTask"], extra_set: str = "", **params: Any) -> "PipelineTask":
        """The task ``cls`` with the same scene/config and ``extra_set`` appended to the overrides."""
        overrides = " ".join(s for s in (self.set, extra_set) if s)
        return self.clone(cls, set=overrides, **params)


class StageTask(PipelineTask):
    """A cached stage.

    Subclasses set ``sections``/``version``, implement ``upstream()`` (named upstream stages) and
    ``compute(out_dir: Path, progress: ProgressFn) -> result dataclass``, which calls the stage function of ``stages/``.
    """

    version: str = "1"  # bump when the stage's code changes its outputs
    sections: tuple[str, ...] = ()  # config sections the stage reads (part of the signature)
    gpu: bool = False  # whether the stage benefits from a GPU (cluster resources, Luigi 'gpu' resource)

    # -- wiring -------------------------------------------------------------------------------------------------
    def upstream(self) -> dict[str, "StageTask"]:
        """Named upstream stages; their folders are this stage's inputs."""
        return {}

    def requires(self) -> dict[str, "StageTask"]:
        up = self.upstream()
        self.check_inputs()  # Luigi asks the root task first: bad input stops the run before anything is scheduled
        return up

    def validate(self) -> None:
        """Raise ``InputError`` / ``ConfigError`` for bad input it can see before anything runs (default none)."""

    def check_inputs(self) -> None:
        """``validate()`` this stage and every stage upstream of it (each once per process)."""
        if getattr(self, "_inputs_checked", False):
            return
        with errors.reporting(self.workdir):
            self.validate()
            for task in self.upstream().values():
                task.check_inputs()
        self._inputs_checked = True

    def inp(self, name: str) -> Path:
        """Folder of the upstream stage ``name``."""
        return self.upstream()[name].folder.root

    def extra_signature(self) -> dict[str, Any]:
        """Anything else the outputs depend on (e.g. the source scene's fingerprint)."""
        return {}

    @property
    def code_skip(self) -> tuple[str, ...]:
        """Project functions the class refers to that this task never calls, left out of its code fingerprint."""
        return ()

    @property
    def resources(self) -> dict[str, int]:  # type: ignore[override]
        return {"gpu": 1} if self.gpu and self.cluster_backend == "local" and self.device_kind == "cuda" else {}

    @property
    def device_kind(self) -> str:
        name = str(self.cfg.get("device", "auto"))
        if name == "auto":  # decided without touching CUDA in the scheduling process
            return "cuda" if os.environ.get("CUDA_VISIBLE_DEVICES", "") not in ("", "-1") else "cpu"
        return "cuda" if name.startswith("cuda") else "cpu"

    @property
    def cluster_backend(self) -> str:
        return str((self.cfg.get("cluster") or {}).get("backend", "local"))

    # -- identity -----------------------------------------------------------------------------------------------
    def section_values(self) -> dict[str, Any]:
        return {name: (self.cfg.get(name) or {}) for name in self.sections}

    @property
    @functools.lru_cache(maxsize=None)
    def lineage(self) -> dict[str, str]:
        """What the signature is made of, as three hashes over this stage and every stage it depends on.

        ``code``: stage versions and code fingerprints; ``input``: the source scene's fingerprint
        (``extra_signature``); ``config``: the rest (stage names, the config sections they read, the shape of the
        graph). A folder of this stage with the same ``config`` lineage is its result for older code or another
        input (``cache_state``).
        """
        up = sorted(self.upstream().items())
        parts = {
            "code": {"version": self.version, "code": code_fingerprint(type(self), StageTask, self.code_skip),
                     "upstream": {k: t.lineage["code"] for k, t in up}},
            "input": {"extra": self.extra_signature(), "upstream": {k: t.lineage["input"] for k, t in up}},
            "config": {"stage": type(self).__name__, "config": self.section_values(),
                       "upstream": {k: t.lineage["config"] for k, t in up}},
        }  # fmt: skip
        return {name: artifacts.signature(part) for name, part in parts.items()}

    @property
    @functools.lru_cache(maxsize=None)
    def signature(self) -> str:
        return artifacts.signature(self.lineage)

    @property
    def label(self) -> str:
        """The stage's name for people: ``FineSDF``, ``FineSDF[cycle 2]``."""
        cycle = getattr(self, "cycle", None)
        return type(self).__name__ + ("" if cycle is None else f"[cycle {cycle}]")

    @property
    def folder(self) -> artifacts.StageFolder:
        return artifacts.StageFolder(self.scene_root / type(self).__name__ / self.signature)

    def output(self) -> luigi.LocalTarget:
        return luigi.LocalTarget(str(self.folder.manifest))

    def complete(self) -> bool:
        """The manifest exists and the folder's files have the sizes it lists; a folder that fails this check is
        named in a warning and recomputed (``run`` moves it aside)."""
        with errors.reporting(self.workdir):  # a bad config or scene can already fail the signature
            folder = self.folder
        if not folder.manifest.exists():
            return False
        problems = folder.problems()
        if problems:
            _warn_invalid(str(folder.root), "; ".join(problems[:3]))
        return not problems

    def cache_state(self) -> str:
        """``done``; ``invalid`` (fails its size check); ``partial`` (an interrupted run, resumed by the next);
        ``stale (code)`` / ``stale (input)`` (only results of older code / another input exist); ``missing``."""
        folder = self.folder
        if folder.manifest.exists():
            return "invalid" if folder.problems() else "done"
        if folder.partial.exists():
            return "partial"
        mine = self.lineage
        same = [other for other in artifacts.sibling_lineages(folder) if other.get("config") == mine["config"]]
        if any(other.get("input") == mine["input"] for other in same):
            return "stale (code)"
        return "stale (input)" if same else "missing"

    def typed(self, name: str) -> Any:
        """The typed dataclass of config section ``name``."""
        return section(self.cfg, name)

    @property
    def device(self) -> Any:
        from stages.common import resolve_device

        return resolve_device(str(self.cfg.get("device", "auto")))

    # -- running ------------------------------------------------------------------------------------------------
    def run(self) -> None:
        folder = self.folder
        with folder.locked():
            if folder.manifest.exists():
                problems = folder.problems()
                if not problems:  # another worker finished it while we waited for the lock
                    return
                folder.set_aside(problems)
            logger.info("%s: started", self.label, extra=CONSOLE)
            start = time.time()
            if self.cluster_backend == "slurm":
                from pipeline.cluster import run_on_cluster

                run_on_cluster(self)
                if not folder.is_complete():
                    raise RuntimeError(f"{type(self).__name__}: cluster job ended without writing {folder.manifest}")
            else:
                self.run_here()
            logger.info("%s: done in %s", self.label, duration(time.time() - start), extra=CONSOLE)

    def run_here(self, job_id: Optional[str] = None) -> None:
        """Compute the stage in this process (the local backend, or a cluster job on its compute node)."""
        folder = self.folder
        out_dir = folder.begin()
        threads = int(self.cfg.get("threads") or 0)
        if threads > 0:
            import torch

            torch.set_num_threads(threads)
        logger.info("%s: computing in %s", self.label, out_dir)
        start = time.time()
        try:
            result = self.compute(out_dir, self._progress())
        except InputError:
            folder.discard_partial()  # bad input: nothing to resume, leave no artifact
            raise
        manifest = {
            "stage": type(self).__name__,
            "signature": self.signature,
            "version": self.version,
            "lineage": self.lineage,
            "scene": self.scene,
            "config": self.section_values(),
            "upstream": {k: {"stage": type(t).__name__, "signature": t.signature} for k, t in self.upstream().items()},
            "environment": artifacts.environment(),
            "device": str(self.device) if self.gpu else "cpu",
            "wall_time_s": round(time.time() - start, 3),
            "finished": artifacts.now(),
            "job_id": job_id,
            "figures": _figures(result),
        }
        folder.commit(manifest)
        logger.info("%s: computed in %.1f s -> %s", self.label, manifest["wall_time_s"], folder.root)

    def _progress(self) -> ProgressFn:
        last = [0.0]

        def report(fraction: float, message: str) -> None:
            now = time.time()
            if now - last[0] < 1.0 and fraction < 1.0:
                return
            last[0] = now
            try:
                self.set_progress_percentage(int(100 * fraction))
                self.set_status_message(message)
            except Exception:  # no scheduler attached (run_here on a compute node): tqdm still shows progress
                pass

        return report

    def figures(self) -> dict[str, Any]:
        """Key figures of a completed stage (from its manifest)."""
        return artifacts.read_manifest(self.folder.root).get("figures", {})


@functools.lru_cache(maxsize=None)
def _warn_invalid(folder: str, problems: str) -> None:
    """Warn once per process about a folder that fails its size check."""
    logger.warning("%s: fails its size check (%s); it will be recomputed", folder, problems)


def _figures(result: Any) -> dict[str, Any]:
    if result is None:
        return {}
    if is_dataclass(result):
        result = asdict(result)
    if isinstance(result, Mapping):
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in result.items()}
    return {"result": str(result)}
