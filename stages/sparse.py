"""SparsePoints: COLMAP sparse points triangulated with the scene's *known* cameras (pycolmap).

SIFT features on the training images, matching of every pair (by default guided by the known epipolar geometry; or
COLMAP's exhaustive matching with RANSAC verification), then triangulation into a reconstruction that holds the known
intrinsics (PINHOLE) and poses: no pose is estimated or refined. The points feed the background part of the Gaussian
initialisation (``SamplePoints``).

Writes into ``out_dir``::

    points3D.ply     xyz + rgb (uint8) of the filtered points, possibly empty (0 vertices) on textureless input
    observations.npz every (point, camera centre) pair of the tracks: the free-space rays of the SDF anchor
    colmap/          the COLMAP model (cameras.bin, images.bin, points3D.bin, rigs.bin, frames.bin)
    database.db      the COLMAP database (features, matches)
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal, Optional, get_args

import numpy as np
import pycolmap
import torch
import trimesh

from stages import logger
from stages.common import InputError, ProgressFn, no_progress, track
from stages.scene.model import Scene, View


Matcher = Literal["epipolar", "exhaustive"]


@dataclass
class SparseConfig:
    """SparsePoints settings (COLMAP defaults where COLMAP has one)."""

    max_image_size: int = 1600  # SIFT on images downscaled to at most this many pixels (longest side)
    max_num_features: int = 8192  # SIFT features per image
    matcher: Matcher = "epipolar"  # epipolar: matches guided by the known cameras; exhaustive: COLMAP matching + RANSAC
    max_epipolar_error: float = 4.0  # epipolar matcher: max distance (px) of a match to the epipolar lines, both ways
    max_ratio: float = 0.7  # SIFT ratio test (best / second-best descriptor angle; COLMAP's own default is 0.8)
    max_distance: float = 0.7  # maximum descriptor angle (radians) of a match
    min_num_inliers: int = 15  # verified matches an image pair needs to be used for triangulation
    min_tri_angle: float = 1.5  # minimum triangulation angle in degrees
    max_reproj_error: float = 4.0  # maximum reprojection error in pixels for a triangulated point
    min_track_length: int = 2  # minimum number of images observing a kept point (2 keeps two-view tracks)
    seed: int = 0  # RANSAC / triangulation random seed (deterministic output)


@dataclass
class SparseResult:
    """Key figures of a SparsePoints run."""

    num_points: int  # points in points3D.ply (0 when matching found too little)
    num_images: int  # training images used
    mean_keypoints: float  # SIFT keypoints per image
    num_verified_pairs: int  # image pairs that passed geometric verification
    mean_track_length: float  # images per kept point (0 when empty)
    mean_reproj_error: float  # pixels, over kept points (0 when empty)
    status: str  # "ok" or why the point cloud is empty


@contextlib.contextmanager
def quiet_colmap() -> Iterator[None]:
    """Silence COLMAP's INFO and WARNING logs (glog) for the duration of the block."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def cam_from_world(view: View) -> pycolmap.Rigid3d:
    """COLMAP pose of a view: the inverse of its OpenCV camera-to-world (COLMAP uses the same camera axes)."""
    return pycolmap.Rigid3d(view.w2c[:3, :4].astype(np.float64))


def pinhole_camera(view: View, camera_id: int) -> pycolmap.Camera:
    """PINHOLE camera (fx, fy, cx, cy) of a view; COLMAP's pixel centres are also at +0.5."""
    K = view.K
    return pycolmap.Camera(
        model="PINHOLE",
        width=view.width,
        height=view.height,
        params=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dtype=np.float64),
        camera_id=camera_id,
    )


def colmap_device(device: Optional[torch.device]) -> pycolmap.Device:
    """SIFT on the GPU only when asked for and pycolmap was built with CUDA."""
    if device is not None and device.type == "cuda" and pycolmap.has_cuda:
        return pycolmap.Device.cuda
    return pycolmap.Device.cpu


def image_names(views: list[View]) -> tuple[Path, list[str]]:
    """Common image folder and the views' image paths relative to it (COLMAP image names)."""
    for v in views:
        if not Path(v.image).is_file():
            raise InputError(v.image, "missing image")
    root = Path(os.path.commonpath([str(Path(v.image).resolve().parent) for v in views]))
    return root, [Path(v.image).resolve().relative_to(root).as_posix() for v in views]


