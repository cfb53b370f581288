"""Cameras from photographs: COLMAP structure from motion (pycolmap, CPU), metric scale, up.

The relighting method of Grosch, Mueller, Kresse 2003 starts from calibrated HDR photographs and
a polygon model of the room (their 3D model came from computer vision, "[Gu00]"). This module is
the camera half of that front end; :mod:`stages.reconstruct_geometry` is the polygon half.

Steps (the ``reconstruct_cameras`` stage runs them in this order):

1. **Feature images.** Each linear HDR view is tone-mapped (:func:`stages.imageio.tonemap_preview`),
   reduced to luminance and stretched between its 1st and 99th percentiles to 8 bits (SIFT's
   peak threshold is absolute, so low-contrast tone maps lose features). Extra LDR photos are
   used as their code values.
2. **Structure from motion.** SIFT features, exhaustive (or sequential) matching with geometric
   verification and incremental mapping, all by pycolmap on the CPU; the model with the most
   registered images wins. Images that did not register are listed with the likely reason
   (features found, verified image pairs).
3. **Metric scale** (:mod:`stages.markers`): from ArUco markers of known size, or from a
   tape-measured distance between two surface points given as pixels of views; the model is
   scaled by a similarity (:func:`apply_similarity`).
4. **Up** (:func:`floor_frame`): among the RANSAC planes of the points whose normals lie within
   35 degrees of the cameras' mean "up" (minus their image y axes) and that have the cameras
   above them, the lowest large one is the floor; the world frame is turned so that the floor
   is z = 0 with +z up into the room and x along the largest wall's normal.

For the geometry stage, :func:`triangulate_tracks` triangulates feature tracks with the cameras
held fixed (a denser point cloud than the mapper keeps, and the only one when the bundle gives
cameras without points).

Names: ``R_cam_from_world`` maps world to camera (COLMAP's ``cam_from_world``), pixels have the
upper-left pixel centre at (0.5, 0.5) (COLMAP's convention and the bundle's), lengths in model
units until the scale is applied, metres after.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from stages.cameras import ViewCamera
from stages.imageio import image_size, read_image, tonemap_preview, write_png

log = logging.getLogger(__name__)

FLOAT_TYPES = ("half", "float", "double")
"""OIIO storage types of linear HDR files (tone-mapped before feature extraction)."""


FLOOR_MAX_TILT_DEG = 35.0
"""A floor's normal is at most this far from the cameras' mean up direction."""
WALL_MAX_TILT_DEG = 10.0
"""A wall's normal is within this of horizontal (used for the frame's x axis)."""


class ReconstructionError(ValueError):
    """Structure from motion, scale or alignment could not be done from these photos."""


@dataclass(frozen=True)
class SfmOptions:
    """How COLMAP is run.

    Attributes
    ----------
    max_image_size : longest image side for feature extraction, pixels
    max_num_features : SIFT features kept per image
    peak_threshold : SIFT difference-of-Gaussian peak threshold (COLMAP's default 0.0067)
    matcher : ``exhaustive`` (all pairs; few images) or ``sequential`` (neighbours in name order)
    camera_model : COLMAP camera model of the estimated intrinsics
    shared_intrinsics : one camera per folder (the views; each folder of extra photos) instead of
        one per image
    num_threads : CPU threads (-1: all)
    seed : COLMAP's random seed
    """

    max_image_size: int = 1600
    max_num_features: int = 4096
    peak_threshold: float = 0.004
    matcher: Literal["exhaustive", "sequential"] = "exhaustive"
    camera_model: str = "SIMPLE_RADIAL"
    shared_intrinsics: bool = True
    num_threads: int = 2
    seed: int = 0


# --------------------------------------------------------------------------------------------
# Feature images


def feature_image(rgb: np.ndarray, *, linear: bool) -> np.ndarray:
    """8-bit luminance for SIFT.

    Parameters
    ----------
    rgb : float32 (H, W, 3); linear radiance if ``linear``, else code values in [0, 1]
    linear : tone-map first (Reinhard) when True

    Returns
    -------
    uint8 (H, W): luminance stretched so that its 1st and 99th percentiles map to 0 and 255
    """
    display = tonemap_preview(rgb) if linear else np.clip(rgb * 255.0, 0, 255).astype(np.uint8)
    grey = display.astype(np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    lo, hi = np.percentile(grey, [1.0, 99.0])
    if hi - lo < 1.0:  # a blank image: keep it flat rather than amplify its noise
        return np.round(grey).astype(np.uint8)
    return np.round(np.clip((grey - lo) / (hi - lo), 0.0, 1.0) * 255.0).astype(np.uint8)


def write_feature_images(
    views: Mapping[str, Path], extras: Mapping[str, Path], image_dir: Path
) -> dict[str, str]:
    """Write every photo's feature image under ``image_dir`` for COLMAP.

    Parameters
    ----------
    views : view name -> linear HDR file
    extras : image name (e.g. ``extra/hall/a.jpg``) -> photo file (HDR or LDR)
    image_dir : empty folder; views go to ``views/<name>.png``, extra photos to their name + .png

    Returns
    -------
    dict COLMAP file name (relative to ``image_dir``) -> image name
    """
    files: dict[str, str] = {}
    for name, path in [*views.items(), *extras.items()]:
        rel = f"views/{name}.png" if name in views else f"{name}.png"
        linear = image_size(path).dtype in FLOAT_TYPES
        write_png(image_dir / rel, feature_image(read_image(path, rgb=True), linear=linear))
        files[rel] = name
    return files


# --------------------------------------------------------------------------------------------
# COLMAP


@contextlib.contextmanager
def quiet_colmap() -> Iterator[None]:
    """Keep COLMAP's INFO log lines off stderr while it runs."""
    import pycolmap

    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def extract_and_match(
    database: Path, image_dir: Path, files: list[str], options: SfmOptions, camera_mode: str
) -> None:
    """SIFT features of ``files`` (relative to ``image_dir``) and verified matches, into
    ``database``. ``camera_mode``: ``per_folder``, ``per_image`` or ``single``."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_image_size
    extraction.num_threads = options.num_threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = options.max_num_features
    extraction.sift.peak_threshold = options.peak_threshold
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.use_gpu = False
    mode = getattr(pycolmap.CameraMode, camera_mode.upper())
    with quiet_colmap():
        pycolmap.set_random_seed(options.seed)
        pycolmap.extract_features(
            database,
            image_dir,
            image_names=sorted(files),
            camera_mode=mode,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        if options.matcher == "sequential":
            pycolmap.match_sequential(
                database, matching_options=matching, device=pycolmap.Device.cpu
            )
        else:
            pycolmap.match_exhaustive(
                database, matching_options=matching, device=pycolmap.Device.cpu
            )


@dataclass(frozen=True)
class ImageStats:
    """What the database knows of one image: why it might not register."""

    features: int
    verified_pairs: int
    """image pairs with a verified two-view geometry"""


def database_stats(database: Path) -> dict[str, ImageStats]:
    """COLMAP file name -> features and verified pairs, read from the database."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        images = {im.image_id: im.name for im in db.read_all_images()}
        pairs = dict.fromkeys(images, 0)
        pair_ids, geometries = db.read_two_view_geometries()
        for pair_id, geometry in zip(pair_ids, geometries, strict=True):
            if len(geometry.inlier_matches) == 0:
                continue
            for image_id in pycolmap.pair_id_to_image_pair(int(pair_id)):
                pairs[int(image_id)] += 1
        return {
            name: ImageStats(int(db.num_keypoints_for_image(iid)), pairs[iid])
            for iid, name in images.items()
        }
    finally:
        db.close()


@dataclass
class SfmResult:
    """The reconstruction COLMAP found, with images renamed to their image names.

    Attributes
    ----------
    reconstruction : pycolmap.Reconstruction (model units, COLMAP's arbitrary frame)
    registered : image names with a pose
    unregistered : image name -> why it probably failed
    models : how many separate models COLMAP made (only the largest is kept)
    mean_reprojection_error_px : over all observations of the kept model
    stats : COLMAP file name -> features and verified pairs (why an image did not register)
    """

    reconstruction: Any
    registered: tuple[str, ...]
    unregistered: dict[str, str]
    models: int
    mean_reprojection_error_px: float
    stats: dict[str, ImageStats] = field(default_factory=dict)


def _why_unregistered(stats: ImageStats | None, in_other_model: bool) -> str:
    if stats is None:
        return "not read by COLMAP (unreadable image?)"
    if stats.features < 50:
        return f"{stats.features} SIFT features (blank, over/under-exposed or blurred?)"
    if stats.verified_pairs == 0:
        return f"{stats.features} features but no verified match with any other photo"
    if in_other_model:
        return "registered only in a separate, smaller model (too little overlap between groups)"
    return f"{stats.features} features, {stats.verified_pairs} verified pairs, pose not found"


def run_sfm(
    image_dir: Path, files: Mapping[str, str], workdir: Path, options: SfmOptions
) -> SfmResult:
    """Incremental structure from motion on ``files`` (COLMAP file name -> image name).

    Raises
    ------
    ReconstructionError
        Fewer than two images registered.
    """
    import pycolmap

    workdir.mkdir(parents=True, exist_ok=True)
    database = workdir / "database.db"
    mode = "per_folder" if options.shared_intrinsics else "per_image"
    extract_and_match(database, image_dir, list(files), options, mode)
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.seed
    pipeline.min_model_size = 2
    sparse = workdir / "sparse"
    sparse.mkdir(exist_ok=True)
    with quiet_colmap():
        models = pycolmap.incremental_mapping(database, image_dir, sparse, pipeline)
    stats = database_stats(database)
    if not models:
        raise ReconstructionError(
            "COLMAP found no initial image pair: the photos share too few features "
            + _stats_text(stats, files)
        )
    ranked = sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)
    best = ranked[0]
    in_others = {best_name for r in ranked[1:] for best_name in _registered_files(r)}
    registered_files = set(_registered_files(best))
    for image in best.images.values():
        image.name = files.get(image.name, image.name)
    registered = tuple(sorted(files[f] for f in registered_files))
    unregistered = {
        name: _why_unregistered(stats.get(rel), rel in in_others)
        for rel, name in sorted(files.items())
        if rel not in registered_files
    }
    if len(registered) < 2:
        raise ReconstructionError("fewer than two photos registered " + _stats_text(stats, files))
    error = float(best.compute_mean_reprojection_error())
    log.info(
        "COLMAP: %d of %d images registered, %d points, %.3f px mean reprojection error",
        len(registered),
        len(files),
        best.num_points3D(),
        error,
    )
    return SfmResult(best, registered, unregistered, len(models), error, stats)


