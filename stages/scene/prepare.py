"""PrepareScene: a source folder (or the built-in demo) -> a validated prepared scene folder (``stages.scene.model``).

Steps: load + validate the source, select train / test views, decode every selected view into memory (undistort,
downscale, composite on the background), normalise coordinates so the object is inside the unit sphere, then write
``images/``, ``masks/``, ``normals/``, ``depths/`` (copied as they are), ``gt_mesh.ply`` and ``scene.json``. Images
keep their encoding: a JPEG stays JPEG (its bytes copied when nothing changes its pixels, else re-encoded at
``JPEG_QUALITY``), anything else becomes PNG; masks are PNG. Every input error is raised before the first file is
written.
"""
from __future__ import annotations

import shutil
import time
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from stages import logger
from stages.common import InputError, ProgressFn, WriteError, no_progress, track, write_image
from stages.scene.config import DemoSceneConfig, SceneConfig
from stages.scene.demo import make_demo_scene
from stages.scene.fingerprint import DEMO
from stages.scene.loaders import load_source
from stages.scene.model import Scene, View
from stages.scene.normalize import (
    bounds_from_cameras, bounds_from_points, c2w_to_normalised, pad_bounds, sphere_from_bounds, transform_bounds,
    transform_points, visual_hull_bounds,
)
from stages.scene.simulated_normals import write_simulated_normals
from stages.scene.source import SourceScene, SourceView, read_mask, read_normal, read_rgba

UNIT_BOX = np.array([[-1.0] * 3, [1.0] * 3])
MIN_TRAIN = 2  # training views a reconstruction needs
MAX_NAMES_LOGGED = 8  # held-out view names the log line lists
JPEG_SUFFIXES = (".jpg", ".jpeg")  # source images that stay JPEG (every other image becomes a lossless PNG)
JPEG_QUALITY = 95  # when a JPEG has to be re-encoded (downscaled, undistorted, composited)


@dataclass
class PrepareResult:
    """Key figures of a prepared scene (manifest)."""

    name: str  # scene name
    format: str  # source format
    n_train: int  # training views
    n_test: int  # held-out views
    width: int  # image width of the first training view (after downscaling)
    height: int  # image height of the first training view
    train_names: list[str]  # names of the training views, in selection order
    has_masks: bool  # every selected view has a mask
    has_normals: bool  # every selected view has a normal prior
    has_gt_mesh: bool  # a ground-truth mesh was written
    normalisation: str  # how the unit sphere was found: format / visual_hull / format_bounds / sparse_points / cameras
    held_out: str  # why the held-out views are held out, e.g. "every 8th view (scene.holdout_every=8): no test split"
    scale: float  # world length of one normalised unit
    bbox: list[list[float]]  # [2, 3] object bounds in normalised coordinates
    seconds: float  # wall time


@dataclass
class DecodedView:
    """A selected view decoded, undistorted and downscaled, ready to be written."""

    source: SourceView
    K: np.ndarray  # [3, 3] intrinsics of the downscaled image
    rgb: np.ndarray  # [h, w, 3] uint8, composited on the background where a mask exists
    mask: Optional[np.ndarray]  # [h, w] uint8 coverage (255 = object)
    normal: Optional[np.ndarray]  # [h, w, 3] float32 unit normals, camera frame
    suffix: str  # prepared image file suffix: .jpg for a JPEG source, else .png
    original: Optional[Path]  # the source file when ``rgb`` is its pixels unchanged (a JPEG: copied byte for byte)


# -- view selection -----------------------------------------------------------------------------------------------
def evenly(candidates: Sequence[int], k: int, key: str, where: str) -> list[int]:
    """``k`` of ``candidates`` evenly spaced (first and last included)."""
    if k > len(candidates):
        raise InputError(where, f"scene.{key}={k} but only {len(candidates)} views are available")
    if k <= 0:
        return []
    return [candidates[i] for i in np.round(np.linspace(0, len(candidates) - 1, k)).astype(int)]


def checked_indices(indices: Sequence[int], n: int, key: str, where: str) -> list[int]:
    """Indices in range, duplicates dropped, order kept."""
    out: list[int] = []
    for i in indices:
        if not 0 <= int(i) < n:
            raise InputError(where, f"scene.{key}: view index {i} out of range (the scene has {n} views, 0..{n - 1})")
        if int(i) not in out:
            out.append(int(i))
    return out