def register_images(database: Path, names: list[str], views: list[View]) -> dict[str, int]:
    """Write the known PINHOLE cameras, trivial rigs/frames and the images into ``database``, ids 1..N in view order.

    COLMAP's extractor would otherwise number the images in the order its threads finish them, which makes the
    matching (pairs with id1 < id2) and the triangulation order depend on the machine's thread scheduling.

    Returns:
        database image id of every image name.
    """
    ids = {}
    with pycolmap.Database.open(database) as db:
        for k, (name, view) in enumerate(zip(names, views), start=1):
            camera = pinhole_camera(view, k)
            db.write_camera(camera, use_camera_id=True)
            rig = pycolmap.Rig()
            rig.add_ref_sensor(camera.sensor_id)
            rig_id = db.write_rig(rig)
            image = pycolmap.Image(name=name, camera_id=k, image_id=k)
            ids[name] = db.write_image(image, use_image_id=True)
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(image.data_id)
            db.write_frame(frame)
    return ids


def extract_features(
    database: Path, image_root: Path, names: list[str], views: list[View], cfg: SparseConfig, device: pycolmap.Device
) -> dict[str, int]:
    """SIFT extraction into ``database`` for the images (with their known cameras) registered by ``register_images``.

    Returns:
        database image id of every image name.
    """
    ids = register_images(database, names, views)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = cfg.max_image_size
    extraction.sift.max_num_features = cfg.max_num_features
    pycolmap.extract_features(database, image_root, image_names=names, extraction_options=extraction, device=device)
    with pycolmap.Database.open(database) as db:
        for name, view in zip(names, views):
            if not db.exists_keypoints(ids[name]):
                raise InputError(view.image, "unreadable image, or not of the view's size (COLMAP read no features)")
    return ids


