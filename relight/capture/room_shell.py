"""The room's shell: the planes that bound it, the faces of their polytope, and their names.

Step 3 of :mod:`relight.capture.room_polygons`. A plane with (almost) every point on its camera
side bounds the room (:func:`split_shell`); the room is the intersection of those half-spaces
(scipy's ``HalfspaceIntersection``), closed where the planes close it, bounded by the points'
box elsewhere (open sides get no polygon and a note). Each shell plane's face of that polytope
is one polygon (:func:`shell_faces`): ``floor``, ``ceiling`` (by the up direction) and
``wall_0``, ``wall_1``, ... (by the azimuth of their normals; :func:`name_shell_faces`).
Lengths in metres; normals point into the room and rings run counter-clockwise seen from inside.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from relight.capture.planes import GeometryError, Plane, plane_basis, support_share

SHELL_OUTSIDE_SHARE = 0.02
"""A plane bounds the room when at most this share of all points lies behind it (beyond three
inlier distances)."""
FLOOR_TILT_DEG = 35.0
"""A shell plane whose normal is within this of up is a floor (of down, a ceiling)."""
BOX_MARGIN = 0.05
"""Open sides of the room are bounded by the points' box grown by this share of its size."""


@dataclass(frozen=True)
class ShellFace:
    """One shell plane's face of the room polytope.

    Attributes
    ----------
    plane : the shell plane, normal into the room
    ring : float64 (V, 3), the face's corners counter-clockwise seen from inside, metres
    support : share of the face's area within one support cell of the plane's inliers
    name : ``floor``, ``ceiling``, ``wall_i`` ... (empty until :func:`name_shell_faces`)
    """

    plane: Plane
    ring: np.ndarray
    support: float
    name: str = ""


def split_shell(
    planes: list[Plane], points: np.ndarray, distance_m: float
) -> tuple[list[Plane], list[Plane]]:
    """The planes that bound the room (few points behind them) and the others."""
    behind = [float(np.mean(p.signed_distance(points) < -3 * distance_m)) for p in planes]
    shell = [p for p, share in zip(planes, behind, strict=True) if share <= SHELL_OUTSIDE_SHARE]
    others = [p for p, share in zip(planes, behind, strict=True) if share > SHELL_OUTSIDE_SHARE]
    return shell, others


def _ccw_order(vertices_2d: np.ndarray) -> np.ndarray:
    """Indices ordering a convex polygon's vertices counter-clockwise."""
    centre = vertices_2d.mean(axis=0)
    return np.argsort(np.arctan2(vertices_2d[:, 1] - centre[1], vertices_2d[:, 0] - centre[0]))


def _distinct(points: np.ndarray, min_distance: float) -> np.ndarray:
    """The points, dropping each that lies within ``min_distance`` of an earlier one (where
    more than three planes meet, the polytope repeats a corner)."""
    kept: list[np.ndarray] = []
    for p in points:
        if all(np.linalg.norm(p - q) > min_distance for q in kept):
            kept.append(p)
    return np.array(kept).reshape(-1, 3)


def _chebyshev_centre(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the largest ball inside {x : A x + b <= 0} (rows of A unit)."""
    from scipy.optimize import linprog

    c = np.zeros(4)
    c[3] = -1.0
    result = linprog(
        c,
        A_ub=np.hstack([A, np.ones((len(A), 1))]),
        b_ub=-b,
        bounds=[(None, None)] * 3 + [(0, None)],
        method="highs",
    )
    if not result.success:
        raise GeometryError(f"room half-spaces have no interior ({result.message})")
    return result.x[:3], float(result.x[3])


def shell_faces(
    shell: list[Plane], points: np.ndarray, cell_m: float
) -> tuple[list[ShellFace], list[str]]:
    """Faces of the room polytope, one for each shell plane that bounds it (unnamed), and
    notes on the sides no plane closes."""
    from scipy.spatial import HalfspaceIntersection

    lo, hi = points.min(axis=0), points.max(axis=0)
    margin = BOX_MARGIN * (hi - lo) + 1e-3
    eye = np.eye(3)
    # Inside is normal . x + offset >= 0, i.e. -normal . x - offset <= 0
    A = [-p.normal for p in shell] + [-e for e in eye] + [e for e in eye]
    b = [-p.offset for p in shell] + list(lo - margin) + list(-(hi + margin))
    A, b = np.array(A), np.array(b)
    centre, radius = _chebyshev_centre(A, b)
    if radius < 1e-6:
        raise GeometryError("the room's planes enclose no volume")
    polytope = HalfspaceIntersection(np.hstack([A, b[:, None]]), centre)
    corners = polytope.intersections
    tol = 1e-6 * float(np.linalg.norm(hi - lo + 2 * margin))
    faces, notes = [], []
    box_names = ["-x", "-y", "-z", "+x", "+y", "+z"]
    for i in range(len(A)):
        on = np.abs(corners @ A[i] + b[i]) < tol
        if on.sum() < 3:
            continue
        if i >= len(shell):
            notes.append(f"room open towards {box_names[i - len(shell)]} (no plane closes it)")
            continue
        plane = shell[i]
        u, v = plane_basis(plane.normal)
        ring_3d = _distinct(corners[on], 1e3 * tol)
        if len(ring_3d) < 3:
            continue
        ring_2d = np.stack([ring_3d @ u, ring_3d @ v], axis=1)
        order = _ccw_order(ring_2d)
        inliers_2d = np.stack([points[plane.inliers] @ u, points[plane.inliers] @ v], axis=1)
        support = support_share(ring_2d[order], inliers_2d, cell_m)
        faces.append(ShellFace(plane, ring_3d[order], support))
    return faces, notes


def name_shell_faces(faces: list[ShellFace], up: np.ndarray) -> list[ShellFace]:
    """The faces named and ordered: floors (highest offset first), ceilings, then walls by
    the azimuth of their normals about ``up`` (unit (3,))."""
    cos_floor = math.cos(math.radians(FLOOR_TILT_DEG))
    floors = sorted(
        (f for f in faces if f.plane.normal @ up >= cos_floor), key=lambda f: -f.plane.offset
    )
    ceilings = [f for f in faces if f.plane.normal @ up <= -cos_floor]
    walls = [f for f in faces if abs(f.plane.normal @ up) < cos_floor]
    x_ref, _ = plane_basis(up)
    y_ref = np.cross(up, x_ref)
    walls.sort(
        key=lambda f: math.atan2(float(f.plane.normal @ y_ref), float(f.plane.normal @ x_ref))
    )
    named = []
    for prefix, group in (("floor", floors), ("ceiling", ceilings), ("wall", walls)):
        for k, face in enumerate(group):
            name = prefix if prefix != "wall" and k == 0 else f"{prefix}_{k}"
            named.append(dataclasses.replace(face, name=name))
    return named
