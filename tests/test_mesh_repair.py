"""Mesh repair (pymeshlab): a no-op on clean meshes, fixes a broken one, simplifies to a budget."""

from __future__ import annotations

import numpy as np
import pytest

from relight.core.mesh_repair import MeshRepairError, RepairOptions, repair_mesh

CUBE_VERTICES = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=np.float64,
)
CUBE_FACES = np.array(
    [
        [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
        [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
    ],
    dtype=np.int64,
)  # fmt: skip


def _triangles(vertices: np.ndarray, faces: np.ndarray) -> set[tuple]:
    """Each face as the tuple of its corner positions, rotated to start at the smallest (so
    that the winding counts but not which corner comes first)."""
    out = set()
    for face in faces:
        corners = [tuple(vertices[i]) for i in face]
        k = corners.index(min(corners))
        out.add(tuple(corners[k:] + corners[:k]))
    return out


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    v = vertices[faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6)


def test_clean_meshes_come_back_unchanged():
    open3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(0)
    cloud = open3d.geometry.PointCloud(open3d.utility.Vector3dVector(rng.normal(size=(300, 3))))
    hull, _ = cloud.compute_convex_hull()
    meshes = [
        (CUBE_VERTICES, CUBE_FACES),
        (np.asarray(hull.vertices), np.asarray(hull.triangles, dtype=np.int64)),
    ]
    for vertices, faces in meshes:
        for options in (RepairOptions(), RepairOptions(merge_distance=1e-6)):
            repaired = repair_mesh(vertices, faces, options)
            assert not repaired.report.changed
            assert repaired.vertices.dtype == np.float64 and repaired.faces.dtype == np.int64
            np.testing.assert_array_equal(repaired.vertices, vertices)
            np.testing.assert_array_equal(repaired.faces, faces)
    # A face budget above the face count changes nothing either
    repaired = repair_mesh(CUBE_VERTICES, CUBE_FACES, RepairOptions(max_faces=12))
    np.testing.assert_array_equal(repaired.faces, CUBE_FACES)


def test_broken_mesh_is_repaired():
    # The cube with: vertex 8 a duplicate of vertex 0, vertex 9 unreferenced, vertex 10 within
    # 1e-9 of vertex 1, vertex 11 on the edge 0-1; and faces that use the duplicate (a
    # duplicate face once merged), repeat a face (from another corner), repeat a vertex, or
    # have no area.
    vertices = np.vstack(
        [CUBE_VERTICES, CUBE_VERTICES[0], [5.0, 5.0, 5.0], CUBE_VERTICES[1] + 1e-9, [0.5, 0, 0]]
    )
    faces = np.vstack([CUBE_FACES, [[8, 3, 2], [1, 0, 2], [0, 1, 1], [0, 2, 10], [0, 11, 1]]])
    repaired = repair_mesh(vertices, faces, RepairOptions(merge_distance=1e-6))
    report = repaired.report
    print(f"\n{report}")
    assert (len(repaired.vertices), len(repaired.faces)) == (8, 12)
    assert _triangles(repaired.vertices, repaired.faces) == _triangles(CUBE_VERTICES, CUBE_FACES)
    assert report.changed and (report.vertices_in, report.faces_in) == (12, 17)
    assert report.merged_vertices == 2  # vertex 8 and vertex 10
    assert report.collapsed_faces == 1  # [0, 1, 1]
    assert report.duplicate_faces == 3  # [8, 3, 2], [1, 0, 2] and [0, 2, 10] once merged
    assert report.null_faces == 1  # [0, 11, 1]
    assert report.unreferenced_vertices == 2  # vertices 9 and 11
    assert (report.vertices_out, report.faces_out) == (8, 12)
    # Without merging close vertices, vertex 10 stays and so does its face
    exact = repair_mesh(vertices, faces)
    assert exact.report.merged_vertices == 1 and len(exact.faces) == 13


def test_simplification_keeps_the_shape_within_the_budget():
    trimesh = pytest.importorskip("trimesh")
    sphere = trimesh.creation.icosphere(subdivisions=4)  # 5120 faces, unit radius
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces, dtype=np.int64)
    repaired = repair_mesh(vertices, faces, RepairOptions(max_faces=500))
    radius = np.linalg.norm(repaired.vertices, axis=1)
    print(f"\n{repaired.report}; radius {radius.min():.4f} .. {radius.max():.4f}")
    assert len(repaired.faces) <= 500
    assert repaired.report.simplified_faces == len(faces) - len(repaired.faces)
    assert np.abs(radius - 1).max() < 0.05
    # still closed (every edge shared by two faces) and wound outward
    edges = np.sort(repaired.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()
    assert _signed_volume(repaired.vertices, repaired.faces) == pytest.approx(
        _signed_volume(vertices, faces), rel=0.05
    )


def test_bad_meshes_are_refused():
    with pytest.raises(MeshRepairError, match=r"vertices must be \(N, 3\)"):
        repair_mesh(np.zeros((4, 2)), CUBE_FACES[:1])
    with pytest.raises(MeshRepairError, match="face indices span"):
        repair_mesh(CUBE_VERTICES[:3], CUBE_FACES)
    with pytest.raises(MeshRepairError, match="non-finite"):
        repair_mesh(np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
    with pytest.raises(MeshRepairError, match="integer"):
        repair_mesh(CUBE_VERTICES, CUBE_FACES.astype(float))
