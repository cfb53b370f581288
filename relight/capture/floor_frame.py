"""Up: the floor of a metric point cloud, and the world frame that stands on it.

Step 4 of :mod:`relight.capture.reconstruct_cameras`. Among the RANSAC planes of the points
(:func:`relight.capture.planes.segment_planes`) whose normals lie within
:data:`FLOOR_MAX_TILT_DEG` of the cameras' mean "up" (minus their image y axes) and that have
the cameras above them, the lowest large one is the floor; :func:`floor_frame` returns the
rigid transform that puts it at z = 0 with +z up into the room and x along the largest wall's
normal (else the first camera's right axis), for
:func:`relight.capture.colmap_model.apply_similarity`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from relight.capture.colmap_model import Similarity
from relight.capture.planes import segment_planes

log = logging.getLogger(__name__)

FLOOR_MAX_TILT_DEG = 35.0
"""A floor's normal is at most this far from the cameras' mean up direction."""
WALL_MAX_TILT_DEG = 10.0
"""A wall's normal is within this of horizontal (used for the frame's x axis)."""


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