def ordinal(k: int) -> str:
    """``1st``, ``2nd``, ``3rd``, ``8th``, ``11th``, ``22nd``, ..."""
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def every_kth(src: SourceScene, cfg: SceneConfig) -> Optional[list[int]]:
    """Views 0, k, 2k, ... (k = ``holdout_every``) when they are the held-out views: nothing else names or leaves any
    out (no ``test_views``, no test split, neither ``train_views`` nor ``n_train``), k > 0, and at least
    ``MIN_TRAIN`` views stay for training; else None."""
    if cfg.test_views is not None or src.has_split or cfg.train_views is not None or cfg.n_train is not None:
        return None
    held = list(range(0, len(src.views), cfg.holdout_every)) if cfg.holdout_every > 0 else []
    return held if held and len(src.views) - len(held) >= MIN_TRAIN else None


def holdout_rule(src: SourceScene, cfg: SceneConfig) -> str:
    """Why the held-out views are the ones ``select_views`` holds out (logged, and ``held_out`` in scene.json)."""
    if cfg.test_views is not None:
        return "the views of scene.test_views" if cfg.test_views else "none (scene.test_views: [])"
    if src.has_split:
        return "the format's test split"
    if cfg.train_views is not None or cfg.n_train is not None:
        return "the views not chosen for training (scene.train_views / scene.n_train)"
    k = cfg.holdout_every
    if k == 0:
        return "none (scene.holdout_every=0)"
    if every_kth(src, cfg) is None:
        return (f"none: every {ordinal(k)} view (scene.holdout_every={k}) would leave fewer than {MIN_TRAIN} of "
                f"{len(src.views)} views for training")
    return f"every {ordinal(k)} view (scene.holdout_every={k}): no test split"


def select_views(src: SourceScene, cfg: SceneConfig) -> tuple[list[int], list[int]]:
    """Indices of the training and held-out views (train in the order given).

    Training: ``train_views``, else ``n_train`` evenly spaced among the format's training split (or among the views
    not held out), else all of those. Held out: ``test_views`` (``[]``: none), else the format's test split, else
    every view not used for training; when that would be none (no split, no ``train_views`` / ``n_train``), views
    0, k, 2k, ... for k = ``holdout_every`` (the LLFF / 3DGS convention; 0, or fewer than ``MIN_TRAIN`` views left
    to train on: none, ``every_kth``). Capped at ``n_test`` evenly spaced views. A held-out view is never a training
    view.
    """
    n, where = len(src.views), src.root
    test = None if cfg.test_views is None else checked_indices(cfg.test_views, n, "test_views", where)
    held = every_kth(src, cfg)
    test = held if held is not None else test
    if cfg.train_views is not None:
        train = checked_indices(cfg.train_views, n, "train_views", where)
    else:
        if src.has_split:
            candidates = [i for i, v in enumerate(src.views) if v.split == "train"]
        else:
            candidates = [i for i in range(n) if test is None or i not in test]
        train = candidates if cfg.n_train is None else evenly(candidates, cfg.n_train, "n_train", where)
    if not train:
        raise InputError(where, "empty training view selection (check scene.train_views / scene.n_train)")
    if len(train) < MIN_TRAIN:
        raise InputError(where, f"{len(train)} training view selected; at least {MIN_TRAIN} are needed "
                                "(check scene.train_views / scene.n_train)")
    if test is None:
        pool = [i for i, v in enumerate(src.views) if v.split == "test"] if src.has_split else range(n)
        test = [i for i in pool if i not in train]
    elif set(test) & set(train):
        raise InputError(where, f"views {sorted(set(test) & set(train))} are in both scene.train_views and scene.test_views")
    if cfg.n_test is not None:
        test = evenly(test, min(cfg.n_test, len(test)), "n_test", where)
    return train, test


# -- decoding -----------------------------------------------------------------------------------------------------
def ref_name(ref, src: SourceScene, view: SourceView, kind: str) -> str:
    """What an error message calls an image / mask: its path, or ``<generator>/<view>.<kind>`` for arrays."""
    return str(ref) if isinstance(ref, Path) else f"{src.root}/{view.name}.{kind}"


