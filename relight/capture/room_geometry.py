"""Planar polygons of a room from reconstructed points: RANSAC planes, a closed room, objects.

Grosch, Mueller, Kresse 2003 work on a scene of *polygons* (surfaces of one diffuse reflectance,
27 of them in their Fig. 7 scene, reconstructed "using computer vision techniques"). This module
turns a cloud of triangulated points into such polygons:

1. **Planes** (:func:`segment_planes`): Open3D's RANSAC ``segment_plane`` again and again on the
   points not yet explained, each plane refitted by least squares to its inliers; a plane
   that coincides with an earlier one is merged into it.
2. **Orientation**: each plane's normal is turned towards the cameras that see its points.
3. **Room shell**: a plane with (almost) every point on its camera side bounds the room; the
   room is the intersection of those half-spaces (scipy's ``HalfspaceIntersection``), closed
   where the planes close it, bounded by the points' box elsewhere (open sides get no polygon).
   Each shell plane's face of that polytope is one polygon: ``floor``, ``ceiling`` (by the up
   direction) and ``wall_0``, ``wall_1``, ... (by the azimuth of their normals).
4. **Surfaces**: the other planes (a table top, a box side) become the convex hulls of their
   inlier clusters in the plane: ``surface_0``, ...
5. **Objects**: clusters of the remaining points away from the shell become their convex hulls
   (Open3D): ``object_0``, ...

:func:`view_coverage` and :func:`point_distances` say how well the result explains the photos
(the share of each view's pixels whose ray hits the mesh) and the points (distances to it).
Lengths in metres (the reconstruction's scaled frame); normals are unit vectors pointing into the
room / towards the viewer, and faces wind counter-clockwise seen from that side.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.mesh_io import PolygonMesh

log = logging.getLogger(__name__)

MERGE_ANGLE_DEG = 5.0
"""Two planes closer than this in angle (and within 2 inlier distances) are one plane."""
SHELL_OUTSIDE_SHARE = 0.02
"""A plane bounds the room when at most this share of all points lies behind it (beyond three
inlier distances)."""
FLOOR_TILT_DEG = 35.0
"""A shell plane whose normal is within this of up is a floor (of down, a ceiling)."""
BOX_MARGIN = 0.05
"""Open sides of the room are bounded by the points' box grown by this share of its size."""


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
        # Merge into an earlier plane that it repeats
        for k, other in enumerate(planes):
            centre = points[inliers].mean(axis=0)
            same_angle = abs(float(normal @ other.normal)) > math.cos(math.radians(MERGE_ANGLE_DEG))
            if same_angle and abs(other.signed_distance(centre)) < 2 * distance_m:
                merged = np.union1d(other.inliers, inliers)
                n2, d2, rms2 = fit_plane(points[merged])
                planes[k] = Plane(n2, d2, merged, rms2)
                break
        else:
            planes.append(Plane(normal, offset, inliers, rms))
    log.info("%d planes from %d points (%d unexplained)", len(planes), len(points), remaining.size)
    return planes


def orient_towards(plane: Plane, points: np.ndarray, observers: np.ndarray) -> Plane:
    """The plane with its normal towards the cameras that see its inliers."""
    view = observers[plane.inliers] - points[plane.inliers]
    return plane if float(np.sum(view @ plane.normal)) >= 0 else plane.flipped()


# --------------------------------------------------------------------------------------------
# Polygons


@dataclass(frozen=True)
class Polygon:
    """One named polygon: its triangles and where it came from.

    Attributes
    ----------
    name : ``floor``, ``ceiling``, ``wall_i``, ``surface_i`` or ``object_i``
    kind : ``room``, ``surface`` or ``object``
    vertices : float64 (V, 3), metres
    faces : int64 (F, 3), indices into ``vertices``, counter-clockwise seen from the front
    points : supporting points
    rms_m : their RMS distance to the plane (objects: to nothing, NaN is never used: 0)
    support : share of the polygon's area within one support cell of a supporting point
        (None for objects)
    normal : unit normal (None for objects)
    """

    name: str
    kind: str
    vertices: np.ndarray
    faces: np.ndarray
    points: int
    rms_m: float
    support: float | None
    normal: np.ndarray | None = None

    @property
    def area_m2(self) -> float:
        v = self.vertices[self.faces]
        return float(
            0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
        )


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit u, v with u x v = normal."""
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    u = np.cross(helper, normal)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def _ccw_order(vertices_2d: np.ndarray) -> np.ndarray:
    """Indices ordering a convex polygon's vertices counter-clockwise."""
    centre = vertices_2d.mean(axis=0)
    return np.argsort(np.arctan2(vertices_2d[:, 1] - centre[1], vertices_2d[:, 0] - centre[0]))