def match_exhaustive(database: Path, cfg: SparseConfig, device: pycolmap.Device) -> None:
    """COLMAP exhaustive matching with two-view RANSAC verification (the cameras are not used)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.sift.max_ratio = cfg.max_ratio
    matching.sift.max_distance = cfg.max_distance
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = cfg.min_num_inliers
    verification.ransac.random_seed = cfg.seed
    pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification, device=device)


def relative_pose(a: View, b: View) -> np.ndarray:
    """[4, 4] camera ``a`` -> camera ``b`` transform."""
    return b.w2c @ a.c2w


def fundamental_matrix(a: View, b: View) -> np.ndarray:
    """[3, 3] F of the known cameras: x_b^T F x_a = 0 for homogeneous pixels x_a, x_b of one 3D point."""
    rel = relative_pose(a, b)
    t = rel[:3, 3]
    t_cross = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(b.K).T @ t_cross @ rel[:3, :3] @ np.linalg.inv(a.K)


def epipolar_distance(points: torch.Tensor, lines: torch.Tensor) -> torch.Tensor:
    """[N] pixel distance of homogeneous points [N, 3] to lines [N, 3] whose (a, b) part has unit length."""
    return (points * lines).sum(-1).abs()


def epipolar_matches(
    xy_a: torch.Tensor,  # [Na, 2] keypoints of image a (pixels)
    desc_a: torch.Tensor,  # [Na, D] raw (integer-valued) SIFT descriptors, float64
    xy_b: torch.Tensor,  # [Nb, 2]
    desc_b: torch.Tensor,  # [Nb, D]
    F: torch.Tensor,  # [3, 3] x_b^T F x_a = 0
    cfg: SparseConfig,
    chunk: int = 2048,
) -> torch.Tensor:
    """Mutual nearest descriptors among the keypoints of b within ``max_epipolar_error`` of a's epipolar line.

    The ratio test compares the best and second-best descriptor angles inside the epipolar band only, so repeated
    structure elsewhere in the image does not reject a match (hence a stricter ``max_ratio`` than COLMAP's 0.8).
    A kept match is also within the band in image a.

    Returns:
        [M, 2] int64 indices (a, b) of the matches (on the CPU).
    """
    na, nb = len(xy_a), len(xy_b)
    if na == 0 or nb == 0:
        return torch.zeros((0, 2), dtype=torch.long)
    ha = torch.cat([xy_a, torch.ones_like(xy_a[:, :1])], 1)  # [Na, 3]
    hb = torch.cat([xy_b, torch.ones_like(xy_b[:, :1])], 1)  # [Nb, 3]
    norm_a = desc_a.square().sum(1).sqrt_().clamp_min_(1e-12)  # [Na] exact: integer sums of squares
    norm_b = desc_b.square().sum(1).sqrt_().clamp_min_(1e-12)  # [Nb]
    lines_b = ha @ F.T  # [Na, 3] epipolar line in b of each keypoint of a
    lines_a = hb @ F  # [Nb, 3] epipolar line in a of each keypoint of b
    lines_b = lines_b / lines_b[:, :2].norm(dim=1, keepdim=True).clamp_min(1e-12)
    lines_a = lines_a / lines_a[:, :2].norm(dim=1, keepdim=True).clamp_min(1e-12)
    best = torch.zeros((na, 2), dtype=desc_a.dtype, device=desc_a.device)  # [Na, 2] best, second similarity
    partner = torch.zeros(na, dtype=torch.long, device=desc_a.device)  # [Na] best keypoint of b
    col_best = torch.full((nb,), -2.0, dtype=desc_a.dtype, device=desc_a.device)  # [Nb] best similarity from a
    col_partner = torch.full((nb,), -1, dtype=torch.long, device=desc_a.device)  # [Nb]
    for start in range(0, na, chunk):
        part = slice(start, start + chunk)
        # Integer dot products are exact in float64, so matches do not depend on the thread count / BLAS order.
        sim = (desc_a[part] @ desc_b.T) / (norm_a[part, None] * norm_b[None, :])  # [C, Nb] cosine similarity
        sim.masked_fill_((lines_b[part] @ hb.T).abs_() >= cfg.max_epipolar_error, -2.0)  # -2: out of the band
        if nb == 1:
            sim = torch.cat([sim, torch.full_like(sim, -2.0)], 1)
        top = sim.topk(2, dim=1)
        best[part], partner[part] = top.values, top.indices[:, 0]
        chunk_best, chunk_arg = sim[:, :nb].max(dim=0)  # [Nb]
        better = chunk_best > col_best
        col_best = torch.where(better, chunk_best, col_best)
        col_partner = torch.where(better, chunk_arg + start, col_partner)
    angle = torch.arccos(best.clamp(-1, 1))  # [Na, 2]; pi where there is no (second) candidate
    ok = (best[:, 0] > -2) & (angle[:, 0] < cfg.max_distance) & (angle[:, 0] < cfg.max_ratio * angle[:, 1])
    ok &= col_partner[partner] == torch.arange(na, device=ok.device)  # mutual nearest neighbours
    ok &= epipolar_distance(ha, lines_a[partner]) < cfg.max_epipolar_error  # symmetric band
    ia = torch.nonzero(ok)[:, 0]
    return torch.stack([ia, partner[ia]], 1).cpu()


def match_epipolar(
    database: Path, ids: dict[str, int], names: list[str], views: list[View], cfg: SparseConfig,
    device: torch.device, progress: ProgressFn,
) -> None:
    """Match every image pair along the known epipolar geometry and store the matches as verified in ``database``."""
    order = sorted(range(len(views)), key=lambda i: ids[names[i]])  # COLMAP stores pairs with id1 < id2
    pairs = [(a, b) for k, a in enumerate(order) for b in order[k + 1:]]
    with pycolmap.Database.open(database) as db:
        features = {}
        for i in order:
            image_id = ids[names[i]]
            desc = torch.from_numpy(db.read_descriptors(image_id).data.astype(np.float64)).to(device)
            xy = torch.from_numpy(db.read_keypoints(image_id)[:, :2].astype(np.float64)).to(device)
            features[i] = (xy, desc)
        for a, b in track(pairs, len(pairs), "epipolar matching", lambda f, m: progress(0.2 + 0.5 * f, m)):
            F = fundamental_matrix(views[a], views[b])
            F_t = torch.from_numpy(F.astype(np.float64)).to(device)
            matches = epipolar_matches(*features[a], *features[b], F_t, cfg).numpy().astype(np.uint32)
            id_a, id_b = ids[names[a]], ids[names[b]]
            db.write_matches(id_a, id_b, matches)
            if len(matches) >= cfg.min_num_inliers:
                geometry = pycolmap.TwoViewGeometry()
                geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                geometry.inlier_matches = matches
                geometry.F = F
                geometry.cam2_from_cam1 = pycolmap.Rigid3d(relative_pose(views[a], views[b])[:3, :4])
                db.write_two_view_geometry(id_a, id_b, geometry)


def known_pose_reconstruction(database: Path, names: list[str], views: list[View]) -> pycolmap.Reconstruction:
    """Empty reconstruction holding the known cameras and poses, with the database's camera and image ids."""
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(database) as db:
        by_name = {im.name: im for im in db.read_all_images()}
        for name, view in zip(names, views):
            db_image = by_name[name]
            rec.add_camera_with_trivial_rig(pinhole_camera(view, db_image.camera_id))
            image = pycolmap.Image(name=name, camera_id=db_image.camera_id, image_id=db_image.image_id)
            rec.add_image_with_trivial_frame(image, cam_from_world(view))
    return rec


def triangulate(
    rec: pycolmap.Reconstruction, database: Path, image_root: Path, out: Path, cfg: SparseConfig
) -> pycolmap.Reconstruction:
    """Triangulate the verified matches with the poses of ``rec`` held fixed; returns the triangulated model."""
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = cfg.seed
    options.min_num_matches = cfg.min_num_inliers
    options.triangulation.ignore_two_view_tracks = False
    options.triangulation.min_angle = cfg.min_tri_angle
    options.triangulation.random_seed = cfg.seed
    options.mapper.filter_min_tri_angle = cfg.min_tri_angle
    options.mapper.filter_max_reproj_error = cfg.max_reproj_error
    return pycolmap.triangulate_points(rec, database, image_root, out, clear_points=True, options=options)


def filter_points(rec: pycolmap.Reconstruction, cfg: SparseConfig) -> None:
    """Drop points with a large reprojection error, a small triangulation angle or a short track (in place)."""
    pycolmap.ObservationManager(rec).filter_all_points3D(cfg.max_reproj_error, cfg.min_tri_angle)
    for point_id in [pid for pid, p in rec.points3D.items() if p.track.length() < cfg.min_track_length]:
        rec.delete_point3D(point_id)


# trimesh cannot export a point cloud with no vertices; this is the header it writes for coloured points.
EMPTY_PLY = (
    b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
    b"property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\nend_header\n"
)


def write_point_cloud(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Write a ``points3D.ply``: xyz [N, 3] float, rgb [N, 3] uint8 (as rgba; zero vertices allowed)."""
    if len(xyz) == 0:
        path.write_bytes(EMPTY_PLY)
        return
    cloud = trimesh.PointCloud(xyz, colors=np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1))
    path.write_bytes(trimesh.exchange.ply.export_ply(cloud, encoding="binary"))


def write_points(rec: pycolmap.Reconstruction, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Write the points of a reconstruction as ``points3D.ply``. Returns xyz [N, 3] and rgb [N, 3]."""
    points = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in points], dtype=np.float64).reshape(-1, 3)  # [N, 3]
    rgb = np.array([p.color for p in points], dtype=np.uint8).reshape(-1, 3)  # [N, 3]
    write_point_cloud(path, xyz, rgb)
    return xyz, rgb


