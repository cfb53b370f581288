"""Tests of stages.patch_radiosity: patch means of HDR photographs by primary rays.

A synthetic closed room whose photographs are made by casting the same primary rays and
painting each polygon a constant radiance (optionally textured): every seen patch must report
its polygon's radiance, patches behind an occluder or outside the view must be unseen, pixels
at polygon borders dropped, back faces never averaged. Then the shared example room.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest

from relight.core.cameras import ViewCamera, load_cameras
from relight.core.imageio import read_image
from relight.core.mesh_io import PolygonMesh, load_polygon_mesh
from relight.inverse.patch_measurement import (
    PatchRadiosityError,
    ViewImage,
    load_patch_radiosity,
    measure_patch_radiosity,
    save_patch_radiosity,
)
from relight.transport.patch_split import make_patches
from relight.transport.raycast import RayCaster

logger = logging.getLogger(__name__)

EXACT_RTOL = 1e-6  # float32 image values averaged in float64
TEXTURE_RTOL = 0.02  # a +-20 % checker texture averages out to this over a patch
PATCH_M = 0.5


def quad(c0, c1, c2, c3, inward_normal):
    """Two triangles of a planar quad, oriented along ``inward_normal``."""
    v = np.array([c0, c1, c2, c3], dtype=np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    n = np.cross(v[1] - v[0], v[2] - v[0])
    if n @ np.asarray(inward_normal, float) < 0:
        f = f[:, ::-1]
    return v, f


def room_mesh(size=(3.0, 3.5, 2.5), boxes=(), flip=()) -> PolygonMesh:
    """An axis-aligned room (inward normals) with boxes (outward normals, no bottom).

    ``flip`` names polygons whose triangles are turned the wrong way round."""
    X, Y, Z = size
    parts = [
        ("floor", quad((0, 0, 0), (X, 0, 0), (X, Y, 0), (0, Y, 0), (0, 0, 1))),
        ("ceiling", quad((0, 0, Z), (X, 0, Z), (X, Y, Z), (0, Y, Z), (0, 0, -1))),
        ("left_wall", quad((0, 0, 0), (0, Y, 0), (0, Y, Z), (0, 0, Z), (1, 0, 0))),
        ("right_wall", quad((X, 0, 0), (X, Y, 0), (X, Y, Z), (X, 0, Z), (-1, 0, 0))),
        ("front_wall", quad((0, 0, 0), (X, 0, 0), (X, 0, Z), (0, 0, Z), (0, 1, 0))),
        ("back_wall", quad((0, Y, 0), (X, Y, 0), (X, Y, Z), (0, Y, Z), (0, -1, 0))),
    ]
    for name, lo, hi in boxes:
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        parts += [
            (
                f"{name}_top",
                quad((x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1), (0, 0, 1)),
            ),
            (
                f"{name}_front",
                quad((x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1), (0, -1, 0)),
            ),
            (
                f"{name}_back",
                quad((x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1), (0, 1, 0)),
            ),
            (
                f"{name}_left",
                quad((x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1), (-1, 0, 0)),
            ),
            (
                f"{name}_right",
                quad((x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1), (1, 0, 0)),
            ),
        ]
    vertices, faces, poly = [], [], []
    for k, (name, (v, f)) in enumerate(parts):
        if name in flip:
            f = f[:, ::-1]
        faces.append(f + sum(len(x) for x in vertices))
        vertices.append(v)
        poly.append(np.full(len(f), k))
    return PolygonMesh(
        np.vstack(vertices),
        np.vstack(faces).astype(np.int64),
        np.concatenate(poly).astype(np.int64),
        tuple(n for n, _ in parts),
    )


def look_at_camera(name, position, target, width=96, height=72, fov_deg=80.0) -> ViewCamera:
    """A PINHOLE camera at ``position`` looking at ``target`` (z up in the world)."""
    z = np.asarray(target, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world (x right, y down, z forward)
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return ViewCamera(
        name,
        "PINHOLE",
        width,
        height,
        np.array([f, f, width / 2, height / 2]),
        R,
        -R @ np.asarray(position, float),
    )


def paint(cam: ViewCamera, mesh: PolygonMesh, radiance: np.ndarray, texture: float = 0.0):
    """The photograph of a room whose polygon k shows ``radiance[k]`` (checker-textured by
    +-``texture`` in 5 cm squares), by primary rays.

    The checker is painted on each surface: its squares count along the two world axes in the
    (axis-aligned) polygon's plane only. The axis along the normal is left out because every
    polygon of these rooms lies on a multiple of 5 cm, where ``floor`` of that coordinate is
    decided by the sign of the hit point's float32 round-off: the texture would be chosen by
    the ray caster's last bits (Embree 2 and 4 differ in 13 % of the pixels) instead of the
    surface, and need not average out."""
    o, d = cam.pixel_rays(cam.pixel_centers())
    hits = RayCaster(mesh.vertices, mesh.faces).intersect(o, d)
    img = radiance[mesh.face_polygon[hits.prim_id]]
    if texture:
        square = np.floor(hits.points(o, d) / 0.05).astype(int)
        corners = mesh.vertices[mesh.faces[hits.prim_id]]
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        square[np.arange(len(square)), np.abs(normal).argmax(axis=1)] = 0
        checker = (square.sum(axis=1) % 2) * 2 - 1
        img = img * (1 + texture * checker)[:, None]
    return img.reshape(cam.height, cam.width, 3).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    mesh = room_mesh(boxes=[("box", (1.2, 1.8, 0.0), (1.8, 2.4, 0.6))])
    patches = make_patches(mesh, PATCH_M)
    radiance = np.random.default_rng(0).uniform(0.05, 1.0, (len(mesh.polygon_names), 3))
    cam = look_at_camera("view0", (0.3, 0.3, 1.6), (2.0, 3.0, 0.4))
    return mesh, patches, radiance, cam


def test_constant_polygons_give_their_radiance_and_pi_B(scene):
    mesh, patches, radiance, cam = scene
    r = measure_patch_radiosity(patches, [ViewImage("view0", cam, paint(cam, mesh, radiance))])
    seen = r.seen
    assert seen.any() and not seen.all()
    truth = radiance[patches.polygon[seen]]
    np.testing.assert_allclose(r.L_mean[seen], truth, rtol=EXACT_RTOL)
    np.testing.assert_allclose(r.B[seen], math.pi * truth, rtol=EXACT_RTOL)
    assert np.all(r.B[~seen] == 0) and np.all(r.pixel_count[~seen] == 0)
    assert np.all(r.pixel_count[seen] >= 4) and np.all(r.view_count[seen] == 1)
    # Pixels at polygon borders (and only those) are dropped
    assert r.figures["near_edge"] > 0 and r.figures["back_facing"] == 0
    dropped = sum(r.figures[k] for k in ("near_edge", "grazing", "below_min_pixels", "missed"))
    assert r.figures["kept"] + dropped == 96 * 72
    # The polygons behind the camera are unseen
    assert "front_wall" in r.figures["unseen_polygons"]
    assert "box_back" in r.figures["unseen_polygons"]
    # Footprints lie on their own patch's plane
    for i in np.flatnonzero(seen)[:50]:
        pts = r.points_of(i)
        assert 1 <= len(pts) <= 64
        dist = (pts - patches.centers[i]) @ patches.normals[i]
        assert np.abs(dist).max() < 1e-4


def test_occluded_patches_are_not_averaged(scene):
    """The wall behind the box shows only wall radiance, however bright the box."""
    mesh, patches, radiance, cam = scene
    bright = radiance.copy()
    for k, n in enumerate(mesh.polygon_names):
        if n.startswith("box"):
            bright[k] = 1000.0
    r = measure_patch_radiosity(patches, [ViewImage("view0", cam, paint(cam, mesh, bright))])
    walls = r.seen & ~np.isin(
        patches.polygon, [k for k, n in enumerate(mesh.polygon_names) if n.startswith("box")]
    )
    np.testing.assert_allclose(r.L_mean[walls], bright[patches.polygon[walls]], rtol=EXACT_RTOL)


def test_texture_averages_out_and_reports_spread(scene):
    mesh, patches, radiance, cam = scene
    img = paint(cam, mesh, radiance, texture=0.2)
    r = measure_patch_radiosity(patches, [ViewImage("view0", cam, img)])
    big = r.pixel_count >= 30
    rel = np.abs(r.L_mean[big] / radiance[patches.polygon[big]] - 1)
    logger.info("textured: median %.4f, max %.4f relative error", np.median(rel), rel.max())
    assert np.median(rel) < TEXTURE_RTOL
    spread = r.L_spread[big] / radiance[patches.polygon[big]]
    assert np.all((spread > 0.1) & (spread < 0.25))  # +-20 % checker: std ~0.2
    np.testing.assert_allclose(
        r.L_stderr, r.L_spread / np.sqrt(np.maximum(r.pixel_count, 1))[:, None]
    )


def test_two_views_pool_and_agree(scene):
    mesh, patches, radiance, cam = scene
    cam2 = look_at_camera("view1", (2.7, 0.4, 1.5), (1.0, 3.0, 0.5))
    views = [ViewImage(c.name, c, paint(c, mesh, radiance)) for c in (cam, cam2)]
    r = measure_patch_radiosity(patches, views)
    both = r.view_count == 2
    assert both.sum() > 10
    assert np.all(r.view_spread[both] < 1e-6 * r.L_mean[both].max())  # Lambertian: they agree
    single = measure_patch_radiosity(patches, views[:1])
    assert r.seen.sum() > single.seen.sum()
    assert r.view_L_mean.shape == (2, len(patches), 3)


def test_back_faces_are_counted_not_averaged():
    mesh = room_mesh(flip=("back_wall",))
    patches = make_patches(mesh, PATCH_M)
    cam = look_at_camera("v", (1.5, 0.3, 1.3), (1.5, 3.5, 1.2))
    radiance = np.full((len(mesh.polygon_names), 3), 0.5)
    r = measure_patch_radiosity(patches, [ViewImage("v", cam, paint(cam, mesh, radiance))])
    assert r.figures["back_facing"] > 0
    assert "back_wall" in r.figures["unseen_polygons"]


def test_bad_input_is_a_clear_error(scene):
    mesh, patches, radiance, cam = scene
    img = paint(cam, mesh, radiance)
    with pytest.raises(PatchRadiosityError, match="view 'view0'.*camera is 96 x 72"):
        measure_patch_radiosity(patches, [ViewImage("view0", cam, img[:-1])])
    bad = img.copy()
    bad[3, 5, 1] = np.nan
    with pytest.raises(PatchRadiosityError, match=r"view 'view0'.*u=5.5, v=3.5"):
        measure_patch_radiosity(patches, [ViewImage("view0", cam, bad)])
    with pytest.raises(PatchRadiosityError, match="no views"):
        measure_patch_radiosity(patches, [])
    with pytest.raises(PatchRadiosityError, match="min_pixels"):
        measure_patch_radiosity(patches, [ViewImage("view0", cam, img)], min_pixels=0)


def test_save_load_round_trip(scene, tmp_path: Path):
    mesh, patches, radiance, cam = scene
    r = measure_patch_radiosity(patches, [ViewImage("view0", cam, paint(cam, mesh, radiance))])
    save_patch_radiosity(r, tmp_path / "pr")
    back = load_patch_radiosity(tmp_path / "pr")
    for name in ("B", "L_stderr", "seen", "point_offsets", "points", "view_L_mean"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
    assert back.view_names == ("view0",) and back.figures["kept"] == r.figures["kept"]


def test_example_room(example_room: Path):
    """The Mitsuba photo: the six visible polygons seen, noise averaged to well under 1 %."""
    mesh = load_polygon_mesh(example_room / "bundle/geometry/scene.obj")
    patches = make_patches(mesh, PATCH_M)
    cam = load_cameras(example_room / "bundle/cameras")["view0"]
    img = read_image(example_room / "bundle/photos/view0.exr", rgb=True)
    r = measure_patch_radiosity(patches, [ViewImage("view0", cam, img)])
    logger.info("example room: %s", r.figures)
    assert set(r.figures["seen_polygons"]) == {
        "floor",
        "right_wall",
        "back_wall",
        "box_top",
        "box_front",
        "box_left",
    }
    rel = r.L_stderr[r.seen] / r.L_mean[r.seen]
    assert np.median(rel) < 0.01
    assert r.figures["missed"] == 0
