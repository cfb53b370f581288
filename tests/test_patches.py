"""Tests of the patches: patch meshing, vertex interpolation, save/load."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from relight.core.artifacts.patches import PatchError, Patches, load_patches, save_patches
from relight.core.mesh_io import PolygonMesh, load_polygon_mesh
from relight.transport.patch_interpolation import interpolate_at, vertex_radiosity
from relight.transport.patch_split import make_patches
from relight.transport.raycast import RayCaster

AREA_RTOL = 1e-12  # per-polygon area: the grid cut is exact up to rounding
EDGE_RTOL = 1e-9  # patch edges may exceed the target by rounding only
NORMAL_TOL = 1e-12  # 1 - cos(angle) between a patch and its source face
TARGET_M = 0.25


@pytest.fixture(scope="module")
def room(example_room: Path) -> PolygonMesh:
    return load_polygon_mesh(example_room / "bundle/geometry/scene.obj")


@pytest.fixture(scope="module")
def room_patches(room: PolygonMesh) -> Patches:
    return make_patches(room, TARGET_M)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def max_edges(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    return np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2).max(axis=1)


def boundary_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total length of the edges used by exactly one triangle."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    once = unique[count == 1]
    return float(np.linalg.norm(vertices[once[:, 0]] - vertices[once[:, 1]], axis=1).sum())


def test_room_patches_keep_area_edges_and_normals(room: PolygonMesh, room_patches: Patches):
    p = room_patches
    n_poly = len(room.polygon_names)
    np.testing.assert_allclose(
        np.bincount(p.polygon, p.areas, minlength=n_poly),
        np.bincount(room.face_polygon, face_areas(room.vertices, room.faces), minlength=n_poly),
        rtol=AREA_RTOL,
    )
    np.testing.assert_allclose(p.areas, face_areas(p.vertices, p.triangles), rtol=1e-12)
    assert max_edges(p.vertices, p.triangles).max() <= TARGET_M * (1 + EDGE_RTOL)
    # Every patch faces the way the face it was cut from faces
    tri = room.vertices[room.faces[p.source_face]]
    n_src = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n_src /= np.linalg.norm(n_src, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", p.normals, n_src) > 1 - NORMAL_TOL)
    np.testing.assert_allclose(np.linalg.norm(p.normals, axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(p.polygon, room.face_polygon[p.source_face])
    np.testing.assert_allclose(p.centers, p.vertices[p.triangles].mean(axis=1))
    # Count: at least area / (largest triangle with edges <= target), at most 3x that
    lower = face_areas(room.vertices, room.faces).sum() / (math.sqrt(3) / 4 * TARGET_M**2)
    assert lower <= len(p) <= 3 * lower, (len(p), lower)
    assert p.dropped_zero_area == 0 and p.nonconforming_polygons == ()


def test_room_patches_are_conforming_and_polygons_separate(room: PolygonMesh, room_patches):
    p = room_patches
    assert np.all(p.vertex_polygon[p.triangles] == p.polygon[:, None])
    for k, name in enumerate(room.polygon_names):
        # No T-junctions: inside edges are shared, the boundary is the polygon's outline
        sel = room.face_polygon == k
        outline = boundary_length(room.vertices, room.faces[sel])
        assert boundary_length(p.vertices, p.triangles[p.polygon == k]) == pytest.approx(
            outline, rel=1e-12
        ), name
    # The floor (3.6 m x 4.2 m, two triangles): one (n+1) x (n+1) grid of vertices
    n = math.ceil(math.hypot(3.6, 4.2) / TARGET_M)
    floor = room.polygon_names.index("floor")
    assert (p.vertex_polygon == floor).sum() == (n + 1) ** 2
    # Polygons meeting at a crease have coincident vertices, never the same vertex:
    # the room corner at the origin is a vertex of the floor and two walls
    at_origin = np.flatnonzero(np.all(p.vertices == 0.0, axis=1))
    assert len(set(p.vertex_polygon[at_origin])) == len(at_origin) >= 3


def test_mixed_sizes_fall_back_to_per_triangle_grids():
    # One large triangle beside a fan of many small ones, all in one polygon
    small = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]
    vertices = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]
    faces = [[0, 1, 2]]
    for i in range(40):
        vertices += [[x + 20.0 + i, y, z] for x, y, z in small]
        faces.append([3 + 3 * i, 4 + 3 * i, 5 + 3 * i])
    mesh = PolygonMesh(
        np.asarray(vertices), np.asarray(faces), np.zeros(41, dtype=np.int64), ("floor",)
    )
    p = make_patches(mesh, 1.0)
    assert p.nonconforming_polygons == ("floor",)
    assert len(p) == 15**2 + 40  # the large one cut 15 x 15, the small ones kept
    assert max_edges(p.vertices, p.triangles).max() <= 1.0 * (1 + EDGE_RTOL)
    assert p.areas.sum() == pytest.approx(50.0 + 40 * 0.005, rel=AREA_RTOL)


def test_zero_area_faces_are_dropped_and_counted():
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0]])
    faces = np.array([[0, 1, 2], [1, 3, 4]])  # the second is collinear
    mesh = PolygonMesh(vertices, faces, np.array([0, 1]), ("good", "sliver"))
    p = make_patches(mesh, 0.5)
    assert p.dropped_zero_area == 16  # the sliver (longest edge 2 m) cut 4 x 4
    assert len(p) == 9 and np.all(p.areas > 0) and set(p.polygon) == {0}
    assert p.vertex_polygon.max() == 0  # its vertices went with it


def test_vertex_radiosity_and_interpolation(room_patches: Patches):
    p = room_patches
    rng = np.random.default_rng(3)
    # A constant stays constant; any field becomes a convex combination of its neighbours
    np.testing.assert_allclose(vertex_radiosity(p, np.full(len(p), 2.5)), 2.5, rtol=1e-12)
    b = rng.uniform(0.0, 1.0, (len(p), 3))
    bv = vertex_radiosity(p, b)
    assert bv.shape == (len(p.vertices), 3)
    lo = np.full(bv.shape, np.inf)
    hi = np.full(bv.shape, -np.inf)
    for j in range(3):
        np.minimum.at(lo, p.triangles[:, j], b)
        np.maximum.at(hi, p.triangles[:, j], b)
    assert np.all((bv >= lo - 1e-12) & (bv <= hi + 1e-12))
    # A hit's barycentrics applied to vertex positions give back the hit point
    caster = RayCaster(p.vertices, p.triangles)
    origins = np.tile([1.8, 2.1, 1.3], (500, 1))
    directions = rng.normal(size=(500, 3))
    hits = caster.intersect(origins, directions)
    assert hits.hit.all()
    at = interpolate_at(p, hits.prim_id, hits.u, hits.v, p.vertices)
    np.testing.assert_allclose(at, hits.points(origins, directions), atol=1e-5)
    scalar = interpolate_at(p, hits.prim_id[:3], hits.u[:3], hits.v[:3], p.vertices[:, 0])
    np.testing.assert_allclose(scalar, at[:3, 0])
    with pytest.raises(PatchError, match="misses"):
        interpolate_at(p, np.array([-1]), np.zeros(1), np.zeros(1), p.vertices)
    with pytest.raises(PatchError, match="patch_values"):
        vertex_radiosity(p, np.ones(len(p) + 1))


def test_save_and_load_round_trip(tmp_path: Path, room_patches: Patches):
    save_patches(room_patches, tmp_path / "patches")
    back = load_patches(tmp_path / "patches")
    assert isinstance(back.vertices, np.memmap) and not back.vertices.flags.writeable
    for name in ("vertices", "triangles", "centers", "normals", "areas", "polygon"):
        np.testing.assert_array_equal(getattr(back, name), getattr(room_patches, name))
    assert back.polygon_names == room_patches.polygon_names
    assert back.target_size_m == TARGET_M
    diff = back.vertex_adjacency() - room_patches.vertex_adjacency()
    assert abs(diff).max() == 0
    (tmp_path / "patches" / "areas.npy").write_bytes(b"broken")
    with pytest.raises(PatchError, match=r"areas\.npy"):
        load_patches(tmp_path / "patches")
    with pytest.raises(PatchError, match="patches.json"):
        load_patches(tmp_path / "nowhere")


def test_bad_targets_raise(room: PolygonMesh):
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(PatchError, match="target_size_m"):
            make_patches(room, bad)
    with pytest.raises(PatchError, match="max_patches=100"):
        make_patches(room, TARGET_M, max_patches=100)
