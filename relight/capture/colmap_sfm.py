"""Structure from motion by COLMAP (pycolmap, CPU): photos in, a model with camera poses out.

Steps 1-2 of :mod:`relight.capture.reconstruct_cameras`: every photo's 8-bit feature image
(:func:`feature_image`, :func:`write_feature_images`), SIFT extraction and verified matching
into a COLMAP database (:func:`extract_and_match`), incremental mapping that keeps the model
with the most registered images (:func:`run_sfm`), and what the database says of each image
(features, verified pairs: why one did not register, :func:`database_stats`) and of the
matches (:func:`read_matches`, for :mod:`relight.capture.track_triangulation`). This is the
module that drives pycolmap's pipeline; reading the model it makes into arrays is
:mod:`relight.capture.colmap_model`'s job.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from relight.core.imageio import image_size, read_image, tonemap_preview, write_png

log = logging.getLogger(__name__)

FLOAT_TYPES = ("half", "float", "double")
"""OIIO storage types of linear HDR files (tone-mapped before feature extraction)."""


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


def default_threads() -> int:
    """CPU threads for COLMAP: all but never more than 8."""
    return max(1, min(8, os.cpu_count() or 1))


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
