"""Tests of relight.insertion's shafts: Haines-Wallace shafts and the pixel-shaft hierarchy.

The hierarchy is checked against a brute-force pass over every pixel of the example room:
a pixel's direct light can change only if one of its shadow rays to the light's box meets the
object, and no such pixel may be missing from the hierarchy's answer.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from relight.core.cameras import load_cameras
from relight.core.mesh_io import load_polygon_mesh
from relight.insertion.scene_free import scene_free_pixels
from relight.insertion.shaft_hierarchy import build_hierarchy
from relight.insertion.shaft_query import query_hierarchy
from relight.insertion.shafts import ShaftError, boxes_outside, make_shafts, triangles_outside
from relight.transport.raycast import RayCaster, offset_origins

RAY_OFFSET_M = 1e-4  # shadow-ray origins leave the surface by this much
MAX_CANDIDATE_RATIO = 2.0  # candidates / truly affected pixels, summed over placements
TINY_M = 1e-9  # half-size of the box around a point that must lie in a shaft


def random_boxes(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    lo = rng.uniform(-2.0, 2.0, (n, 3))
    return lo, lo + rng.uniform(0.0, 1.5, (n, 3)) * (rng.random((n, 3)) > 0.1)


def test_hull_points_are_inside_and_corners_outside():
    rng = np.random.default_rng(3)
    a_lo, a_hi = random_boxes(rng, 400)
    b_lo, b_hi = random_boxes(rng, 400)
    shafts = make_shafts(a_lo, a_hi, b_lo, b_hi)
    # Points on segments between the two boxes are never culled
    for _ in range(5):
        a = rng.uniform(a_lo, a_hi)
        b = rng.uniform(b_lo, b_hi)
        x = a + rng.random((400, 1)) * (b - a)
        out = boxes_outside(shafts, x - TINY_M, x + TINY_M)
        assert not np.diagonal(out).any()
    # Some corner of the union box lies off the hull: the planes cull there
    corners = np.stack(
        [
            np.where([(k >> c) & 1 for c in range(3)], shafts.box_max, shafts.box_min)
            for k in range(8)
        ],
        axis=1,
    )  # (N, 8, 3)
    culled = np.array(
        [
            boxes_outside(shafts.take([i]), corners[i] - TINY_M, corners[i] + TINY_M)[0].any()
            for i in range(len(shafts))
        ]
    )
    assert culled.mean() > 0.5
    assert (shafts.plane_count[culled] > 0).all()


def test_plane_count_of_known_configurations():
    unit = np.zeros(3), np.ones(3)
    # B beside A on one axis: the union box is the hull, no planes
    s = make_shafts(*unit, np.array([3.0, 0, 0]), np.array([4.0, 1, 1]))
    assert s.plane_count[0] == 0
    # B offset on x and y: an extruded hexagon, two planes; the off-hull corner is culled
    s = make_shafts(*unit, np.array([3.0, 2, 0]), np.array([4.0, 3, 1]))
    assert s.plane_count[0] == 2
    assert boxes_outside(s, np.array([0.0, 2.9, 0.4]), np.array([0.1, 3.0, 0.6]))[0, 0]
    assert not boxes_outside(s, np.array([1.9, 1.4, 0.4]), np.array([2.1, 1.6, 0.6]))[0, 0]
    # B offset on all three axes: planes in all three axis pairs
    s = make_shafts(*unit, np.array([3.0, 2, 5]), np.array([4.0, 3, 6]))
    assert s.plane_count[0] == 6


def test_triangles_outside_is_conservative():
    rng = np.random.default_rng(5)
    a_lo, a_hi = random_boxes(rng, 50)
    shafts = make_shafts(a_lo, a_hi, np.array([0.0, 0, 4]), np.array([0.5, 0.5, 4.2]))
    tri = rng.uniform(-3, 4.5, (300, 3, 3))
    out = triangles_outside(shafts, tri)
    assert 0.2 < out.mean() < 0.98  # both answers occur
    # A triangle with a point inside the shaft is never outside
    w = rng.dirichlet(np.ones(3), 300)
    p = np.einsum("tk,tkc->tc", w, tri)
    inside_point = ~boxes_outside(shafts, p - TINY_M, p + TINY_M)  # (50, 300)
    assert inside_point.any()
    assert not (out & inside_point).any()


def test_bad_boxes_raise():
    with pytest.raises(ShaftError, match="min > max"):
        make_shafts(np.ones((1, 3)), np.zeros((1, 3)), np.zeros(3), np.ones(3))
    with pytest.raises(ShaftError, match="finite"):
        make_shafts(np.full((1, 3), np.nan), np.ones((1, 3)), np.zeros(3), np.ones(3))
    with pytest.raises(ShaftError, match="block_size"):
        build_hierarchy(np.zeros((4, 4, 3)), np.ones((4, 4), bool), np.zeros(3), None, block_size=0)


@pytest.fixture(scope="module")
def room_view(example_room):
    """Per-pixel visible points and normals of the example room's view0."""
    bundle = example_room / "bundle"
    cam = load_cameras(bundle / "cameras")["view0"]
    mesh = load_polygon_mesh(bundle / "geometry" / "scene.obj")
    scene = RayCaster(mesh.vertices, mesh.faces)
    o, d = cam.pixel_rays(cam.pixel_centers(1))
    hits = scene.intersect(o, d)
    normals = scene.face_normals[np.maximum(hits.prim_id, 0)]
    normals[np.einsum("ij,ij->i", normals, d) > 0] *= -1
    points = np.where(hits.hit[:, None], hits.points(o, d), 0.0)
    return cam, scene, points, normals, hits.hit


