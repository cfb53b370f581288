"""Planar polygons of a room from reconstructed points: RANSAC planes, a closed room, objects.

Grosch, Mueller, Kresse 2003 work on a scene of *polygons* (surfaces of one diffuse reflectance,
27 of them in their Fig. 7 scene, reconstructed "using computer vision techniques").
:func:`reconstruct_polygons` turns a cloud of triangulated points into such polygons:

1. **Planes** (:func:`relight.capture.planes.segment_planes`): repeated RANSAC, each plane
   refitted by least squares, repeats merged.
2. **Orientation**: each plane's normal is turned towards the cameras that see its points.
3. **Room shell** (:mod:`relight.capture.room_shell`): the planes that bound the room, the faces
   of their polytope: ``floor``, ``ceiling``, ``wall_0``, ``wall_1``, ...
4. **Surfaces**: the other planes (a table top, a box side) become the convex hulls of their
   inlier clusters in the plane: ``surface_0``, ...
5. **Objects**: clusters of the remaining points away from the shell become their convex hulls
   (Open3D): ``object_0``, ..., cleaned by :func:`relight.core.mesh_repair.repair_mesh`
   (duplicate vertices and faces, zero-area faces; optionally simplified to a face budget).

How well the result explains the photos and the points is
:mod:`relight.capture.geometry_checks`' job. Lengths in metres (the reconstruction's scaled
frame); normals are unit vectors pointing into the room / towards the viewer, and faces wind
counter-clockwise seen from that side.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from relight.capture.planes import (
    GeometryError,
    Plane,
    orient_towards,
    plane_basis,
    segment_planes,
    support_share,
)
from relight.capture.room_shell import name_shell_faces, shell_faces, split_shell
from relight.core.mesh_io import PolygonMesh
from relight.core.mesh_repair import RepairOptions, RepairReport, repair_mesh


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
    repair : what the mesh repair changed (objects; None when it did not run)
    """

    name: str
    kind: str
    vertices: np.ndarray
    faces: np.ndarray
    points: int
    rms_m: float
    support: float | None
    normal: np.ndarray | None = None
    repair: RepairReport | None = None

    @property
    def area_m2(self) -> float:
        v = self.vertices[self.faces]
        return float(
            0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
        )


@dataclass
class GeometryResult:
    """Polygons reconstructed from points, as a mesh and as a list with their figures."""

    mesh: PolygonMesh
    polygons: list[Polygon]
    closed: bool
    notes: list[str] = field(default_factory=list)


def _fan(n: int) -> np.ndarray:
    """(n - 2, 3) int64 fan triangles of a convex n-gon."""
    return np.array([[0, i, i + 1] for i in range(1, n - 1)], dtype=np.int64).reshape(-1, 3)


def _planar_polygon(
    name: str, kind: str, plane: Plane, ring: np.ndarray, points: int, support: float
) -> Polygon:
    """A convex polygon of ``plane`` with corners ``ring`` (V, 3), fanned into triangles."""
    return Polygon(name, kind, ring, _fan(len(ring)), points, plane.rms_m, support, plane.normal)


def _clusters(points: np.ndarray, eps_m: float, min_points: int) -> Iterator[np.ndarray]:
    """The DBSCAN clusters (Open3D, 8 neighbours) of ``points`` with ``min_points`` or more."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(cloud.cluster_dbscan(eps_m, 8))
    for label in range(labels.max() + 1 if labels.size else 0):
        member = points[labels == label]
        if len(member) >= min_points:
            yield member


def _surface_rings(
    plane: Plane, points: np.ndarray, cluster_eps_m: float, min_points: int, cell_m: float
) -> list[tuple[np.ndarray, int, float]]:
    """Convex hulls (V, 3) of the plane's inlier clusters, with their point counts and support."""
    from scipy.spatial import ConvexHull, QhullError

    u, v = plane_basis(plane.normal)
    out = []
    for member in _clusters(points[plane.inliers], cluster_eps_m, min_points):
        flat = member - np.outer(member @ plane.normal + plane.offset, plane.normal)
        flat_2d = np.stack([flat @ u, flat @ v], axis=1)
        try:
            hull = ConvexHull(flat_2d)
        except QhullError:
            continue
        ring_2d = flat_2d[hull.vertices]  # counter-clockwise in (u, v) for 2-D hulls
        out.append((flat[hull.vertices], len(member), support_share(ring_2d, flat_2d, cell_m)))
    return out


def _object_hulls(
    points: np.ndarray, distance_m: float, cluster_eps_m: float, min_points: int
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Convex hulls (vertices, outward faces, points) of non-flat clusters of ``points``."""
    import open3d as o3d

    if len(points) < min_points:
        return []
    out = []
    for member in _clusters(points, cluster_eps_m, min_points):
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


def _object_polygons(
    points: np.ndarray,
    planes: list[Plane],
    shell: list[Plane],
    distance_m: float,
    min_points: int,
    cell_m: float,
    repair: RepairOptions | None,
) -> list[Polygon]:
    """Hulls of the point clusters no plane explains (nor lies near a shell plane), each
    mesh cleaned by :func:`relight.core.mesh_repair.repair_mesh` unless ``repair`` is None."""
    explained = np.zeros(len(points), bool)
    for plane in planes:
        explained[plane.inliers] = True
    for plane in shell:
        explained |= np.abs(plane.signed_distance(points)) < 3 * distance_m
    polygons = []
    hulls = _object_hulls(points[~explained], distance_m, 2 * cell_m, min_points)
    for k, (verts, tris, count) in enumerate(hulls):
        report = None
        if repair is not None:
            repaired = repair_mesh(verts, tris, repair)
            verts, tris, report = repaired.vertices, repaired.faces, repaired.report
        polygons.append(
            Polygon(f"object_{k}", "object", verts, tris, count, 0.0, None, None, report)
        )
    return polygons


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
    repair: RepairOptions | None = None,
) -> GeometryResult:
    """Named polygons of a room from its points (see the module docstring).

    Parameters
    ----------
    points : float (N, 3), metres
    observers : float (N, 3), mean centre of the cameras that see each point, metres
    up : (3,) unit vector, the world's up (to name floor and ceiling)
    distance_m : plane inlier distance, metres
    min_points : smallest plane, surface cluster or object, points
    cell_m : grid cell of the support figure, metres; surface and object clusters link
        points within twice this
    objects : mesh the clusters of points off every plane as objects
    repair : how to clean the object meshes (None: the convex hulls as they are)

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
    shell, others = split_shell(planes, points, distance_m)
    polygons: list[Polygon] = []
    notes: list[str] = []
    closed = False
    if shell:
        faces, notes = shell_faces(shell, points, cell_m)
        closed = not notes
        for face in name_shell_faces(faces, up):
            count = int(face.plane.inliers.size)
            polygons.append(
                _planar_polygon(face.name, "room", face.plane, face.ring, count, face.support)
            )
    for plane in others:
        for ring, count, support in _surface_rings(plane, points, 2 * cell_m, min_points, cell_m):
            name = f"surface_{sum(p.kind == 'surface' for p in polygons)}"
            polygons.append(_planar_polygon(name, "surface", plane, ring, count, support))
    if objects:
        polygons += _object_polygons(points, planes, shell, distance_m, min_points, cell_m, repair)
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