def _registered_files(reconstruction) -> list[str]:
    return [reconstruction.image(i).name for i in reconstruction.reg_image_ids()]


def _stats_text(stats: Mapping[str, ImageStats], files: Mapping[str, str]) -> str:
    parts = [
        f"{name}: {stats[rel].features} features, {stats[rel].verified_pairs} verified pairs"
        for rel, name in sorted(files.items())
        if rel in stats
    ]
    return "(" + "; ".join(parts) + ")"


# --------------------------------------------------------------------------------------------
# Reading a pycolmap reconstruction into arrays


def view_cameras(reconstruction) -> dict[str, ViewCamera]:
    """Every registered image of a pycolmap reconstruction as a :class:`ViewCamera`."""
    cams = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        camera = reconstruction.cameras[image.camera_id]
        pose = image.cam_from_world()
        cams[image.name] = ViewCamera(
            name=image.name,
            model=camera.model.name,
            width=int(camera.width),
            height=int(camera.height),
            params=np.asarray(camera.params, dtype=np.float64),
            R_cam_from_world=np.asarray(pose.rotation.matrix(), dtype=np.float64),
            t_cam_from_world=np.asarray(pose.translation, dtype=np.float64),
        )
    return cams


def project_points(
    camera: ViewCamera, points_in_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> pixels (N, 2) and depths (N,) along the optical axis.

    The same as :meth:`ViewCamera.project`, which in pycolmap 4.2 fails for models with
    distortion (its ``img_from_cam`` takes (N, 3) camera points there, not (N, 2)).
    """
    import pycolmap

    if camera.model in ("PINHOLE", "SIMPLE_PINHOLE"):
        return camera.project(points_in_world)
    p_cam = np.asarray(points_in_world, np.float64).reshape(-1, 3) @ camera.R_cam_from_world.T
    p_cam = p_cam + camera.t_cam_from_world
    depth = p_cam[:, 2]
    model = pycolmap.Camera.create_from_model_name(
        1, camera.model, 1.0, camera.width, camera.height
    )
    model.params = np.asarray(camera.params, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        xy1 = np.column_stack([p_cam[:, :2] / depth[:, None], np.ones(len(depth))])
    pixels = np.full((len(depth), 2), np.nan)
    ok = np.isfinite(xy1).all(axis=1)
    if ok.any():
        pixels[ok] = np.asarray(model.img_from_cam(xy1[ok], check_cheirality=False), np.float64)
    return pixels, depth


def view_observations(reconstruction, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The reconstructed points seen in image ``name``: pixels (M, 2) and points (M, 3)."""
    image = reconstruction.find_image_with_name(name)
    if image is None:
        raise ReconstructionError(f"no image {name!r} in the reconstruction")
    pixels, points = [], []
    for point2d in image.points2D:
        if point2d.has_point3D():
            pixels.append(point2d.xy)
            points.append(reconstruction.point3D(point2d.point3D_id).xyz)
    return np.asarray(pixels, float).reshape(-1, 2), np.asarray(points, float).reshape(-1, 3)


def points_with_observers(reconstruction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All 3D points: positions (N, 3), mean centre of the cameras seeing each (N, 3), and
    reprojection errors (N,) pixels."""
    centers = {
        i: reconstruction.image(i).projection_center() for i in reconstruction.reg_image_ids()
    }
    xyz, observers, errors = [], [], []
    for point in reconstruction.points3D.values():
        seen = [centers[e.image_id] for e in point.track.elements if e.image_id in centers]
        if not seen:
            continue
        xyz.append(point.xyz)
        observers.append(np.mean(seen, axis=0))
        errors.append(point.error)
    return (
        np.asarray(xyz, float).reshape(-1, 3),
        np.asarray(observers, float).reshape(-1, 3),
        np.asarray(errors, float),
    )


# --------------------------------------------------------------------------------------------
# Similarity transforms


@dataclass(frozen=True)
class Similarity:
    """``x_new = scale * R_new_from_old @ x_old + t_new_from_old``."""

    scale: float
    R_new_from_old: np.ndarray
    t_new_from_old: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points in the old frame -> the new frame."""
        return self.scale * np.asarray(points) @ self.R_new_from_old.T + self.t_new_from_old


def apply_similarity(reconstruction, sim: Similarity) -> None:
    """Transform a pycolmap reconstruction in place (poses and points)."""
    import pycolmap

    rotation = pycolmap.Rotation3d(np.asarray(sim.R_new_from_old, dtype=np.float64))
    t = np.asarray(sim.t_new_from_old, dtype=np.float64)
    reconstruction.transform(pycolmap.Sim3d(float(sim.scale), rotation, t))


# --------------------------------------------------------------------------------------------
# Up: the floor


@dataclass(frozen=True)
class FloorFrame:
    """The world frame put on the floor: ``sim`` maps the old frame to the new one.

    Attributes
    ----------
    sim : old -> new (rotation and translation; scale 1)
    inliers : floor points
    rms_m : floor points' RMS distance to the fitted plane, metres
    tilt_deg : angle between the floor normal and the cameras' mean up direction, degrees
    x_from : ``wall`` (x along the largest wall's normal) or ``camera``
    """

    sim: Similarity
    inliers: int
    rms_m: float
    tilt_deg: float
    x_from: str


def floor_frame(
    points: np.ndarray,
    camera_centers: np.ndarray,
    R_cam_from_world: np.ndarray,
    distance_m: float,
    min_points: int,
    rng: np.random.Generator,
) -> FloorFrame | None:
    """Find the floor and the frame that puts it at z = 0 with +z up; None when there is none.

    Parameters
    ----------
    points : (N, 3) metres (the reconstruction after scaling)
    camera_centers : (C, 3) metres
    R_cam_from_world : (C, 3, 3) camera rotations (row 0: image right, row 1: image down)
    distance_m : plane inlier distance, metres
    min_points : smallest plane considered, points
    """
    from stages.reconstruct_geometry import segment_planes

    up = -np.mean(R_cam_from_world[:, 1], axis=0)
    if np.linalg.norm(up) < 0.3:
        log.warning("cameras disagree on which way is up: no floor alignment")
        return None
    up /= np.linalg.norm(up)
    planes = segment_planes(points, distance_m, min_points, max_planes=8, rng=rng)
    candidates = []
    for plane in planes:
        n, d = plane.normal, plane.offset
        side = camera_centers @ n + d
        if np.median(side) < 0:
            n, d, side = -n, -d, -side
        tilt = math.degrees(math.acos(min(1.0, float(n @ up))))
        if tilt <= FLOOR_MAX_TILT_DEG and np.mean(side > 0) >= 0.9:
            candidates.append((float(np.mean(side)), n, d, plane, tilt))
    if not candidates:
        return None
    most = max(c[3].inliers.size for c in candidates)
    height, n, d, plane, tilt = max(
        (c for c in candidates if c[3].inliers.size >= 0.2 * most), key=lambda c: c[0]
    )
    # x axis along the largest wall's normal, else along the first camera's right axis
    x_from, x = "camera", None
    for other in planes:
        if abs(float(other.normal @ n)) < math.sin(math.radians(WALL_MAX_TILT_DEG)):
            x, x_from = other.normal - (other.normal @ n) * n, "wall"
            break
    if x is None:
        right = R_cam_from_world[0, 0]
        x = right - (right @ n) * n
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(n, x), n])
    centroid = camera_centers.mean(0)
    origin = centroid - (centroid @ n + d) * n
    sim = Similarity(1.0, R, -R @ origin)
    return FloorFrame(sim, int(plane.inliers.size), plane.rms_m, tilt, x_from)