def _fan(n: int) -> np.ndarray:
    """(n - 2, 3) int64 fan triangles of a convex n-gon."""
    return np.array([[0, i, i + 1] for i in range(1, n - 1)], dtype=np.int64).reshape(-1, 3)


def _support(polygon_2d: np.ndarray, points_2d: np.ndarray, cell_m: float) -> float:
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


def room_polygons(
    shell: list[Plane], points: np.ndarray, cell_m: float
) -> tuple[list[tuple[Plane, np.ndarray, float]], list[str]]:
    """Faces of the room polytope: for each shell plane that bounds it, the (V, 3) polygon
    vertices counter-clockwise seen from inside, and its support. Also notes on open sides."""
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
        u, v = _plane_basis(plane.normal)
        ring_3d = _distinct(corners[on], 1e3 * tol)
        if len(ring_3d) < 3:
            continue
        ring_2d = np.stack([ring_3d @ u, ring_3d @ v], axis=1)
        order = _ccw_order(ring_2d)
        inliers_2d = np.stack([points[plane.inliers] @ u, points[plane.inliers] @ v], axis=1)
        faces.append((plane, ring_3d[order], _support(ring_2d[order], inliers_2d, cell_m)))
    return faces, notes


def _surface_polygons(
    plane: Plane, points: np.ndarray, cluster_eps_m: float, min_points: int, cell_m: float
) -> list[tuple[np.ndarray, int, float]]:
    """Convex hulls (V, 3) of the plane's inlier clusters, with their point counts and support."""
    import open3d as o3d
    from scipy.spatial import ConvexHull, QhullError

    pts = points[plane.inliers]
    u, v = _plane_basis(plane.normal)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    labels = np.asarray(cloud.cluster_dbscan(cluster_eps_m, 8))
    out = []
    for label in range(labels.max() + 1 if labels.size else 0):
        member = pts[labels == label]
        if len(member) < min_points:
            continue
        flat = member - np.outer(member @ plane.normal + plane.offset, plane.normal)
        flat_2d = np.stack([flat @ u, flat @ v], axis=1)
        try:
            hull = ConvexHull(flat_2d)
        except QhullError:
            continue
        ring_2d = flat_2d[hull.vertices]  # counter-clockwise in (u, v) for 2-D hulls
        out.append((flat[hull.vertices], len(member), _support(ring_2d, flat_2d, cell_m)))
    return out


