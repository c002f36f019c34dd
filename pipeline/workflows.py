"""Top-level workflows: evaluation of each method, SurfaceSplat's N cycles, the baselines and the ablation table."""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import luigi

from pipeline import artifacts
from pipeline.base import StageTask
from pipeline.config import ConfigError
from pipeline.tasks import (
    CoarseSDF,
    FineSDF,
    GaussianMesh,
    PrepareScene,
    SceneStage,
    TrainGaussians,
    VisualHull,
)
from stages.common import InputError, ProgressFn

if TYPE_CHECKING:
    from stages.export.run import ExportInputs

# method name -> (stage producing mesh.ply or None, stage producing renders/test/ or None)
METHODS = ("surfacesplat", "sdf_only", "gaussians_only", "gaussians", "coarse_sdf", "neusg", "visual_hull")


class Evaluate(SceneStage):
    """Metrics of one method's mesh (vs ground truth) and held-out renders (vs the test views) -> metrics.json."""

    sections = ("evaluate",)
    method = luigi.ChoiceParameter(choices=METHODS, default="surfacesplat", description="which method's outputs")
    cycle = luigi.IntParameter(default=1, description="SurfaceSplat cycle whose outputs are evaluated")

    def sources(self) -> tuple[Optional[StageTask], Optional[StageTask]]:
        """(mesh stage, renders stage) of the method."""
        if self.method == "surfacesplat":
            return self.clone(FineSDF), self.clone(TrainGaussians)
        if self.method == "sdf_only":
            sdf = self.clone(FineSDF, novel_views=False)
            return sdf, sdf
        if self.method == "gaussians_only":
            return self.clone(GaussianMesh), self.clone(TrainGaussians)
        if self.method == "gaussians":  # 3DGS renders only (initialisation ablation)
            return None, self.clone(TrainGaussians)
        if self.method == "coarse_sdf":
            from pipeline.tasks import ExtractMesh

            return self.clone(ExtractMesh), self.clone(CoarseSDF)
        if self.method == "visual_hull":
            return self.clone(VisualHull), None
        from pipeline.neusg import NeuSG

        task = self.clone(NeuSG)
        return task, task

    def validate(self) -> None:
        scene = self.upstream()["scene"]
        if self.sources()[1] is not None and scene.n_test() == 0:  # type: ignore[attr-defined]
            raise InputError(scene.scene if scene.is_builtin_scene else Path(scene.scene).resolve(),
                             f"no held-out view to evaluate the {self.method} renders on: hold views out with "
                             "scene.test_views, scene.n_train or scene.holdout_every (or use a format with a test "
                             "split)")

    def upstream(self) -> dict[str, StageTask]:
        up = super().upstream()
        mesh, renders = self.sources()
        if mesh is not None:
            up["mesh"] = mesh
        if renders is not None:
            up["renders"] = renders
        return up

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.evaluate.run import run_evaluate

        up = self.upstream()
        mesh = self.inp("mesh") / "mesh.ply" if "mesh" in up else None
        renders = self.inp("renders") / "renders" / "test" if "renders" in up else None
        reference = self.method == "visual_hull"  # a reference row: a scene without masks has no hull to score
        if reference and mesh is not None and not mesh.exists():
            mesh = None
        return run_evaluate(self.scene_dir, self.typed("evaluate"), out_dir, mesh=mesh, renders_dir=renders,
                            progress=progress, allow_empty=reference)

    def summary(self) -> dict[str, Any]:
        """Headline numbers of a completed evaluation (first F-score threshold)."""
        return summarize(json.loads((self.folder.root / "metrics.json").read_text()))


SUMMARY_KEYS = ["chamfer", "chamfer_observed", "f1", "precision", "recall", "normal_consistency", "psnr", "psnr_f",
                "ssim"]


def summarize(metrics: dict[str, Any]) -> dict[str, Any]:
    """Flatten metrics.json into the table columns ``SUMMARY_KEYS`` (None where not evaluated).

    F-score columns are at 1% of the ground-truth bbox diagonal when that threshold was evaluated, else the first.
    """
    mesh = metrics.get("mesh") or {}
    scores = mesh.get("fscore") or [{}]
    fscore = next((e for e in scores if e.get("relative") == 0.01), scores[0])
    images = (metrics.get("images") or {}).get("mean") or {}
    return {
        "chamfer": mesh.get("chamfer"),
        "chamfer_observed": mesh.get("chamfer_observed"),
        "f1": fscore.get("f1"),
        "precision": fscore.get("precision"),
        "recall": fscore.get("recall"),
        "normal_consistency": mesh.get("normal_consistency"),
        "psnr": images.get("psnr"),
        "psnr_f": images.get("psnr_f"),
        "ssim": images.get("ssim"),
    }