def load_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a ``points3D.ply``: xyz [N, 3] float64 and rgb [N, 3] uint8 (N may be 0; grey without colours)."""
    cloud = trimesh.load(path, process=False)
    if isinstance(cloud, trimesh.PointCloud):
        xyz = np.asarray(cloud.vertices, np.float64)
        colors = np.asarray(cloud.colors, np.uint8)
        rgb = colors[:, :3] if colors.ndim == 2 and len(colors) == len(xyz) else np.full((len(xyz), 3), 128, np.uint8)
        return xyz, rgb
    if isinstance(cloud, trimesh.Scene) and not cloud.geometry:  # what trimesh makes of 0 vertices
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    raise InputError(path, "not a point cloud PLY")


def model_observations(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """Every observation of a reconstruction: the point [M, 3] and the centre [M, 3] of the camera that saw it."""
    centres = {i: np.asarray(im.projection_center(), np.float64) for i, im in rec.images.items()}
    pairs = [(p.xyz, centres[el.image_id]) for p in rec.points3D.values() for el in p.track.elements]
    if not pairs:
        return np.zeros((0, 3)), np.zeros((0, 3))
    points, cams = (np.array(x, np.float64).reshape(-1, 3) for x in zip(*pairs))
    return points, cams


def write_observations(path: Path, points: np.ndarray, centres: np.ndarray) -> None:
    """Write ``observations.npz``: observed points [M, 3] and the centres [M, 3] of the cameras that observed them
    (each segment between the two crossed free space)."""
    np.savez(path, points=np.asarray(points, np.float32).reshape(-1, 3), centres=np.asarray(centres, np.float32).reshape(-1, 3))


def load_observations(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an ``observations.npz`` of SparsePoints or StereoPoints: points [M, 3] and camera centres [M, 3]."""
    try:
        with np.load(path) as z:
            points, centres = z["points"], z["centres"]
    except (OSError, KeyError, ValueError) as e:
        raise InputError(path, f"not an observations file (points, centres): {e}") from e
    if points.shape != centres.shape or points.ndim != 2 or points.shape[1] != 3:
        raise InputError(path, f"points {points.shape} and centres {centres.shape} must both be [M, 3]")
    return points.astype(np.float64), centres.astype(np.float64)


