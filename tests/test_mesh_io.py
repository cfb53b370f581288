"""Tests of stages.mesh_io: named polygons from OBJ, PLY and glTF, and what is refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from relight.core.mesh_io import (
    MeshFormatError,
    PolygonMesh,
    load_polygon_mesh,
    load_polygon_mesh_with_report,
    write_polygon_ply,
)

ROOM_POLYGONS = (
    "floor",
    "ceiling",
    "left_wall",
    "right_wall",
    "back_wall",
    "front_wall",
    "box_top",
    "box_front",
    "box_back",
    "box_left",
    "box_right",
)

OBJ_TWO_GROUPS = """\
g floor
v 0 0 0
v 2 0 0
v 2 3 0
v 0 3 0
f 1 2 3
f 1 3 4
g wall
v 0 0 0
v 0 3 0
v 0 3 2
f 5 6 7
g floor
v 2 3 0
v 4 3 0
v 4 0 0
f 8 9 10
"""


def polygon_areas(mesh: PolygonMesh) -> np.ndarray:
    tri = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return np.bincount(mesh.face_polygon, weights=area, minlength=len(mesh.polygon_names))


def test_example_room_obj_has_one_polygon_per_group(example_room: Path):
    mesh, report = load_polygon_mesh_with_report(example_room / "bundle/geometry/scene.obj")
    assert mesh.polygon_names == ROOM_POLYGONS  # all 11 groups, in file order
    assert len(mesh.faces) == 22 and report.degenerate_faces_dropped == 0
    areas = dict(zip(mesh.polygon_names, polygon_areas(mesh), strict=True))
    # The floor is 3.6 m x 4.2 m, the walls 2.6 m high (scene.obj's coordinates)
    assert areas["floor"] == pytest.approx(3.6 * 4.2, rel=1e-12)
    assert areas["left_wall"] == pytest.approx(4.2 * 2.6, rel=1e-12)
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64


def test_obj_groups_repeated_merge_and_vertices_are_per_polygon(tmp_path: Path):
    path = tmp_path / "scene.obj"
    path.write_text(OBJ_TWO_GROUPS)
    mesh = load_polygon_mesh(path)
    assert mesh.polygon_names == ("floor", "wall")
    np.testing.assert_array_equal(np.bincount(mesh.face_polygon), [3, 1])
    np.testing.assert_allclose(polygon_areas(mesh), [6.0 + 3.0, 3.0])
    # No vertex is shared between the two polygons
    floor_vertices = set(mesh.faces[mesh.face_polygon == 0].ravel())
    wall_vertices = set(mesh.faces[mesh.face_polygon == 1].ravel())
    assert not floor_vertices & wall_vertices


def test_ply_round_trip_keeps_names_and_polygons(tmp_path: Path, example_room: Path):
    mesh = load_polygon_mesh(example_room / "bundle/geometry/scene.obj")
    odd = mesh.polygon_names[:-1] + ("box, right side (über)",)  # commas, spaces, non-ASCII
    renamed = PolygonMesh(mesh.vertices, mesh.faces, mesh.face_polygon, odd)
    path = tmp_path / "geometry.ply"
    write_polygon_ply(renamed, path)
    back = load_polygon_mesh(path)
    assert back.polygon_names == odd
    np.testing.assert_array_equal(back.vertices, mesh.vertices)  # doubles: exact
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.face_polygon, mesh.face_polygon)
    # trimesh reads the same file, face property included
    raw = trimesh.load(path, process=False).metadata["_ply_raw"]["face"]["data"]
    np.testing.assert_array_equal(raw["polygon"], mesh.face_polygon)


def test_ply_without_names_or_polygon_property(tmp_path: Path):
    path = tmp_path / "quads.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
        "property int polygon\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 0\n"
        "4 0 1 2 3 1\n3 1 4 2 0\n"
    )
    mesh, report = load_polygon_mesh_with_report(path)
    assert mesh.polygon_names == ("polygon_0", "polygon_1")
    np.testing.assert_allclose(polygon_areas(mesh), [0.5, 1.0])  # the quad became 2 triangles
    assert any("polygon_0" in note for note in report.notes)
    plain = trimesh.creation.box()
    plain.export(tmp_path / "plain.ply")
    mesh = load_polygon_mesh(tmp_path / "plain.ply")
    assert mesh.polygon_names == ("plain",) and len(mesh.faces) == 12


def test_gltf_mesh_names_are_polygons(tmp_path: Path):
    scene = trimesh.Scene()
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    shift = trimesh.transformations.translation_matrix([5.0, 0.0, 0.0])
    scene.add_geometry(box, geom_name="table", node_name="t0", transform=shift)
    scene.add_geometry(trimesh.creation.icosphere(1), geom_name="ball", node_name="b0")
    scene.add_geometry(box.copy(), geom_name="table2", node_name="t1")
    scene.export(tmp_path / "scene.gltf")
    # Give the second box mesh the same name: the same polygon, however trimesh names it
    header = json.loads((tmp_path / "scene.gltf").read_text())
    header["meshes"][2]["name"] = "table"
    (tmp_path / "scene.gltf").write_text(json.dumps(header))
    mesh = load_polygon_mesh(tmp_path / "scene.gltf")
    assert mesh.polygon_names == ("table", "ball")
    np.testing.assert_array_equal(np.bincount(mesh.face_polygon), [24, 80])
    table = mesh.vertices[np.unique(mesh.faces[mesh.face_polygon == 0])]
    assert table[:, 0].max() == pytest.approx(5.5)  # the node transform was applied
    np.testing.assert_allclose(polygon_areas(mesh)[0], 2 * 2 * (2 + 3 + 6))
    scene.export(tmp_path / "scene.glb")
    assert load_polygon_mesh(tmp_path / "scene.glb").polygon_names == ("table", "ball", "table2")


def test_degenerate_faces_are_dropped_and_counted(tmp_path: Path):
    path = tmp_path / "scene.obj"
    path.write_text(OBJ_TWO_GROUPS + "g sliver\nf 1 2 2\nf 1 2 1\ng wall\nf 1 2 2\n")
    mesh, report = load_polygon_mesh_with_report(path)
    assert report.degenerate_faces_dropped == 3
    assert report.empty_polygons == ("sliver",)
    assert mesh.polygon_names == ("floor", "wall") and len(mesh.faces) == 4


def test_refused_inputs(tmp_path: Path):
    def write(name: str, text: str) -> Path:
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        return path

    with pytest.raises(MeshFormatError, match=r"scene\.stl.*unknown mesh extension"):
        load_polygon_mesh(write("scene.stl", "solid x\nendsolid x\n"))
    with pytest.raises(MeshFormatError, match="no faces"):
        load_polygon_mesh(write("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"))
    with pytest.raises(MeshFormatError, match="non-finite"):
        load_polygon_mesh(write("nan.obj", "g a\nv 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n"))
    with pytest.raises(MeshFormatError, match=r"mtllib '\.\./secret\.mtl' refers outside"):
        load_polygon_mesh(write("bundle/geometry/a.obj", "mtllib ../secret.mtl\n" + OBJ_TWO_GROUPS))
    with pytest.raises(MeshFormatError, match="mtllib '/etc/x.mtl'"):
        load_polygon_mesh(write("bundle/b.obj", "mtllib /etc/x.mtl\n" + OBJ_TWO_GROUPS))
    inside = write("bundle/c.obj", "mtllib c.mtl\n" + OBJ_TWO_GROUPS)
    assert load_polygon_mesh(inside).polygon_names == ("floor", "wall")  # inside is fine
    with pytest.raises(MeshFormatError, match="exceed the limit of 3"):
        load_polygon_mesh(inside, max_faces=3)
    with pytest.raises(MeshFormatError, match="no such file"):
        load_polygon_mesh(tmp_path / "missing.ply")

    (tmp_path / "g").mkdir()
    trimesh.creation.box().export(tmp_path / "g" / "box.gltf")
    header = json.loads((tmp_path / "g" / "box.gltf").read_text())
    header["buffers"][0]["uri"] = "../../outside.bin"
    (tmp_path / "g" / "box.gltf").write_text(json.dumps(header))
    with pytest.raises(MeshFormatError, match=r"box\.gltf: buffers uri '\.\./\.\./outside"):
        load_polygon_mesh(tmp_path / "g" / "box.gltf")
    header["buffers"][0]["uri"] = "http://example.invalid/x.bin"
    (tmp_path / "g" / "box.gltf").write_text(json.dumps(header))
    with pytest.raises(MeshFormatError, match="refers outside"):
        load_polygon_mesh(tmp_path / "g" / "box.gltf")
    with pytest.raises(MeshFormatError, match="glTF"):
        load_polygon_mesh(write("fake.glb", "not a glb at all, just text"))