def undistort_maps(view: SourceView) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV remap tables that undistort a view onto its own pinhole K (same size)."""
    K_cv = view.K.copy()
    K_cv[:2, 2] -= 0.5  # OpenCV puts pixel centres on integers
    return cv2.initUndistortRectifyMap(K_cv, view.dist, None, K_cv, (view.width, view.height), cv2.CV_32FC1)


def downscale(img: np.ndarray, factor: int) -> np.ndarray:
    """Area-average by an integer factor (right / bottom remainder cropped, so K scales exactly by 1 / factor)."""
    if factor == 1:
        return img
    h, w = img.shape[0] // factor, img.shape[1] // factor
    return cv2.resize(img[: h * factor, : w * factor], (w, h), interpolation=cv2.INTER_AREA)


def decode_view(src: SourceScene, view: SourceView, cfg: SceneConfig) -> DecodedView:
    """Read, check, undistort, downscale and composite one view."""
    size = (view.height, view.width)
    rgb, alpha = read_rgba(view.image)
    if rgb.shape[:2] != size:
        raise InputError(
            ref_name(view.image, src, view, "png"),
            f"image is {rgb.shape[1]}x{rgb.shape[0]} but its camera is {view.width}x{view.height}",
        )
    mask = read_mask(view.mask) if view.mask is not None else alpha
    if mask is not None and mask.shape[:2] != size:
        raise InputError(
            ref_name(view.mask, src, view, "mask.png"),
            f"mask is {mask.shape[1]}x{mask.shape[0]} but the image is {view.width}x{view.height}",
        )
    normal = read_normal(view.normal) if view.normal is not None else None
    if normal is not None and normal.shape[:2] != size:
        raise InputError(
            view.normal, f"normal map is {normal.shape[1]}x{normal.shape[0]} but the image is {view.width}x{view.height}"
        )
    if view.dist is not None:
        mx, my = undistort_maps(view)
        rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if mask is not None:
            mask = cv2.remap(mask, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if normal is not None:
            normal = cv2.remap(normal, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if mask is not None and cfg.background != "none":  # composite at full resolution, then average
        a = mask.astype(np.float32) / 255.0
        bg = np.full_like(rgb, 255 if cfg.background == "white" else 0)
        rgb = cv2.blendLinear(rgb, bg, a, 1.0 - a)
    f = cfg.downscale
    rgb = downscale(rgb, f)
    if mask is not None:
        mask = downscale(mask, f)
    if normal is not None:
        normal = downscale(normal, f)
        normal = (normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-8)).astype(np.float32)
    K = view.K.copy()
    K[:2] /= f
    jpeg = isinstance(view.image, Path) and view.image.suffix.lower() in JPEG_SUFFIXES
    converted = view.dist is not None or f > 1 or (mask is not None and cfg.background != "none")
    original = view.image if jpeg and not converted else None  # (EXIF-rotated files are rejected when read)
    return DecodedView(source=view, K=K, rgb=rgb, mask=mask, normal=normal, suffix=".jpg" if jpeg else ".png",
                       original=original)


# -- normalisation ------------------------------------------------------------------------------------------------
def normalisation(src: SourceScene, train: list[DecodedView], padding: float) -> tuple[np.ndarray, np.ndarray, str]:
    """(to_world [4, 4], bbox [2, 3] in normalised coordinates, method).

    The unit sphere comes from the format when it defines one (DTU scale_mat, demo), else from the visual hull of the
    training masks, the format's bounds, the sparse points or the camera rig, in that order. The bbox is the padded
    visual hull where masks exist, else the padded bounds the sphere was built from (the unit box for format spheres).
    """
    Ks = [d.K for d in train]
    sizes = [(d.rgb.shape[1], d.rgb.shape[0]) for d in train]
    masks = [d.mask > 127 for d in train] if all(d.mask is not None for d in train) else None

    def hull(c2ws: list[np.ndarray], region: np.ndarray) -> Optional[np.ndarray]:
        bounds = visual_hull_bounds(masks, Ks, c2ws, region) if masks is not None else None
        if masks is not None and bounds is None:
            logger.warning("%s: the visual hull of the training masks is empty; masks ignored for the bounds", src.root)
        return bounds

    if src.to_world is not None:  # the format defines the sphere: carve in normalised coordinates
        T = src.to_world
        inner = hull([c2w_to_normalised(d.source.c2w, T) for d in train], UNIT_BOX)
        bbox = UNIT_BOX if inner is None else pad_bounds(inner, padding)
        return T, bbox, "format"
    c2ws = [d.source.c2w for d in train]
    cam_bounds = bounds_from_cameras(Ks, c2ws, sizes)
    center, half = cam_bounds.mean(0), cam_bounds[1] - cam_bounds.mean(0)
    candidates = (
        ("visual_hull", hull(c2ws, np.stack([center - 2.0 * half, center + 2.0 * half]))),
        ("format_bounds", src.bounds),
        ("sparse_points", None if src.points is None else bounds_from_points(src.points, Ks, c2ws, sizes)),
        ("cameras", cam_bounds),
    )
    method, bounds = next((m, b) for m, b in candidates if b is not None)
    T = sphere_from_bounds(bounds, padding)
    bbox = pad_bounds(transform_bounds(np.linalg.inv(T), bounds), padding)
    return T, bbox, method


# -- writing ------------------------------------------------------------------------------------------------------
def copy_file(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` unchanged; a failure raises :class:`WriteError` naming ``dst``."""
    try:
        shutil.copyfile(src, dst)
    except OSError as e:
        raise WriteError(dst, f"could not be written ({e.strerror or type(e).__name__})") from e