def run_sparse_points(
    scene_dir: Path,
    cfg: SparseConfig,
    out_dir: Path,
    progress: ProgressFn = no_progress,
    device: Optional[torch.device] = None,
) -> SparseResult:
    """COLMAP sparse points of a prepared scene, triangulated with its known cameras.

    Args:
        scene_dir: prepared scene folder (``scene.json``); its training views are used.
        cfg: SparsePoints settings.
        out_dir: existing, empty output folder.
        progress: progress callback.
        device: CUDA runs SIFT extraction/matching on the GPU when pycolmap has CUDA; otherwise CPU.

    Returns:
        key figures; ``num_points == 0`` (with an empty but valid ``points3D.ply``) when matching found too little.
    """
    if cfg.matcher not in get_args(Matcher):
        raise ValueError(f"sparse.matcher must be one of {get_args(Matcher)}, not {cfg.matcher!r}")
    scene = Scene.load(scene_dir)
    views = scene.train_views
    if not views:
        raise InputError(Path(scene_dir) / "scene.json", "no training views")
    image_root, names = image_names(views)
    out_dir = Path(out_dir)
    database = out_dir / "database.db"
    database.unlink(missing_ok=True)  # a half-written database of an interrupted run
    model_dir = out_dir / "colmap"
    model_dir.mkdir(exist_ok=True)
    dev = colmap_device(device)

    progress(0.0, "SIFT extraction")
    with quiet_colmap():
        ids = extract_features(database, image_root, names, views, cfg, dev)
        progress(0.2, f"{cfg.matcher} matching")
        if cfg.matcher == "epipolar":
            match_epipolar(database, ids, names, views, cfg, device or torch.device("cpu"), progress)
        else:
            match_exhaustive(database, cfg, dev)
        progress(0.7, "triangulation")
        with pycolmap.Database.open(database) as db:
            n_keypoints = [db.num_keypoints_for_image(i) for i in ids.values()]
            n_pairs = db.num_verified_image_pairs()
        rec = known_pose_reconstruction(database, names, views)
        status = "ok"
        if n_pairs == 0:
            status = "too few matches: no image pair passed geometric verification"
        else:
            rec = triangulate(rec, database, image_root, model_dir, cfg)
            filter_points(rec, cfg)
            if rec.num_points3D() == 0:
                status = "too few matches: no point survived triangulation and filtering"
        rec.write_binary(model_dir)
    xyz, _ = write_points(rec, out_dir / "points3D.ply")
    write_observations(out_dir / "observations.npz", *model_observations(rec))
    if status != "ok":
        logger.warning("SparsePoints on %s: %s; writing an empty point cloud", scene.name, status)
    tracks = [p.track.length() for p in rec.points3D.values()]
    errors = [p.error for p in rec.points3D.values()]
    progress(1.0, f"{len(xyz)} sparse points")
    return SparseResult(
        num_points=int(len(xyz)),
        num_images=len(views),
        mean_keypoints=float(np.mean(n_keypoints)) if n_keypoints else 0.0,
        num_verified_pairs=int(n_pairs),
        mean_track_length=float(np.mean(tracks)) if tracks else 0.0,
        mean_reproj_error=float(np.mean(errors)) if errors else 0.0,
        status=status,
    )
