"""NeuSG joint run on a tiny analytic sphere scene: the guidance terms go down, every artifact is written, the log
holds each loss term, and an interrupted run resumes to the same result."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from stages.gaussians.model import GaussianModel
from stages.gaussians.ply import read_ply, write_ply
from stages.neusg.config import NeuSGConfig
from stages.neusg.run import LOG_FIELDS, phase_schedule, run_joint_sdf
from stages.sdf.config import FineSDFConfig, MeshConfig
from stages.sdf.grid import GridGeometry, sphere_sdf
from stages.sdf.io import SDFVolume, read_sdf_h5, write_sdf_h5
from stages.sdf.synthetic import write_sphere_scene

CENTRE = np.array([0.05, -0.03, 0.02])  # write_sphere_scene's default sphere
RADIUS = 0.5


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("neusg")
    scene = write_sphere_scene(root / "scene", n_train=4, n_test=1, resolution=20)
    # initial SDF: a too-small sphere on a coarse grid (what a coarse stage might give)
    geom = GridGeometry.from_bbox(np.stack([CENTRE - 0.7, CENTRE + 0.7]), 20)
    sdf = sphere_sdf(geom, CENTRE, 0.42).numpy()
    write_sdf_h5(root / "sdf.h5", SDFVolume(geom, sdf), "coarse", {})
    # Gaussians near the true surface, random rotations, isotropic-ish scales
    g = torch.Generator().manual_seed(0)
    dirs = torch.nn.functional.normalize(torch.randn(200, 3, generator=g), dim=-1)
    pts = CENTRE + (dirs * (RADIUS + 0.02 * torch.randn(200, 1, generator=g))).numpy()
    model = GaussianModel.from_points(pts, np.full((200, 3), 0.6), sh_degree=1, init_opacity=0.6)
    model.params["quats"].data = torch.randn(200, 4, generator=g)
    model.params["log_scales"].data = np.log(0.04) + 0.3 * torch.randn(200, 3, generator=g)
    write_ply(root / "gaussians.ply", model)
    return {"scene": scene, "sdf": root / "sdf.h5", "gaussians": root / "gaussians.ply"}


SDF_CFG = FineSDFConfig(
    iterations=20, batch_rays=256, resolution_start=20, resolution=24, upsample_at_frac=(0.5,), log_every=5,
    checkpoint_every=5, net_width=16, net_depth=1, feature_channels=4, position_freqs=2, viewdir_freqs=2,
    inv_s_start=20.0, inv_s_end=60.0, lr_sdf=1e-2,  # (the blend second moment: 2x per-entry Adam's 5e-3)
)  # fmt: skip
CFG = NeuSGConfig(gaussian_phase_every_frac=0.5, gaussian_phase_steps_frac=0.3, gaussian_rotation_lr=0.02,
                  gaussian_scaling_lr=0.02, gaussian_backend="torch")  # fmt: skip
MESH = MeshConfig(resolution=32)


def run(inputs, out: Path, **kw):
    out.mkdir(exist_ok=True)
    return run_joint_sdf(inputs["scene"], inputs["sdf"], inputs["gaussians"], CFG, SDF_CFG, MESH, out, **kw)


def read_log(path: Path) -> list[dict[str, str]]:
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))


def test_phase_schedule_scales_the_paper_pattern():
    paper = NeuSGConfig()
    assert phase_schedule(paper, 500_000) == ([100_000, 200_000, 300_000, 400_000, 500_000], 30_000)
    assert phase_schedule(paper, 20_000) == ([4000, 8000, 12000, 16000, 20000], 1200)
    assert phase_schedule(replace(paper, gaussian_phase_steps_frac=0.0), 20_000) == ([], 0)
    assert phase_schedule(paper, 300) == ([60, 120, 180, 240, 300], 18)
    assert phase_schedule(paper, 10) == ([2, 4, 6, 8, 10], 1)  # 0.6 Gaussian steps a phase round up to one
    assert phase_schedule(replace(paper, gaussian_phase_every_frac=0.3), 25) == ([8, 16, 24], 2)  # 7.5, 1.5: up


@pytest.fixture(scope="module")
def finished(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    return out, run(inputs, out)


def test_joint_run_writes_everything_and_reduces_guidance(inputs, finished):
    out, res = finished
    names = ("sdf.h5", "color.pt", "gaussians.ply", "log.csv", "mesh_raw.ply", "mesh.ply", "renders/test/test004.png")
    for name in names:
        assert (out / name).exists(), name
    assert not (out / "checkpoint.pt").exists() and not (out / "neusg_checkpoint.pt").exists()
    assert res.iterations == 20 and res.gaussian_phases == 2 and res.gaussian_steps == 12
    assert res.grid_shape == list(read_sdf_h5(out / "sdf.h5").geom.shape)
    rows = read_log(out / "log.csv")
    assert list(rows[0]) == LOG_FIELDS
    sdf_rows = [r for r in rows if r["phase"] == "sdf"]
    gs_rows = [r for r in rows if r["phase"] == "gaussian"]
    assert [int(r["iteration"]) for r in sdf_rows] == [5, 10, 15, 20]
    assert [int(r["gaussian_step"]) for r in gs_rows] == [5, 6, 11, 12]
    for r in sdf_rows + gs_rows:
        assert all(np.isfinite(float(r[k])) for k in ("loss", "pt", "scale", "align"))
    # L_pt: the surface moves from r = 0.42 towards the Gaussian centres (and the centres towards it)
    assert res.l_pt < 0.8 * float(sdf_rows[0]["pt"])
    # L_align and L_scale: the Gaussian phases rotate and flatten the Gaussians
    assert res.l_align < float(gs_rows[0]["align"]) - 0.05
    assert res.l_scale < float(gs_rows[0]["scale"])
    g = read_ply(out / "gaussians.ply")
    assert len(g) == res.n_gaussians == 200
    radius = np.linalg.norm(trimesh.load(out / "mesh.ply").vertices - CENTRE, axis=1)
    assert abs(np.median(radius) - RADIUS) < abs(0.42 - RADIUS)


def test_joint_run_resumes(inputs, finished, tmp_path):
    full, res = finished
    out = tmp_path / "resumed"

    def interrupt(fraction: float, message: str) -> None:
        if fraction >= 0.9:  # after the last SDF step: checkpoints at 15 hold the SDF and the Gaussians after phase 1
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(inputs, out, progress=interrupt)
    assert (out / "checkpoint.pt").exists() and (out / "neusg_checkpoint.pt").exists()
    again = run(inputs, out)
    assert again.gaussian_phases == 2 and again.gaussian_steps == 12 and again.iterations == 20
    assert [r["iteration"] for r in read_log(out / "log.csv")] == [r["iteration"] for r in read_log(full / "log.csv")]
    a, b = read_sdf_h5(full / "sdf.h5").sdf, read_sdf_h5(out / "sdf.h5").sdf
    assert np.abs(a - b).max() < 1e-4
    assert again.l_pt == pytest.approx(res.l_pt, rel=1e-3, abs=1e-6)


def test_corrupt_checkpoint_restarts_both_sides_from_scratch(inputs, finished, tmp_path, caplog):
    full, res = finished
    out = tmp_path / "corrupt"

    def interrupt(fraction: float, message: str) -> None:
        if fraction >= 0.5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(inputs, out, progress=interrupt)
    assert (out / "checkpoint.pt").exists()
    (out / "neusg_checkpoint.pt").write_bytes(b"")  # the SDF side's checkpoint alone would resume inconsistently
    again = run(inputs, out)
    assert f"{out / 'neusg_checkpoint.pt'}: corrupt checkpoint" in caplog.text
    assert "resumed" not in caplog.text
    assert again.gaussian_phases == res.gaussian_phases and again.iterations == res.iterations
    assert np.abs(read_sdf_h5(full / "sdf.h5").sdf - read_sdf_h5(out / "sdf.h5").sdf).max() < 1e-4


def test_joint_run_with_extra_views(inputs, tmp_path):
    """SurfaceSplat + NeuSG constraints: the SDF also trains on a cycle's extra (novel) views."""
    extra = write_sphere_scene(tmp_path / "novel", n_train=3, n_test=0, resolution=20, split="extra", seed=3)
    out = tmp_path / "out"
    out.mkdir()
    sdf_cfg = replace(SDF_CFG, iterations=10, upsample_at_frac=(), render_test=False)
    cfg = replace(CFG, gaussian_phase_every_frac=1.0, gaussian_phase_steps_frac=0.2)  # one phase of 2 steps, at the end
    res = run_joint_sdf(inputs["scene"], inputs["sdf"], inputs["gaussians"], cfg, sdf_cfg, MESH, out,
                        extra_scene_dirs=[extra])  # fmt: skip
    assert res.n_train_views == 4 and res.n_extra_views == 3 and res.gaussian_phases == 1
    assert (out / "mesh.ply").exists() and (out / "gaussians.ply").exists()
