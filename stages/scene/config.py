"""Configuration of PrepareScene (``scene:``) and of the built-in demo generator (``demo:``)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

SceneFormat = Literal["auto", "dtu", "mobilebrick", "blender", "ingp", "llff", "colmap"]
Background = Literal["white", "black", "none"]
DEMO_VERSION = 1  # version of the demo generator (stages/scene/demo.py): bump when the generated scene changes (part of the source fingerprint; kept here so that hashing it does not import the generator's open3d / trimesh)


@dataclass
class SceneConfig:
    """How a source scene is loaded, split, downscaled and normalised (section ``scene:``)."""

    format: SceneFormat = "auto"  # source layout; auto detects it from the folder's files
    train_views: Optional[tuple[int, ...]] = None  # view indices for training (e.g. DTU 3-view (25, 22, 28)); None = by n_train / all
    n_train: Optional[int] = None  # number of training views chosen evenly when train_views is None; None = all non-test views
    test_views: Optional[tuple[int, ...]] = None  # held-out view indices ([] = none); None = test split / views not trained on / holdout_every
    holdout_every: int = 8  # no test split, no train_views / n_train: hold out views 0, k, 2k... (LLFF, 3DGS); 0 = none
    n_test: Optional[int] = None  # cap on the number of held-out views (evenly spaced); None = all
    downscale: int = 1  # integer image downscale factor (K is scaled with it)
    background: Background = "white"  # composite images over this colour where a mask / alpha exists; none keeps them
    bbox_padding: float = 0.05  # relative padding of the object bounding box (per axis, of its extent)
    simulated_normals: bool = False  # write simulated monocular normal priors from the GT mesh (a stand-in for an estimator)
    simulated_normals_noise_deg: float = 5.0  # RMS angle of their per-pixel noise
    simulated_normals_bias_deg: float = 10.0  # angle of their smooth bias (a rotation field, at most this)
    simulated_normals_bias_cells: int = 4  # cells per image side of the coarse grid the bias is interpolated from
    simulated_normals_seed: int = 0  # seed of the noise and the bias (with the view's index)


@dataclass
class DemoSceneConfig:
    """The built-in synthetic ``demo`` scene: a textured mug rendered from two rings of cameras (section ``demo:``)."""

    resolution: int = 128  # image width = height in pixels
    n_train: int = 10  # training views on a ring around the object
    n_test: int = 20  # held-out views on a second ring, offset in azimuth and elevation
    focal: float = 1.4  # focal length relative to the image width
    radius: float = 2.5  # camera distance from the object centre
    elevation: float = 25.0  # mean camera elevation in degrees (training ring; the test ring sits 10 degrees higher)
    seed: int = 0  # texture palette / camera jitter seed (the scene is deterministic for a given seed)