def write_model(reconstruction, out_dir: Path) -> None:
    """Write a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``, and the
    rig and frame files COLMAP 3.12+ adds)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    reconstruction.write_text(str(out_dir))


def default_threads() -> int:
    """CPU threads for COLMAP: all but never more than 8."""
    return max(1, min(8, os.cpu_count() or 1))


# --------------------------------------------------------------------------------------------
# Triangulation with known cameras (for a denser point cloud than the mapper keeps)


@dataclass(frozen=True)
class TriangulatedPoints:
    """Points triangulated from feature tracks with fixed cameras.

    Attributes
    ----------
    points : float64 (N, 3), world units of the cameras
    observers : float64 (N, 3), mean centre of the cameras that see each point
    errors_px : float64 (N,), largest reprojection error over each track, pixels
    track_lengths : int64 (N,), observations per point
    """

    points: np.ndarray
    observers: np.ndarray
    errors_px: np.ndarray
    track_lengths: np.ndarray


def read_matches(database: Path) -> tuple[dict[str, np.ndarray], list[tuple[str, str, np.ndarray]]]:
    """Keypoints (file name -> (K, 2) pixels) and verified inlier matches
    ``(file a, file b, (M, 2) keypoint indices)`` from a COLMAP database."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        keypoints = {
            name: np.asarray(db.read_keypoints(iid), np.float64)[:, :2].reshape(-1, 2)
            for iid, name in names.items()
        }
        matches = []
        pair_ids, geometries = db.read_two_view_geometries()
        for pair_id, geometry in zip(pair_ids, geometries, strict=True):
            inliers = np.asarray(geometry.inlier_matches, np.int64).reshape(-1, 2)
            if len(inliers):
                a, b = pycolmap.pair_id_to_image_pair(int(pair_id))
                matches.append((names[int(a)], names[int(b)], inliers))
        return keypoints, matches
    finally:
        db.close()