def write_view(d: DecodedView, split: str, T: np.ndarray, out_dir: Path) -> View:
    """Write one decoded view into the canonical layout and return its ``View``."""
    name = d.source.name
    image = out_dir / "images" / f"{name}{d.suffix}"
    if d.original is not None:  # a JPEG needing no change keeps its bytes: no second lossy encoding
        copy_file(d.original, image)
    else:
        quality = (cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY) if d.suffix == ".jpg" else ()
        write_image(image, cv2.cvtColor(d.rgb, cv2.COLOR_RGB2BGR), quality)
    mask = normal = depth = None
    if d.source.depth is not None:
        depth = out_dir / "depths" / f"{name}{d.source.depth.suffix}"
        copy_file(d.source.depth, depth)
    if d.mask is not None:
        mask = out_dir / "masks" / f"{name}.png"
        write_image(mask, d.mask)
    if d.normal is not None:
        normal = out_dir / "normals" / f"{name}.npy"
        np.save(normal, d.normal)
    return View(
        name=name, K=d.K, c2w=c2w_to_normalised(d.source.c2w, T), width=d.rgb.shape[1], height=d.rgb.shape[0],
        image=image, mask=mask, normal=normal, split=split, depth=depth,  # type: ignore[arg-type]
    )


@dataclass
class LoadedScene:
    """A source loaded, checked, selected and decoded in memory: everything before the first file is written."""

    src: SourceScene  # the parsed source
    train: list[DecodedView]  # decoded training views, in selection order
    test: list[DecodedView]  # decoded held-out views
    to_world: np.ndarray  # [4, 4] normalised -> source world similarity
    bbox: np.ndarray  # [2, 3] object bounds in normalised coordinates
    normalisation: str  # how the unit sphere was found (see ``normalisation``)
    held_out: str  # why the held-out views are held out (``holdout_rule``)
    seconds: float  # wall time of loading


def load_scene(
    source: str | Path, cfg: SceneConfig, demo_cfg: DemoSceneConfig, progress: ProgressFn = no_progress
) -> LoadedScene:
    """Load, validate, select, decode and normalise a source (``"demo"`` or a folder); writes nothing.

    Raises:
        InputError: bad source (missing / corrupt files, bad cameras, bad selection, non-finite bounds).
    """
    t0 = time.time()
    if cfg.downscale < 1:
        raise InputError(source, f"scene.downscale must be a positive integer, got {cfg.downscale}")
    progress(0.0, "loading source")
    if str(source) == DEMO:
        if cfg.format != "auto":
            raise InputError(DEMO, f"scene.format={cfg.format} but the built-in demo scene is generated: use auto")
        src = make_demo_scene(demo_cfg)
    else:
        src = load_source(Path(source), cfg.format)
    if cfg.simulated_normals and src.gt_mesh is None:
        raise InputError(source, "scene.simulated_normals needs a ground-truth mesh (gt_mesh.ply), the scene has none")
    train_idx, test_idx = select_views(src, cfg)
    chosen = train_idx + test_idx
    views = track(chosen, total=len(chosen), desc="decode views", progress=lambda f, m: progress(0.8 * f, m))
    with closing(views):  # a bad view clears the progress bar before its error is printed
        decoded = [decode_view(src, src.views[i], cfg) for i in views]
    train, test = decoded[: len(train_idx)], decoded[len(train_idx):]
    T, bbox, method = normalisation(src, train, cfg.bbox_padding)
    if not (np.isfinite(T).all() and np.isfinite(bbox).all() and np.all(bbox[1] > bbox[0])):
        raise InputError(src.root, f"non-finite or empty object bounds ({method}): check the cameras and bounds")
    return LoadedScene(src=src, train=train, test=test, to_world=T, bbox=bbox, normalisation=method,
                       held_out=holdout_rule(src, cfg), seconds=time.time() - t0)