def brute_force(scene, obj, points, normals, samples):
    """Per point: does some shadow ray to a light sample meet the object, and meet it where
    the scene leaves the ray free (the pixel's direct light changes)?"""
    origins = offset_origins(points, normals, RAY_OFFSET_M)
    touched = np.zeros(len(points), bool)
    changed = np.zeros(len(points), bool)
    for s in samples:
        d = s - origins
        dist = np.linalg.norm(d, axis=1)
        blocked = obj.occluded(origins, d, 0.0, dist)
        touched |= blocked
        changed |= blocked & ~scene.occluded(origins, d, 0.0, dist - RAY_OFFSET_M)
    return touched, changed


def test_hierarchy_misses_no_pixel_of_random_placements(room_view):
    cam, scene, points, normals, hit = room_view
    rng = np.random.default_rng(7)
    light = np.array([1.2, 2.4, 2.45])
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    idx = np.flatnonzero(hit)
    total_changed = total_candidates = 0
    shafts_tested = []
    for extent, n_place in ((np.array([0.02, 0.02, 0.02]), 4), (np.array([0.5, 0.4, 0.1]), 3)):
        hierarchy = build_hierarchy(
            points.reshape(cam.height, cam.width, 3),
            hit.reshape(cam.height, cam.width),
            light,
            extent,
            block_size=8,
            pad_m=2 * RAY_OFFSET_M,
        )
        # Light samples: a jittered 3 x 3 x 2 grid and the box's 8 corners
        cells = np.stack(np.meshgrid(np.arange(3), np.arange(3), np.arange(2), indexing="ij"), -1)
        grid = (cells.reshape(-1, 3) + rng.random((18, 3))) / [3, 3, 2]
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        samples = np.concatenate([light + (grid - 0.5) * extent, light + signs * extent / 2])
        for _ in range(n_place):
            # A sphere somewhere between the light and the floor, so it casts a shadow
            t = rng.uniform(0.2, 0.8)
            centre = light + t * (rng.uniform([0.3, 0.3, 0.0], [3.3, 3.9, 0.0]) - light)
            radius = rng.uniform(0.05, 0.4)
            verts = sphere.vertices * radius + centre
            obj = RayCaster(verts, sphere.faces)
            touched, changed = brute_force(scene, obj, points[idx], normals[idx], samples)
            q = query_hierarchy(hierarchy, verts.min(0), verts.max(0), verts[sphere.faces])
            cand = q.mask.ravel()[idx]
            assert not (touched & ~cand).any(), f"missed pixels: sphere {centre}, r={radius}"
            assert not q.mask.ravel()[~hit].any()  # pixels that see nothing are never returned
            total_changed += int(changed.sum())
            total_candidates += int(cand.sum())
            shafts_tested.append(q.shafts_tested)
    assert total_changed > 2000  # the placements do shadow the view
    assert total_candidates <= MAX_CANDIDATE_RATIO * total_changed
    # Far fewer shafts tested than pixels in the image
    assert max(shafts_tested) < hit.sum() / 4


def test_object_far_from_every_shaft_costs_one_test(room_view):
    cam, _, points, _, hit = room_view
    hierarchy = build_hierarchy(
        points.reshape(cam.height, cam.width, 3),
        hit.reshape(cam.height, cam.width),
        np.array([1.2, 2.4, 2.45]),
        np.full(3, 0.02),
    )
    q = query_hierarchy(hierarchy, np.array([10.0, 10, 10]), np.array([11.0, 11, 11]))
    assert q.pixels == 0 and q.shafts_tested == 1