def _object_hulls(
    points: np.ndarray, distance_m: float, cluster_eps_m: float, min_points: int
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Convex hulls (vertices, outward faces, points) of non-flat clusters of ``points``."""
    import open3d as o3d

    if len(points) < min_points:
        return []
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(cloud.cluster_dbscan(cluster_eps_m, 8))
    out = []
    for label in range(labels.max() + 1 if labels.size else 0):
        member = points[labels == label]
        if len(member) < min_points:
            continue
        spread = np.linalg.svd(member - member.mean(axis=0), compute_uv=False) / math.sqrt(
            len(member)
        )
        if spread[-1] < 2 * distance_m:  # flat: a plane RANSAC missed, not an object
            continue
        sub = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(member))
        hull, _ = sub.compute_convex_hull()
        verts, tris = np.asarray(hull.vertices), np.asarray(hull.triangles, dtype=np.int64)
        # Wind every triangle outward (away from the cluster centre)
        tri = verts[tris]
        outward = np.einsum(
            "ij,ij->i",
            np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
            tri.mean(axis=1) - member.mean(axis=0),
        )
        tris[outward < 0] = tris[outward < 0][:, [0, 2, 1]]
        out.append((verts, tris, len(member)))
    return out


@dataclass
class GeometryResult:
    """Polygons reconstructed from points, as a mesh and as a list with their figures."""

    mesh: PolygonMesh
    polygons: list[Polygon]
    closed: bool
    notes: list[str] = field(default_factory=list)


def reconstruct_polygons(
    points: np.ndarray,
    observers: np.ndarray,
    up: np.ndarray,
    *,
    distance_m: float,
    min_points: int,
    rng: np.random.Generator,
    max_planes: int = 12,
    cell_m: float = 0.25,
    objects: bool = True,
) -> GeometryResult:
    """Named polygons of a room from its points (see the module docstring).

    Parameters
    ----------
    points : float (N, 3), metres
    observers : float (N, 3), mean centre of the cameras that see each point, metres
    up : (3,) unit vector, the world's up (to name floor and ceiling)
    distance_m : plane inlier distance, metres
    min_points : smallest plane, surface cluster or object, points
    cell_m : grid cell of the support figure, metres

    Raises
    ------
    GeometryError
        Too few points, or no plane.
    """
    points = np.asarray(points, np.float64)
    if len(points) < max(3 * min_points, 30):
        raise GeometryError(f"only {len(points)} points: too few to find the room's planes")
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    planes = [
        orient_towards(p, points, observers)
        for p in segment_planes(points, distance_m, min_points, max_planes=max_planes, rng=rng)
    ]
    if not planes:
        raise GeometryError(f"no plane of {min_points} points within {distance_m} m found")
    behind = [float(np.mean(p.signed_distance(points) < -3 * distance_m)) for p in planes]
    shell = [p for p, share in zip(planes, behind, strict=True) if share <= SHELL_OUTSIDE_SHARE]
    others = [p for p, share in zip(planes, behind, strict=True) if share > SHELL_OUTSIDE_SHARE]
    polygons: list[Polygon] = []
    notes: list[str] = []
    closed = False
    if shell:
        faces, notes = room_polygons(shell, points, cell_m)
        closed = not notes
        cos_floor = math.cos(math.radians(FLOOR_TILT_DEG))
        floors = sorted(
            (f for f in faces if f[0].normal @ up >= cos_floor), key=lambda f: -f[0].offset
        )
        ceilings = [f for f in faces if f[0].normal @ up <= -cos_floor]
        walls = [f for f in faces if abs(f[0].normal @ up) < cos_floor]
        x_ref, _ = _plane_basis(up)
        y_ref = np.cross(up, x_ref)
        walls.sort(key=lambda f: math.atan2(float(f[0].normal @ y_ref), float(f[0].normal @ x_ref)))
        for prefix, group in (("floor", floors), ("ceiling", ceilings), ("wall", walls)):
            for k, (plane, ring, support) in enumerate(group):
                name = prefix if prefix != "wall" and k == 0 else f"{prefix}_{k}"
                polygons.append(
                    Polygon(
                        name,
                        "room",
                        ring,
                        _fan(len(ring)),
                        int(plane.inliers.size),
                        plane.rms_m,
                        support,
                        plane.normal,
                    )
                )
    for plane in others:
        for ring, count, support in _surface_polygons(
            plane, points, 2 * cell_m, min_points, cell_m
        ):
            name = f"surface_{sum(p.kind == 'surface' for p in polygons)}"
            polygons.append(
                Polygon(
                    name,
                    "surface",
                    ring,
                    _fan(len(ring)),
                    count,
                    plane.rms_m,
                    support,
                    plane.normal,
                )
            )
    if objects:
        explained = np.zeros(len(points), bool)
        for plane in planes:
            explained[plane.inliers] = True
        for plane in shell:
            explained |= np.abs(plane.signed_distance(points)) < 3 * distance_m
        for verts, tris, count in _object_hulls(
            points[~explained], distance_m, 2 * cell_m, min_points
        ):
            name = f"object_{sum(p.kind == 'object' for p in polygons)}"
            polygons.append(Polygon(name, "object", verts, tris, count, 0.0, None))
    if not polygons:
        raise GeometryError("planes were found but none became a polygon")
    return GeometryResult(polygon_mesh(polygons), polygons, closed, notes)


def polygon_mesh(polygons: list[Polygon]) -> PolygonMesh:
    """One :class:`PolygonMesh` of the polygons, each with its own vertices."""
    vertices, faces, owner, offset = [], [], [], 0
    for k, polygon in enumerate(polygons):
        vertices.append(polygon.vertices)
        faces.append(polygon.faces + offset)
        owner.append(np.full(len(polygon.faces), k, np.int64))
        offset += len(polygon.vertices)
    return PolygonMesh(
        vertices=np.concatenate(vertices).astype(np.float64),
        faces=np.concatenate(faces).astype(np.int64),
        face_polygon=np.concatenate(owner),
        polygon_names=tuple(p.name for p in polygons),
    )


# --------------------------------------------------------------------------------------------
# How well the mesh explains the photos and the points


def view_coverage(
    mesh: PolygonMesh, cameras: Mapping[str, ViewCamera], stride_px: int = 4
) -> dict[str, float]:
    """Share of each view's pixels (every ``stride_px``-th row and column) whose ray hits."""
    from relight.transport.raycast import RayCaster

    caster = RayCaster(mesh.vertices, mesh.faces)
    shares = {}
    for name, cam in cameras.items():
        u = np.arange(stride_px / 2, cam.width, stride_px)
        v = np.arange(stride_px / 2, cam.height, stride_px)
        uu, vv = np.meshgrid(u, v)
        origins, dirs = cam.pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1))
        shares[name] = float(np.isfinite(caster.intersect(origins, dirs).t).mean())
    return shares


def point_distances(mesh: PolygonMesh, points: np.ndarray) -> dict[str, float]:
    """Unsigned distances of points to the mesh: median, 90th percentile, max (metres)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(mesh.faces.astype(np.uint32)),
    )
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()
    return {
        "median_m": float(np.median(d)),
        "p90_m": float(np.percentile(d, 90)),
        "max_m": float(d.max()),
        "points": int(len(d)),
    }