def triangulate_tracks(
    cameras: list[ViewCamera],
    keypoints: list[np.ndarray],
    matches: list[tuple[int, int, np.ndarray]],
    *,
    max_error_px: float = 2.0,
    min_angle_deg: float = 2.0,
) -> TriangulatedPoints:
    """Link pairwise matches into tracks and triangulate each with the cameras held fixed.

    Tracks are the connected components of the match graph; a track with two keypoints in one
    image is dropped (ambiguous). Each point minimises the squared distances to its rays
    weighted by 1 / depth^2 (about the angular error), solved twice; a point is kept when its
    every reprojection error is below ``max_error_px``, it lies in front of every camera and
    its rays span at least ``min_angle_deg``.

    Parameters
    ----------
    cameras : the C cameras
    keypoints : per camera (K_c, 2) pixels
    matches : ``(camera a, camera b, (M, 2) keypoint indices into a and b)``
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offsets = np.concatenate([[0], np.cumsum([len(k) for k in keypoints])])
    n_nodes = int(offsets[-1])
    empty = TriangulatedPoints(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int))
    if n_nodes == 0 or not matches:
        return empty
    # Link matches into tracks
    rows = np.concatenate([offsets[a] + m[:, 0] for a, _, m in matches])
    cols = np.concatenate([offsets[b] + m[:, 1] for _, b, m in matches])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_nodes, n_nodes))
    _, label = connected_components(graph, directed=False)
    image_of = np.repeat(np.arange(len(keypoints)), np.diff(offsets))
    sizes = np.bincount(label)
    node = np.flatnonzero(sizes[label] >= 2)
    # Drop tracks that hold two keypoints of one image
    pair = label[node].astype(np.int64) * len(keypoints) + image_of[node]
    _, inverse, counts = np.unique(pair, return_inverse=True, return_counts=True)
    ambiguous = np.unique(label[node][counts[inverse] > 1])
    node = node[~np.isin(label[node], ambiguous)]
    if node.size == 0:
        return empty
    track_ids, obs_track = np.unique(label[node], return_inverse=True)
    obs_image = image_of[node]
    obs_pixel = np.concatenate(keypoints)[node]
    # Rays of every observation
    origins = np.zeros((node.size, 3))
    dirs = np.zeros((node.size, 3))
    for c, cam in enumerate(cameras):
        sel = obs_image == c
        if sel.any():
            origins[sel], dirs[sel] = cam.pixel_rays(obs_pixel[sel])
    # Weighted least squares point of each track's rays, twice (weights 1 / depth^2)
    n_tracks = len(track_ids)
    weights = np.ones(node.size)
    for _ in range(2):
        P = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
        A = np.zeros((n_tracks, 3, 3))
        b = np.zeros((n_tracks, 3))
        np.add.at(A, obs_track, weights[:, None, None] * P)
        np.add.at(b, obs_track, weights[:, None] * np.einsum("nij,nj->ni", P, origins))
        ok = np.isfinite(A).all(axis=(1, 2)) & np.isfinite(b).all(axis=1)
        ok[ok] = np.linalg.cond(A[ok]) < 1e8
        X = np.zeros((n_tracks, 3))
        X[ok] = np.linalg.solve(A[ok], b[ok][:, :, None])[:, :, 0]
        depth = np.einsum("ni,ni->n", X[obs_track] - origins, dirs)
        weights = 1.0 / np.maximum(depth, 1e-9) ** 2
    # Reprojection errors, depths and triangulation angles
    errors = np.zeros(node.size)
    in_front = np.zeros(node.size, bool)
    for c, cam in enumerate(cameras):
        sel = obs_image == c
        if sel.any():
            proj, z = project_points(cam, X[obs_track[sel]])
            errors[sel] = np.linalg.norm(proj - obs_pixel[sel], axis=1)
            in_front[sel] = z > 0
    to_point = X[obs_track] - origins
    to_point /= np.maximum(np.linalg.norm(to_point, axis=1, keepdims=True), 1e-12)
    mean_dir = np.zeros((n_tracks, 3))
    np.add.at(mean_dir, obs_track, to_point)
    mean_dir /= np.maximum(np.linalg.norm(mean_dir, axis=1, keepdims=True), 1e-12)
    half_angle = np.degrees(
        np.arccos(np.clip(np.einsum("ni,ni->n", to_point, mean_dir[obs_track]), -1, 1))
    )
    max_error = np.zeros(n_tracks)
    np.maximum.at(max_error, obs_track, np.where(in_front, errors, np.inf))
    max_half = np.zeros(n_tracks)
    np.maximum.at(max_half, obs_track, half_angle)
    keep = ok & (max_error <= max_error_px) & (2 * max_half >= min_angle_deg)
    centers = np.array([cam.center_in_world for cam in cameras])
    observers = np.zeros((n_tracks, 3))
    np.add.at(observers, obs_track, centers[obs_image])
    lengths = np.bincount(obs_track, minlength=n_tracks)
    observers /= lengths[:, None]
    return TriangulatedPoints(X[keep], observers[keep], max_error[keep], lengths[keep])