def write_prepared(loaded: LoadedScene, cfg: SceneConfig, source: str | Path, out_dir: Path,
                   progress: ProgressFn = no_progress) -> PrepareResult:
    """Write a loaded scene into ``out_dir`` in the canonical layout (``scene.json``, ``images/``, ...)."""
    t0 = time.time()
    out_dir = Path(out_dir)
    src, T, bbox, method = loaded.src, loaded.to_world, loaded.bbox, loaded.normalisation
    decoded = loaded.train + loaded.test
    splits = ["train"] * len(loaded.train) + ["test"] * len(loaded.test)
    progress(0.85, "writing scene")
    for sub, needed in (("images", True), ("masks", any(d.mask is not None for d in decoded)),
                        ("normals", any(d.normal is not None for d in decoded)),
                        ("depths", any(d.source.depth is not None for d in decoded))):
        if needed:
            (out_dir / sub).mkdir(parents=True, exist_ok=True)
    views = [write_view(d, split, T, out_dir) for d, split in zip(decoded, splits)]
    gt_mesh = None
    if src.gt_mesh is not None:
        mesh = src.gt_mesh.copy()
        mesh.vertices = transform_points(np.linalg.inv(T), np.asarray(mesh.vertices))
        gt_mesh = out_dir / "gt_mesh.ply"
        mesh.export(gt_mesh)
        if cfg.simulated_normals:
            write_simulated_normals(mesh, views, cfg, out_dir)
    scene = Scene(
        name=src.name, root=out_dir, views=views, bbox=bbox, to_world=T,
        background=None if cfg.background == "none" or not any(d.mask is not None for d in decoded) else cfg.background,
        gt_mesh=gt_mesh, source=str(source), format=src.format, held_out=loaded.held_out,
    )
    scene.save()
    progress(1.0, "scene prepared")
    first = views[0]
    n_train = len(loaded.train)
    result = PrepareResult(
        name=src.name, format=src.format, n_train=n_train, n_test=len(loaded.test), width=first.width,
        height=first.height, train_names=[v.name for v in views[:n_train]],
        has_masks=all(d.mask is not None for d in decoded), has_normals=all(v.normal is not None for v in views),
        has_gt_mesh=gt_mesh is not None, normalisation=method, held_out=loaded.held_out, scale=scene.scale,
        bbox=bbox.tolist(),
        seconds=round(loaded.seconds + time.time() - t0, 3),
    )
    logger.info("prepared %s (%s): %d train / %d test views, %dx%d, %s normalisation, %.1f s", result.name,
                result.format, result.n_train, result.n_test, result.width, result.height, method, result.seconds)
    names = [d.source.name for d in loaded.test]
    shown = ", ".join(names[:MAX_NAMES_LOGGED]) + (", ..." if len(names) > MAX_NAMES_LOGGED else "")
    logger.info("%s: %d of %d views held out%s: %s", result.name, len(names), len(src.views),
                f" ({shown})" if names else "", loaded.held_out)
    return result


def run_prepare_scene(
    source: str | Path,
    cfg: SceneConfig,
    demo_cfg: DemoSceneConfig,
    out_dir: Path,
    progress: ProgressFn = no_progress,
) -> PrepareResult:
    """Turn a source folder (or ``"demo"``) into a prepared scene in ``out_dir``.

    Args:
        source: ``"demo"`` for the built-in generator, else a folder in one of the formats of ``stages.scene.loaders``.
        cfg: loading / selection / normalisation settings (``scene:``).
        demo_cfg: generator settings (``demo:``), used only for ``"demo"``.
        out_dir: existing empty folder that receives ``scene.json``, ``images/``, ``masks/``, ``normals/``,
            ``gt_mesh.ply``.
        progress: progress callback.

    Returns:
        Key figures of the prepared scene.

    Raises:
        InputError: bad source (missing / corrupt files, bad cameras, bad selection); nothing is written then.
    """
    return write_prepared(load_scene(source, cfg, demo_cfg, progress), cfg, source, out_dir, progress)