def test_kept_level_shafts_are_the_node_shafts(room_view):
    """The node shafts a hierarchy keeps after its first query are those of its node boxes,
    and a second query (indexing the kept shafts) returns the same pixels."""
    cam, _, points, _, hit = room_view
    h = build_hierarchy(
        points.reshape(cam.height, cam.width, 3),
        hit.reshape(cam.height, cam.width),
        np.array([1.2, 2.4, 2.45]),
        np.full(3, 0.05),
    )
    lo, hi = np.array([1.0, 1.8, 0.4]), np.array([1.5, 2.3, 0.9])
    first = query_hierarchy(h, lo, hi)
    again = query_hierarchy(h, lo, hi)
    assert first.pixels > 100 and np.array_equal(first.mask, again.mask)
    for k in range(1, h.levels):
        live = np.flatnonzero((h.level_min[k][..., 0] <= h.level_max[k][..., 0]).ravel())
        kept = h.level_shafts(k).take(live)
        fresh = make_shafts(
            h.level_min[k].reshape(-1, 3)[live],
            h.level_max[k].reshape(-1, 3)[live],
            h.light_min,
            h.light_max,
        )
        for name in ("box_min", "box_max", "normal", "offset"):
            np.testing.assert_array_equal(getattr(kept, name), getattr(fresh, name))


@pytest.mark.parametrize("extent", [(0.02, 0.02, 0.02), (0.6, 0.5, 0.1)])
def test_scene_free_pixels_have_no_blocked_shadow_ray(room_view, extent):
    """No shadow ray of a pixel scene_free_pixels calls free meets the scene (segments from
    the offset origin to the light box's corners and to random points in it, stopping the
    offset short as the update's do); and the test is not trivial: most pixels are free, the
    box's shadow is not."""
    cam, scene, points, normals, hit = room_view
    H, W = cam.height, cam.width
    light, extent = np.array([1.2, 2.4, 2.45]), np.asarray(extent)
    h = build_hierarchy(
        points.reshape(H, W, 3), hit.reshape(H, W), light, extent, pad_m=2 * RAY_OFFSET_M
    )
    free = scene_free_pixels(
        h, scene.vertices[scene.faces], normals.reshape(H, W, 3), RAY_OFFSET_M
    ).ravel()
    assert not free[~hit].any()
    rng = np.random.default_rng(5)
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    samples = light + np.concatenate([signs / 2, rng.random((24, 3)) - 0.5]) * extent
    blocked_any = np.zeros(hit.size, bool)
    origins = points + RAY_OFFSET_M * normals
    for s in samples:
        d = s - origins[hit]
        dist = np.linalg.norm(d, axis=1)
        blocked_any[hit] |= scene.occluded(origins[hit], d, 0.0, dist - RAY_OFFSET_M)
    assert not (blocked_any & free).any()
    assert free.sum() > 0.8 * hit.sum() and blocked_any.sum() > 1000


def test_leaf_pixel_table_holds_each_valid_pixel_once_per_leaf(room_view):
    """Every valid pixel sits in its own leaf's row of the table, and the other slots hold
    valid pixels of the same leaf (duplicates the per-pixel tests answer alike)."""
    cam, scene, points, normals, hit = room_view
    H, W = cam.height, cam.width
    valid = hit.reshape(H, W).copy()
    valid[:5, :] = False  # an empty band and ragged edges
    valid[:, -3:] = False
    h = build_hierarchy(points.reshape(H, W, 3), valid, [2.0, 2.0, 2.5], [0.2, 0.2, 0.0])
    table, count = h.leaf_pixels()
    b = h.block_size
    w0 = h.level_min[0].shape[1]
    v, u = np.divmod(table.astype(np.int64), W)
    leaf = np.arange(table.shape[0])[:, None]
    live = count > 0
    assert table.shape == (h.level_min[0][..., 0].size, b * b)
    assert (valid.reshape(-1)[table[live]]).all()
    assert ((v // b) * w0 + u // b == leaf)[live].all()
    assert count.sum() == valid.sum()
    for r in np.flatnonzero(live)[:50]:
        assert len(np.unique(table[r])) == count[r]
    np.testing.assert_array_equal(count, [valid.reshape(-1)[np.unique(t)].sum() for t in table])
