"""The stage tasks of SurfaceSplat: each wires one ``stages`` function into the cached Luigi graph.

Cycle k of SurfaceSplat: mesh(k) -> SamplePoints(k) -> TrainGaussians(k) -> RenderNovelViews(k) -> FineSDF(k), where
mesh(1) is the cleaned coarse-SDF mesh and mesh(k+1) is FineSDF(k)'s mesh; FineSDF(k) starts from FineSDF(k-1)
(or CoarseSDF for k = 1). Stage imports are local to ``compute`` so that scheduling never imports torch-heavy code.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import luigi

from pipeline.base import StageTask
from stages.common import ProgressFn


class PrepareScene(StageTask):
    """Load, validate and normalise the source scene into the canonical prepared layout (scene.json, images/...)."""

    version = "1"

    @property
    def sections(self) -> tuple[str, ...]:  # type: ignore[override]
        return ("scene", "demo") if self.is_builtin_scene else ("scene",)

    def extra_signature(self) -> dict[str, Any]:
        from stages.scene.fingerprint import fingerprint_source

        cache = Path(self.workdir) / ".cache" / "source_digests.json"  # per-file digests: a rerun hashes nothing
        return {"source": fingerprint_source(self._source, self.typed("scene"), self.typed("demo"), cache)}

    @property
    def _source(self) -> str:
        return self.scene if self.is_builtin_scene else str(Path(self.scene).resolve())

    def validate(self) -> None:
        """Load, check and decode the source now (kept for ``compute``), unless the scene is prepared already."""
        if not self.folder.is_complete():
            self.loaded()

    def loaded(self) -> Any:
        """The source loaded and checked in memory (``stages.scene.prepare.LoadedScene``), once per process."""
        from stages.scene.prepare import load_scene

        if self.signature not in _LOADED:
            _LOADED[self.signature] = load_scene(self._source, self.typed("scene"), self.typed("demo"))
        return _LOADED[self.signature]

    def n_test(self) -> int:
        """Held-out views of the prepared scene (from its manifest when prepared, else from the loaded source)."""
        if self.folder.is_complete():
            return int(self.figures().get("n_test", 0))
        return len(self.loaded().test)

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.scene.prepare import write_prepared

        loaded = self.loaded()
        _LOADED.pop(self.signature, None)
        return write_prepared(loaded, self.typed("scene"), self._source, out_dir, progress)


_LOADED: dict[str, Any] = {}  # PrepareScene signature -> LoadedScene, from validate() at scheduling to compute()


class SceneStage(StageTask):
    """A stage that reads the prepared scene."""

    def upstream(self) -> dict[str, StageTask]:
        return {"scene": self.clone(PrepareScene)}

    @property
    def scene_dir(self) -> Path:
        return self.inp("scene")


class SparsePoints(SceneStage):
    """pycolmap SIFT + exhaustive matching + triangulation with the known cameras -> points3D.ply."""

    sections = ("sparse",)
    version = "2"  # 2: observations.npz

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.sparse import run_sparse_points

        return run_sparse_points(self.scene_dir, self.typed("sparse"), out_dir, progress)


class StereoPoints(SceneStage):
    """Plane-sweep stereo on the training views with the known cameras + consistency fusion -> points3D.ply."""

    sections = ("stereo",)
    version = "2"  # 2: best-sources NCC + semi-global aggregation
    gpu = True

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.stereo import run_stereo_points

        return run_stereo_points(self.scene_dir, self.typed("stereo"), out_dir, progress, device=self.device)


class VisualHull(SceneStage):
    """Space carving of the training masks -> sdf.h5 (signed distance to the hull), mesh.ply (cleaned)."""

    sections = ("visual_hull", "mesh")

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.visual_hull import run_visual_hull

        return run_visual_hull(self.scene_dir, self.typed("visual_hull"), self.typed("mesh"), out_dir, progress)


class CoarseSDF(SceneStage):
    """Coarse voxel SDF (Voxurf-style NeuS rendering) on the training views -> sdf.h5."""

    sections = ("coarse_sdf",)
    gpu = True

    def upstream(self) -> dict[str, StageTask]:
        up = super().upstream()
        coarse = self.cfg.get("coarse_sdf") or {}  # raw values: scheduling never imports the stage's modules
        if coarse.get("init", "auto") in ("auto", "visual_hull"):
            up["hull"] = self.clone(VisualHull)
        return {**up, **anchor_upstream(self, "coarse_sdf")}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.sdf.coarse import run_coarse_sdf

        hull = self.inp("hull") / "sdf.h5" if "hull" in self.upstream() else None
        return run_coarse_sdf(
            self.scene_dir, self.typed("coarse_sdf"), out_dir, progress, device=self.device,
            anchor_points=anchor_file(self), init_sdf=hull,
        )  # fmt: skip


def anchor_upstream(task: StageTask, section: str) -> dict[str, StageTask]:
    """``{"anchor": SparsePoints or StereoPoints}`` (the Geo-NeuS anchor's points and observations) when the point or
    free-space weight of the SDF section ``section`` is > 0, else ``{}``."""
    values = task.cfg.get(section) or {}  # raw values: scheduling never imports the stage's modules
    if float(values.get("point_weight", 0.0)) <= 0 and float(values.get("free_space_weight", 0.0)) <= 0:
        return {}
    stereo = values.get("anchor_points", "sparse") == "stereo"
    return {"anchor": task.clone(StereoPoints if stereo else SparsePoints)}


def anchor_file(task: StageTask) -> Optional[Path]:
    """The anchor's ``points3D.ply`` when ``task`` has an anchor upstream (:func:`anchor_upstream`), else None."""
    return task.inp("anchor") / "points3D.ply" if "anchor" in task.upstream() else None


class ExtractMesh(StageTask):
    """Marching cubes of the coarse SDF + cleaning (largest connected component) -> mesh.ply."""

    sections = ("mesh",)

    def upstream(self) -> dict[str, StageTask]:
        return {"sdf": self.clone(CoarseSDF)}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.sdf.mesh import run_extract_mesh

        return run_extract_mesh(self.inp("sdf") / "sdf.h5", self.typed("mesh"), out_dir, progress)


class CycleStage(SceneStage):
    """A stage of SurfaceSplat cycle ``cycle`` (1-based)."""

    cycle = luigi.IntParameter(default=1, description="SurfaceSplat cycle index, 1-based")

    def mesh_task(self) -> StageTask:
        """The mesh this cycle starts from: cleaned coarse mesh (cycle 1) or the previous cycle's fine mesh."""
        return self.clone(ExtractMesh) if self.cycle == 1 else self.clone(FineSDF, cycle=self.cycle - 1)


class SamplePoints(CycleStage):
    """Mesh depth samples in every training view (+ sparse background points) -> init_points.ply."""

    sections = ("sample_points",)

    def upstream(self) -> dict[str, StageTask]:
        up = super().upstream()
        init = str((self.cfg.get("sample_points") or {}).get("init", "mesh+colmap"))
        if "mesh" in init:
            up["mesh"] = self.mesh_task()
        if "colmap" in init:
            up["sparse"] = self.clone(SparsePoints)
        return up

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.gaussians.sample import run_sample_points

        up = self.upstream()
        mesh = self.inp("mesh") / "mesh.ply" if "mesh" in up else None
        sparse = self.inp("sparse") / "points3D.ply" if "sparse" in up else None
        return run_sample_points(mesh, self.scene_dir, sparse, self.typed("sample_points"), out_dir, progress)


class TrainGaussians(CycleStage):
    """3DGS optimisation from the sampled points -> gaussians.ply (standard layout), renders."""

    sections = ("gaussians",)
    gpu = True

    def upstream(self) -> dict[str, StageTask]:
        return {**super().upstream(), "points": self.clone(SamplePoints)}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.gaussians.train import run_train_gaussians

        points = self.inp("points") / "init_points.ply"
        return run_train_gaussians(
            self.scene_dir, points, self.typed("gaussians"), out_dir, progress, device=self.device
        )


class ExpandPoses(CycleStage):
    """New camera poses between the training cameras (spline), around them (perturbation) or at other elevations
    (parallax; even cycles the other way) -> cameras.json."""

    sections = ("expand_poses",)

    def extra_signature(self) -> dict[str, Any]:
        from stages.poses import cycle_variant

        return {"cycle_variant": cycle_variant(self.typed("expand_poses"), self.cycle)}  # spline: shared by all cycles

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.poses import run_expand_poses

        return run_expand_poses(self.scene_dir, self.typed("expand_poses"), out_dir, progress, cycle=self.cycle)


class RenderNovelViews(CycleStage):
    """3DGS renders at the expanded poses, written as a prepared scene of 'extra' views."""

    sections = ("novel_views",)
    gpu = True

    def upstream(self) -> dict[str, StageTask]:
        up = {**super().upstream(), "gaussians": self.clone(TrainGaussians), "poses": self.clone(ExpandPoses)}
        if float((self.cfg.get("novel_views") or {}).get("confidence_depth", 0.0)) > 0:
            up["mesh"] = self.mesh_task()  # the renders' depth is compared with the mesh the cycle started from
        return up

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.gaussians.novel import run_render_novel_views

        return run_render_novel_views(
            self.inp("gaussians") / "gaussians.ply",
            self.inp("poses") / "cameras.json",
            self.scene_dir,
            self.typed("novel_views"),
            out_dir,
            progress,
            device=self.device,
            mesh=self.inp("mesh") / "mesh.ply" if "mesh" in self.upstream() else None,
        )


class FineSDF(CycleStage):
    """Fine SDF from the coarse (or previous fine) SDF, on the original views plus the 3DGS novel views.

    With ``cycle.neusg_constraints`` the fine SDF is optimised jointly with the cycle's Gaussians under NeuSG's
    point / scale / alignment losses (the "stronger mutual constraints" of SurfaceSplat's future work).
    """

    gpu = True
    novel_views = luigi.BoolParameter(default=True, description="train on the 3DGS novel views too (off = SDF-only)")

    @property
    def joint(self) -> bool:
        return self.novel_views and bool((self.cfg.get("cycle") or {}).get("neusg_constraints", False))

    @property
    def sections(self) -> tuple[str, ...]:  # type: ignore[override]
        return ("fine_sdf", "mesh", "neusg") if self.joint else ("fine_sdf", "mesh")

    @property
    def code_skip(self) -> tuple[str, ...]:
        return () if self.joint else ("joint_sdf",)  # NeuSG / 3DGS edits re-run only the joint fine stages

    def upstream(self) -> dict[str, StageTask]:
        up = super().upstream()
        up["init"] = self.clone(CoarseSDF) if self.cycle == 1 else self.clone(FineSDF, cycle=self.cycle - 1)
        if self.novel_views:
            up["novel"] = self.clone(RenderNovelViews)
        if self.joint:
            up["gaussians"] = self.clone(TrainGaussians)
        return {**up, **anchor_upstream(self, "fine_sdf")}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        extra = [self.inp("novel")] if self.novel_views else []
        if self.joint:
            return joint_sdf(self, self.inp("init"), self.inp("gaussians"), out_dir, progress, extra)
        from stages.sdf.fine import run_fine_sdf

        return run_fine_sdf(
            self.scene_dir,
            self.inp("init") / "sdf.h5",
            self.typed("fine_sdf"),
            self.typed("mesh"),
            out_dir,
            extra_scene_dirs=extra,
            progress=progress,
            device=self.device,
            anchor_points=anchor_file(self),
        )


def joint_sdf(task: StageTask, init: Path, gaussians: Path, out_dir: Path, progress: ProgressFn,
              extra: list[Path]) -> Any:
    """NeuSG's joint SDF + Gaussians optimisation from an SDF folder and a 3DGS folder (NeuSG and FineSDF use it)."""
    from stages.neusg.run import run_joint_sdf

    return run_joint_sdf(
        task.inp("scene"),
        init / "sdf.h5",
        gaussians / "gaussians.ply",
        task.typed("neusg"),
        task.typed("fine_sdf"),
        task.typed("mesh"),
        out_dir,
        extra_scene_dirs=extra,
        progress=progress,
        device=task.device,
        anchor_points=anchor_file(task),
    )


class GaussianMesh(CycleStage):
    """TSDF fusion of 3DGS-rendered depth (open3d) -> mesh.ply: the GOF-like mesh of the 3DGS-only baseline."""

    sections = ("tsdf", "mesh")
    gpu = True

    def upstream(self) -> dict[str, StageTask]:
        return {**super().upstream(), "gaussians": self.clone(TrainGaussians)}

    def compute(self, out_dir: Path, progress: ProgressFn) -> Any:
        from stages.tsdf import run_tsdf_mesh

        return run_tsdf_mesh(
            self.inp("gaussians") / "gaussians.ply",
            self.scene_dir,
            self.typed("tsdf"),
            self.typed("mesh"),
            out_dir,
            progress,
            device=self.device,
        )
