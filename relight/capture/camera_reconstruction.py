"""Cameras from photographs: COLMAP structure from motion (pycolmap, CPU), metric scale, up.

The relighting method of Grosch, Mueller, Kresse 2003 starts from calibrated HDR photographs and
a polygon model of the room (their 3D model came from computer vision, "[Gu00]"). This module is
the camera half of that front end; :mod:`relight.capture.room_geometry` is the polygon half.

Steps (the ``reconstruct_cameras`` stage runs them in this order):

1. **Feature images.** Each linear HDR view is tone-mapped
(:func:`relight.core.imageio.tonemap_preview`),
   reduced to luminance and stretched between its 1st and 99th percentiles to 8 bits (SIFT's
   peak threshold is absolute, so low-contrast tone maps lose features). Extra LDR photos are
   used as their code values.
2. **Structure from motion.** SIFT features, exhaustive (or sequential) matching with geometric
   verification and incremental mapping, all by pycolmap on the CPU; the model with the most
   registered images wins. Images that did not register are listed with the likely reason
   (features found, verified image pairs).
3. **Metric scale** (:mod:`relight.capture.markers`): from ArUco markers of known size, or from a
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

Modules: :mod:`relight.capture.colmap_sfm` (steps 1-2: feature images, COLMAP, its database),
:mod:`relight.capture.colmap_model` (the model as arrays, similarities, writing it),
:mod:`relight.capture.floor_frame` (step 4) and :mod:`relight.capture.track_triangulation` (tracks
with fixed
cameras). This module is their index: every name stays importable from here.
"""

from __future__ import annotations

from relight.capture.colmap_model import (
    Similarity,
    apply_similarity,
    points_with_observers,
    project_points,
    view_cameras,
    view_observations,
    write_model,
)
from relight.capture.colmap_sfm import (
    FLOAT_TYPES,
    ImageStats,
    ReconstructionError,
    SfmOptions,
    SfmResult,
    database_stats,
    default_threads,
    extract_and_match,
    feature_image,
    quiet_colmap,
    read_matches,
    run_sfm,
    write_feature_images,
)
from relight.capture.floor_frame import (
    FLOOR_MAX_TILT_DEG,
    WALL_MAX_TILT_DEG,
    FloorFrame,
    floor_frame,
)
from relight.capture.track_triangulation import TriangulatedPoints, triangulate_tracks

__all__ = [
    "FLOAT_TYPES",
    "FLOOR_MAX_TILT_DEG",
    "WALL_MAX_TILT_DEG",
    "FloorFrame",
    "ImageStats",
    "ReconstructionError",
    "SfmOptions",
    "SfmResult",
    "Similarity",
    "TriangulatedPoints",
    "apply_similarity",
    "database_stats",
    "default_threads",
    "extract_and_match",
    "feature_image",
    "floor_frame",
    "points_with_observers",
    "project_points",
    "quiet_colmap",
    "read_matches",
    "run_sfm",
    "triangulate_tracks",
    "view_cameras",
    "view_observations",
    "write_feature_images",
    "write_model",
]
