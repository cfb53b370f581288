"""Geometry reconstruction: planar polygons of the Mitsuba-rendered room, and its parts.

The room of ``tests/multiview_scene.py`` (4 x 3 x 2.5 m, floor at z = 0) is reconstructed
twice: from its true cameras (a bundle that gives ``cameras`` but no geometry) and from the
cameras the camera stage reconstructs (metric scale from a measured distance, floor found).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from relight.capture.planes import GeometryError, segment_planes
from relight.capture.room_polygons import reconstruct_polygons
from relight.core.cameras import load_cameras
from relight.core.mesh_io import load_polygon_mesh
from relight.core.mesh_repair import RepairOptions
from relight.pipeline.stage import StageContext, StageFailure, registered_stages
from tests.multiview_scene import (
    distance_scale,
    make_scene,
    run_camera_stage,
    stage_inputs,
    umeyama,
    write_colmap_text,
)
from tests.test_reconstruct_cameras import DISTANCE_PIXELS

PLANE_TOL_M = 0.02  # every room face within 2 cm of its reconstructed plane
COVERAGE_MIN = 0.99  # a closed room explains every pixel of every view
POINT_MEDIAN_TOL_M = 0.01  # median distance of the points to the mesh
ROOM_NAMES = {"floor", "ceiling", "wall_0", "wall_1", "wall_2", "wall_3"}


@pytest.fixture(scope="session")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.getbasetemp() / "multiview_room")


def _run_geometry(scene, cameras, root, **params):
    import relight.dag  # noqa: F401
    from relight.capture.reconstruct_geometry import (
        ReconstructGeometryParams,
        reconstruct_geometry,
    )

    inputs = stage_inputs(root, scene, None)
    inputs = {"hdr": inputs["hdr"], "views": inputs["views"], "cameras": cameras}
    (root / "geometry").mkdir()
    spec = registered_stages()["reconstruct_geometry"]
    ctx = StageContext(
        spec, ReconstructGeometryParams(**params), inputs, {"geometry.source": root / "geometry"}
    )
    reconstruct_geometry(ctx)
    return load_polygon_mesh(root / "geometry" / "mesh.ply"), ctx.figures


@pytest.fixture(scope="module")
def from_true_cameras(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("geometry_true")
    return _run_geometry(scene, write_colmap_text(scene, root / "cameras"), root)


@pytest.fixture(scope="module")
def from_reconstructed_cameras(scene, tmp_path_factory):
    scale = distance_scale(scene, "view0", DISTANCE_PIXELS)
    cameras, _ = run_camera_stage(scene, scale, tmp_path_factory.getbasetemp() / "recon_distance")
    root = tmp_path_factory.mktemp("geometry_recon")
    mesh, figures = _run_geometry(scene, cameras, root)
    return mesh, figures, load_cameras(cameras)


def _plane_errors(scene, mesh, world_from_mesh=lambda x: x) -> dict[str, float]:
    """For every true face: the largest distance of its corners to the plane of the polygon
    whose normal is closest to the face's, and that polygon's name."""
    errors = {}
    for face in scene.faces:
        best = None
        for k, name in enumerate(mesh.polygon_names):
            tri = world_from_mesh(mesh.vertices[mesh.faces[mesh.face_polygon == k]].reshape(-1, 3))
            if len(tri) < 3:
                continue
            n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
            n /= np.linalg.norm(n)
            if best is None or n @ face.normal > best[0]:
                best = (float(n @ face.normal), name, n, tri[0])
        cos, name, n, p0 = best
        errors[face.name] = (name, float(np.abs((face.corners - p0) @ n).max()), cos)
    return errors


def test_true_cameras_give_the_closed_room(scene, from_true_cameras):
    mesh, figures = from_true_cameras
    errors = _plane_errors(scene, mesh)
    print(f"\npolygons {figures['polygons']}")
    print(f"face -> polygon, corner distance m, normal cosine: {errors}")
    print(
        f"points {figures['points']} (dense {figures['dense_points']}), distance median "
        f"{figures['point_distance_median_m'] * 1000:.1f} mm, p90 "
        f"{figures['point_distance_p90_m'] * 1000:.1f} mm; coverage {figures['view_coverage']}"
    )
    assert ROOM_NAMES <= set(mesh.polygon_names)
    assert figures["closed_room"] is True
    assert {errors["floor"][0], errors["ceiling"][0]} == {"floor", "ceiling"}
    assert errors["floor"][0] == "floor"
    assert all(e[1] < PLANE_TOL_M and e[2] > math.cos(math.radians(2)) for e in errors.values())
    assert figures["min_view_coverage"] >= COVERAGE_MIN
    assert figures["point_distance_median_m"] < POINT_MEDIAN_TOL_M


def test_reconstructed_cameras_give_the_room_in_metres(scene, from_reconstructed_cameras):
    mesh, figures, cams = from_reconstructed_cameras
    names = sorted(scene.views)
    recon = np.array([cams[n].center_in_world for n in names])
    truth = np.array([scene.cameras[n].center_in_world for n in names])
    _, R, t, residuals = umeyama(recon, truth, with_scale=False)  # rigid: the scale is metric
    errors = _plane_errors(scene, mesh, lambda x: x @ R.T + t)
    print(f"\nrigid alignment residual max {residuals.max() * 1000:.1f} mm")
    print(f"face -> polygon, corner distance m, normal cosine: {errors}")
    assert ROOM_NAMES <= set(mesh.polygon_names)
    assert errors["floor"][0] == "floor" and errors["ceiling"][0] == "ceiling"
    assert all(e[1] < PLANE_TOL_M for e in errors.values())
    # The camera stage put the floor at z = 0: the floor polygon lies there without alignment
    floor = mesh.vertices[mesh.faces[mesh.face_polygon == mesh.polygon_index("floor")]]
    assert np.abs(floor[..., 2]).max() < PLANE_TOL_M
    assert figures["min_view_coverage"] >= COVERAGE_MIN


def test_cameras_without_a_view_are_refused(scene, tmp_path):
    cameras = write_colmap_text(scene, tmp_path / "cameras")
    lines = (cameras / "images.txt").read_text().splitlines()
    (cameras / "images.txt").write_text("\n".join(lines[:-2]) + "\n")  # drop the last view
    with pytest.raises(StageFailure, match="no image for views"):
        _run_geometry(scene, cameras, tmp_path)


# --------------------------------------------------------------------------------------------
# The parts, on synthetic point clouds


def _box_points(rng, size=(4.0, 3.0, 2.5), per_face=600, noise=0.004):
    X, Y, Z = size
    faces = [
        lambda u, v: np.column_stack([u * X, v * Y, np.zeros_like(u)]),
        lambda u, v: np.column_stack([u * X, v * Y, np.full_like(u, Z)]),
        lambda u, v: np.column_stack([np.zeros_like(u), u * Y, v * Z]),
        lambda u, v: np.column_stack([np.full_like(u, X), u * Y, v * Z]),
        lambda u, v: np.column_stack([u * X, np.zeros_like(u), v * Z]),
        lambda u, v: np.column_stack([u * X, np.full_like(u, Y), v * Z]),
    ]
    pts = np.concatenate([f(rng.uniform(size=per_face), rng.uniform(size=per_face)) for f in faces])
    return pts + rng.normal(0, noise, pts.shape)


def _room_with_table_and_ball(rng):
    """Points of the box room, a table top at 0.8 m (a surface) and a ball of 0.3 m radius
    (an object), and their observers."""
    room = _box_points(rng)
    table = np.column_stack(
        [rng.uniform(1.0, 2.0, 400), rng.uniform(1.0, 1.8, 400), np.full(400, 0.8)]
    )
    ball = rng.normal(size=(400, 3))
    ball = ball / np.linalg.norm(ball, axis=1, keepdims=True) * 0.3 + [3.0, 2.0, 1.5]
    points = np.concatenate([room, table, ball])
    return points, np.broadcast_to([2.0, 1.5, 1.4], points.shape)


def test_box_with_table_and_object():
    rng = np.random.default_rng(4)
    points, observers = _room_with_table_and_ball(rng)
    result = reconstruct_polygons(
        points, observers, np.array([0, 0, 1.0]), distance_m=0.02, min_points=100, rng=rng
    )
    names = set(result.mesh.polygon_names)
    assert ROOM_NAMES | {"surface_0", "object_0"} == names
    assert result.closed
    by_name = {p.name: p for p in result.polygons}
    assert by_name["floor"].normal @ [0, 0, 1] > 0.999  # into the room
    assert by_name["ceiling"].normal @ [0, 0, -1] > 0.999
    assert by_name["floor"].area_m2 == pytest.approx(12.0, rel=0.02)
    assert by_name["surface_0"].area_m2 == pytest.approx(0.8, rel=0.1)
    assert by_name["surface_0"].normal @ [0, 0, 1] > 0.999  # towards the observers above it
    hull = by_name["object_0"].vertices
    assert np.linalg.norm(hull.mean(axis=0) - [3.0, 2.0, 1.5]) < 0.05
    # every triangle faces its polygon's front: room faces inwards, object hull outwards
    for poly in result.polygons:
        tri = poly.vertices[poly.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        if poly.normal is not None:
            assert (n @ poly.normal > 0).all(), poly.name
        else:
            assert (np.einsum("ij,ij->i", n, tri.mean(axis=1) - hull.mean(axis=0)) > 0).all()


def test_object_meshes_are_cleaned_and_simplified():
    """The object's convex hull is a clean mesh (the repair changes nothing); with a face
    budget it is simplified to it, still around the ball and wound outward."""
    up = np.array([0, 0, 1.0])
    for options, budget in (
        (RepairOptions(merge_distance=1e-6), None),
        (RepairOptions(max_faces=100), 100),
    ):
        rng = np.random.default_rng(4)
        points, observers = _room_with_table_and_ball(rng)
        result = reconstruct_polygons(
            points, observers, up, distance_m=0.02, min_points=100, rng=rng, repair=options
        )
        ball = {p.name: p for p in result.polygons}["object_0"]
        print(f"\n{ball.repair}")
        assert ball.repair is not None and ball.repair.faces_out == len(ball.faces)
        if budget is None:
            assert not ball.repair.changed
        else:
            assert ball.repair.simplified_faces > 0 and len(ball.faces) <= budget
        assert np.linalg.norm(ball.vertices.mean(axis=0) - [3.0, 2.0, 1.5]) < 0.05
        tri = ball.vertices[ball.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        assert (np.einsum("ij,ij->i", n, tri.mean(axis=1) - [3.0, 2.0, 1.5]) > 0).all()


def test_open_room_is_reported_and_too_few_points_refused():
    rng = np.random.default_rng(5)
    room = _box_points(rng)
    no_ceiling = room[np.abs(room[:, 2] - 2.5) > 0.05]
    observers = np.broadcast_to([2.0, 1.5, 1.4], no_ceiling.shape)
    result = reconstruct_polygons(
        no_ceiling, observers, np.array([0, 0, 1.0]), distance_m=0.02, min_points=100, rng=rng
    )
    assert "ceiling" not in result.mesh.polygon_names and not result.closed
    assert any("+z" in note for note in result.notes)
    with pytest.raises(GeometryError, match="too few"):
        reconstruct_polygons(
            room[:50],
            observers[:50],
            np.array([0, 0, 1.0]),
            distance_m=0.02,
            min_points=100,
            rng=rng,
        )


def test_segment_planes_is_deterministic_and_exact():
    rng = np.random.default_rng(6)
    pts = _box_points(rng, noise=0.0)
    a = segment_planes(pts, 0.01, 100, rng=np.random.default_rng(1))
    b = segment_planes(pts, 0.01, 100, rng=np.random.default_rng(1))
    assert len(a) == 6
    assert all(np.array_equal(p.inliers, q.inliers) for p, q in zip(a, b, strict=True))
    # Exact points: each plane is a face of the box (its inliers also take the points of the
    # neighbouring faces within the inlier distance of the shared edges, hence a small tilt)
    for plane in a:
        axis = int(np.argmax(np.abs(plane.normal)))
        assert abs(plane.normal[axis]) > math.cos(math.radians(0.5))
        assert (
            min(abs(plane.offset), *(abs(abs(plane.offset) - e) for e in (4.0, 3.0, 2.5))) < 0.005
        )
        assert plane.rms_m < 0.01