class _Published(StageTask):
    """A workflow whose final outputs are also copied to ``<workdir>/<scene>/result/``."""

    def published_files(self) -> dict[str, Path]:
        """destination name -> file or folder inside a completed upstream/own folder."""
        return {}

    def export_inputs(self) -> Optional["ExportInputs"]:
        """The final mesh / Gaussians / SDF (normalised frame) that ``result/`` and ``export`` map to the world
        (None: the workflow publishes only ``published_files()``)."""
        return None

    @property
    def result_dir(self) -> Path:
        return self.scene_root / "result"

    def complete(self) -> bool:
        if not super().complete():
            return False
        try:  # result/ may be being replaced by a concurrent run (under its lock)
            return (self.result_dir / "SOURCE").read_text().strip() == str(self.folder.root)
        except FileNotFoundError:
            return False

    def run(self) -> None:
        if not self.folder.is_complete():
            super().run()
        self.publish()

    def publish(self) -> None:
        """Copy ``published_files()`` to ``result/``: refused when a source is missing; built in ``result.partial/``
        and renamed into place under the scene's result lock, so concurrent runs never mix or see a partial result."""
        from stages.export.run import write_results

        files, inputs = self.published_files(), self.export_inputs()
        sources = list(files.values())
        if inputs is not None:
            sources += [inputs.mesh, *([inputs.gaussians] if inputs.gaussians else [])]
        missing = [str(src) for src in sources if not src.exists()]
        if missing:
            raise RuntimeError(f"{type(self).__name__}: not publishing {self.result_dir}, missing {', '.join(missing)}")
        with artifacts.file_lock(self.scene_root / ".locks" / "result"):
            if self.complete():  # an identical run published this folder while we waited
                return
            tmp = self.result_dir.with_name("result.partial")  # a killed run's leftover: ours while we hold the lock
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            for name, src in files.items():
                if src.is_dir():
                    shutil.copytree(src, tmp / name)
                else:
                    shutil.copy2(src, tmp / name)
            if inputs is not None:
                write_results(inputs, tmp)  # mesh.ply, gaussians.ply, transform.json in the world frame
            (tmp / "SOURCE").write_text(str(self.folder.root))
            artifacts.replace_folder(tmp, self.result_dir)


class SurfaceSplatCycle(_Published):
    """SurfaceSplat end to end: N cycles of coarse SDF -> mesh -> 3DGS -> novel views -> fine SDF, metrics, report."""

    cycles = luigi.OptionalIntParameter(default=None, description="number of cycles (default: cycle.cycles)")
    sections = ("cycle",)

    @property
    def n_cycles(self) -> int:
        return int(self.cycles if self.cycles is not None else self.typed("cycle").cycles)

    def validate(self) -> None:
        if self.n_cycles < 1:
            raise ConfigError(f"--cycles: must be >= 1, got {self.n_cycles}")

    def upstream(self) -> dict[str, StageTask]:
        up: dict[str, StageTask] = {"scene": self.clone(PrepareScene)}
        for k in range(1, self.n_cycles + 1):
            up[f"eval_{k}"] = self.clone(Evaluate, method="surfacesplat", cycle=k)
            up[f"fine_{k}"] = self.clone(FineSDF, cycle=k)
            up[f"gaussians_{k}"] = self.clone(TrainGaussians, cycle=k)
        up["coarse"] = self.clone(CoarseSDF)
        up["hull"] = self.clone(VisualHull)  # the classical floor, a row of the report
        up["eval_hull"] = self.clone(Evaluate, method="visual_hull")
        return up

    def section_values(self) -> dict[str, Any]:
        return {"cycles": self.n_cycles}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.report import ReportEntry, ResultFile, run_report

        entries = [
            ReportEntry(
                label=f"SurfaceSplat cycle {k}",
                metrics=self.inp(f"eval_{k}") / "metrics.json",
                mesh=self.inp(f"fine_{k}") / "mesh.ply",
                renders=self.inp(f"gaussians_{k}") / "renders" / "test",
                sdf=self.inp(f"fine_{k}") / "sdf.h5",
                logs={
                    "fine SDF": self.inp(f"fine_{k}") / "log.csv",
                    "3DGS": self.inp(f"gaussians_{k}") / "log.csv",
                },
            )
            for k in range(1, self.n_cycles + 1)
        ]
        entries[0].logs["coarse SDF"] = self.inp("coarse") / "log.csv"
        hull_mesh = self.inp("hull") / "mesh.ply"
        entries.insert(0, ReportEntry(label="Visual hull (mask carving)", metrics=self.inp("eval_hull") / "metrics.json",
                                      mesh=hull_mesh if hull_mesh.exists() else None))  # fmt: skip
        files = [  # what publish() puts beside report/ in result/
            ResultFile("../mesh.ply", "final mesh, world frame (MeshLab, Blender, CloudCompare)"),
            ResultFile("../gaussians.ply", "final Gaussians, world frame, standard 3DGS layout (splat viewers)"),
            ResultFile("../transform.json", "normalised -> world similarity and the world cameras"),
            ResultFile("../metrics.json", f"metrics of cycle {self.n_cycles}"),
            ResultFile("../renders/", f"held-out views rendered by the cycle-{self.n_cycles} Gaussians"),
        ]
        return run_report(self.scene_dir_path, entries, out_dir / "report", files=files, root=self.scene_root,
                          progress=progress)  # fmt: skip

    @property
    def scene_dir_path(self) -> Path:
        return self.inp("scene")

    def published_files(self) -> dict[str, Path]:
        last = self.n_cycles
        return {
            "renders": self.inp(f"gaussians_{last}") / "renders" / "test",
            "metrics.json": self.inp(f"eval_{last}") / "metrics.json",
            "report": self.folder.root / "report",
        }

    def export_inputs(self) -> "ExportInputs":
        from stages.export.run import ExportInputs

        fine = self.inp(f"fine_{self.n_cycles}")
        return ExportInputs(scene_dir=self.scene_dir_path, mesh=fine / "mesh.ply", sdf_h5=fine / "sdf.h5",
                            gaussians=self.inp(f"gaussians_{self.n_cycles}") / "gaussians.ply")


