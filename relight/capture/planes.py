"""Planes of a point cloud: least-squares fits, repeated RANSAC, and polygons' support in them.

Step 1 and 2 of :mod:`relight.capture.room_polygons`: :func:`segment_planes` runs Open3D's
RANSAC ``segment_plane`` again and again on the points not yet explained, refits each plane by
least squares (:func:`fit_plane`) to its inliers and merges a plane that coincides with an
earlier one into it; :func:`orient_towards` turns a plane's normal towards the cameras that see
its points. :func:`plane_basis` and :func:`support_share` work inside one plane (2-D
coordinates, how much of a polygon the points cover). Lengths in metres.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

MERGE_ANGLE_DEG = 5.0
"""Two planes closer than this in angle (and within 2 inlier distances) are one plane."""


class GeometryError(ValueError):
    """The points do not give a usable geometry (too few, no planes, no room)."""


@dataclass(frozen=True)
class Plane:
    """A plane ``normal . x + offset = 0`` fitted to points.

    Attributes
    ----------
    normal : float64 (3,), unit
    offset : metres
    inliers : int64 (K,), indices into the point array it was fitted to
    rms_m : RMS distance of the inliers to the plane, metres
    """

    normal: np.ndarray
    offset: float
    inliers: np.ndarray
    rms_m: float

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) metres, positive on the side the normal points to."""
        return np.asarray(points) @ self.normal + self.offset

    def flipped(self) -> Plane:
        return Plane(-self.normal, -self.offset, self.inliers, self.rms_m)


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares plane of (K >= 3, 3) points: unit normal, offset, RMS residual (metres)."""
    centroid = points.mean(axis=0)
    _, sing, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[-1]
    return normal, float(-normal @ centroid), float(sing[-1] / math.sqrt(len(points)))


def _merge_into(planes: list[Plane], points: np.ndarray, plane: Plane, distance_m: float) -> None:
    """Append ``plane`` to ``planes``, or merge it into an earlier plane that it repeats
    (normals within :data:`MERGE_ANGLE_DEG`, centre within two inlier distances)."""
    for k, other in enumerate(planes):
        centre = points[plane.inliers].mean(axis=0)
        same_angle = abs(float(plane.normal @ other.normal)) > math.cos(
            math.radians(MERGE_ANGLE_DEG)
        )
        if same_angle and abs(other.signed_distance(centre)) < 2 * distance_m:
            merged = np.union1d(other.inliers, plane.inliers)
            n2, d2, rms2 = fit_plane(points[merged])
            planes[k] = Plane(n2, d2, merged, rms2)
            return
    planes.append(plane)


def segment_planes(
    points: np.ndarray,
    distance_m: float,
    min_points: int,
    *,
    max_planes: int = 12,
    rng: np.random.Generator,
    iterations: int = 2000,
) -> list[Plane]:
    """Planes of a point cloud by repeated RANSAC (Open3D ``segment_plane``), largest first.

    Parameters
    ----------
    points : float (N, 3), metres
    distance_m : inlier distance, metres
    min_points : stop when the best remaining plane has fewer inliers
    max_planes : stop after this many planes
    rng : seeds Open3D's RANSAC
    """
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    o3d.utility.random.seed(int(rng.integers(0, 2**31 - 1)))
    remaining = np.arange(len(points))
    planes: list[Plane] = []
    while len(planes) < max_planes and remaining.size >= max(min_points, 3):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[remaining]))
        _, found = cloud.segment_plane(distance_m, 3, iterations)
        if len(found) < min_points:
            break
        # Refit to the inliers, then take the refitted plane's inliers among the remaining
        normal, offset, _ = fit_plane(points[remaining[np.asarray(found)]])
        close = np.abs(points[remaining] @ normal + offset) < distance_m
        inliers = remaining[close]
        if inliers.size < min_points:
            break
        normal, offset, rms = fit_plane(points[inliers])
        remaining = remaining[~close]
        _merge_into(planes, points, Plane(normal, offset, inliers, rms), distance_m)
    log.info("%d planes from %d points (%d unexplained)", len(planes), len(points), remaining.size)
    return planes


def orient_towards(plane: Plane, points: np.ndarray, observers: np.ndarray) -> Plane:
    """The plane with its normal towards the cameras that see its inliers."""
    view = observers[plane.inliers] - points[plane.inliers]
    return plane if float(np.sum(view @ plane.normal)) >= 0 else plane.flipped()


# --------------------------------------------------------------------------------------------
# Inside one plane


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit u, v with u x v = normal (the plane's 2-D coordinates)."""
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    u = np.cross(helper, normal)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def support_share(polygon_2d: np.ndarray, points_2d: np.ndarray, cell_m: float) -> float:
    """Share of a convex polygon's grid cells (``cell_m``) that hold at least one point."""
    from matplotlib.path import Path as MplPath

    lo, hi = polygon_2d.min(axis=0), polygon_2d.max(axis=0)
    nx, ny = (np.maximum(1, np.ceil((hi - lo) / cell_m))).astype(int)
    if nx * ny > 4_000_000:
        cell_m = float(max(hi - lo)) / 2000
        nx, ny = (np.maximum(1, np.ceil((hi - lo) / cell_m))).astype(int)
    gx, gy = np.meshgrid(
        lo[0] + (np.arange(nx) + 0.5) * cell_m, lo[1] + (np.arange(ny) + 0.5) * cell_m
    )
    centres = np.stack([gx.ravel(), gy.ravel()], axis=1)
    inside = MplPath(polygon_2d).contains_points(centres)
    if not inside.any():
        return 0.0
    ij = np.floor((points_2d - lo) / cell_m).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
    occupied = np.zeros(ny * nx, bool)
    occupied[ij[ok, 1] * nx + ij[ok, 0]] = True
    return float((occupied & inside).sum() / inside.sum())