class SDFOnly(StageTask):
    """Baseline: coarse + fine SDF on the original views only (Voxurf-like), evaluated."""

    def upstream(self) -> dict[str, StageTask]:
        return {"eval": self.clone(Evaluate, method="sdf_only")}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        return self.upstream()["eval"].summary()


class GaussiansOnly(StageTask):
    """Baseline: 3DGS from COLMAP points only, mesh by TSDF fusion of rendered depth (GOF-like), evaluated."""

    def upstream(self) -> dict[str, StageTask]:
        return {"eval": self.variant(Evaluate, "sample_points.init=colmap", method="gaussians_only")}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        return self.upstream()["eval"].summary()


MESH_INIT = "sample_points.init=mesh+colmap"  # the paper's 3DGS start, named: a preset may start the cycle otherwise

# label, method, cycle, extra overrides
ABLATION_ROWS: list[tuple[str, str, int, str]] = [
    ("Visual hull (mask carving)", "visual_hull", 1, ""),
    ("SDF only (Voxurf-like)", "sdf_only", 1, ""),
    ("3DGS only (GOF-like, COLMAP init)", "gaussians_only", 1, "sample_points.init=colmap"),
    ("SurfaceSplat, 1 cycle", "surfacesplat", 1, ""),
    ("SurfaceSplat, 2 cycles", "surfacesplat", 2, ""),
    ("3DGS init: COLMAP only", "gaussians", 1, "sample_points.init=colmap"),
    ("3DGS init: random points in the bbox", "gaussians", 1, "sample_points.init=random"),
    ("3DGS init: mesh, no cleaning", "gaussians", 1, f"{MESH_INIT} mesh.clean=false"),
    ("3DGS init: mesh + cleaning", "gaussians", 1, MESH_INIT),
]


NO_NORMAL_LOSS = "coarse_sdf.normal_weight=0 fine_sdf.normal_weight=0"  # the mesh row that the normal row is compared to
NORMAL_ROW = "3DGS init: mesh + cleaning + normal loss"
SIMULATED_PRIORS = "scene.simulated_normals=true"  # the normal row on a scene with a GT mesh and no priors


class Ablation(StageTask):
    """SurfaceSplat 1 and 2 cycles, both baselines and the initialisation ablation in one table (md + csv)."""

    def rows(self) -> list[tuple[str, str, int, str]]:
        rows = list(ABLATION_ROWS)
        priors = self.normal_prior_overrides()
        if priors is not None:  # "mesh + cleaning" without the normal loss vs with it, on priors
            rows = [(label, m, c, f"{MESH_INIT} {NO_NORMAL_LOSS}") if label == "3DGS init: mesh + cleaning"
                    else (label, m, c, x) for label, m, c, x in rows]  # fmt: skip
            rows.append((NORMAL_ROW, "gaussians", 1, f"{MESH_INIT} {priors}".strip()))
        from pipeline.neusg import NEUSG_ROWS

        return rows + NEUSG_ROWS

    def normal_prior_overrides(self) -> Optional[str]:
        """Overrides of the normal-loss row: "" when the source has normal priors, simulated priors when it has a GT
        mesh instead (the demo does), None (no row) otherwise. Read from the source folder, not the prepared scene,
        so that the rows (and this task's inputs) are the same before and after PrepareScene has run."""
        from stages.scene.source import NORMAL_FOLDERS

        if self.is_builtin_scene:
            return SIMULATED_PRIORS
        root = Path(self.scene)
        if any((root / folder).is_dir() for folder in NORMAL_FOLDERS):
            return ""
        return SIMULATED_PRIORS if (root / "gt_mesh.ply").is_file() else None

    def upstream(self) -> dict[str, StageTask]:
        return {
            f"row{i}": self.variant(Evaluate, extra, method=method, cycle=cycle)
            for i, (_, method, cycle, extra) in enumerate(self.rows())
        }

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        keys = SUMMARY_KEYS
        up = self.upstream()
        table = [{"method": label, **up[f"row{i}"].summary()} for i, (label, *_) in enumerate(self.rows())]
        with open(out_dir / "ablation.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=["method", *keys])
            writer.writeheader()
            writer.writerows(table)
        (out_dir / "ablation.md").write_text(markdown_table(table, ["method", *keys]))
        (out_dir / "ablation.json").write_text(json.dumps(table, indent=1))
        return {"rows": len(table)}


def markdown_table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    def fmt(v: Any) -> str:
        if v is None:
            return "–"
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"
