"""Tests of relight.transport.raycast (Embree) against raycast_numpy (brute-force twin)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from relight.transport import raycast
from relight.transport.ray_batches import Hits, RayCastError
from relight.transport.raycast import (
    PARALLEL_MIN_RAYS,
    CompositeCaster,
    ObjectInstance,
    RayCaster,
    offset_origins,
)
from relight.transport.raycast_numpy import NumpyRayCaster

EDGE_TOL = 1e-4  # barycentric margin (~metres for ~1 m triangles) where casters may disagree
T_TOL = 1e-4  # metres: float32 Embree vs float64 NumPy distance
BARY_TOL = 1e-4  # barycentric agreement
MAX_EDGE_FRACTION = 0.02  # at most this share of rays may pass that close to an edge


def random_soup(rng: np.random.Generator, n_tri: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """Random triangles in [-1, 1]^3 (intersecting, all orientations)."""
    vertices = rng.uniform(-1.0, 1.0, (3 * n_tri, 3))
    return vertices, np.arange(3 * n_tri).reshape(n_tri, 3)


def closed_box() -> tuple[np.ndarray, np.ndarray]:
    """A 4 x 3 x 2.5 m room-sized closed box, subdivided to 192 triangles."""
    box = trimesh.creation.box(extents=(4.0, 3.0, 2.5)).subdivide().subdivide()
    return np.asarray(box.vertices), np.asarray(box.faces)


def random_rays(
    rng: np.random.Generator, n: int, half_extent: float
) -> tuple[np.ndarray, np.ndarray]:
    """Origins uniform in a cube, directions isotropic with random lengths 0.1..5."""
    origins = rng.uniform(-half_extent, half_extent, (n, 3))
    directions = rng.normal(size=(n, 3)) * rng.uniform(0.1, 5.0, (n, 1))
    return origins, directions


def robust_rays(vertices, faces, origins, directions, **bounds) -> tuple[np.ndarray, Hits]:
    """Rays whose answer is the same for triangles grown and shrunk by EDGE_TOL."""
    grown = NumpyRayCaster(vertices, faces, edge_tolerance=EDGE_TOL).intersect(
        origins, directions, **bounds
    )
    shrunk = NumpyRayCaster(vertices, faces, edge_tolerance=-EDGE_TOL).intersect(
        origins, directions, **bounds
    )
    exact = NumpyRayCaster(vertices, faces).intersect(origins, directions, **bounds)
    same = grown.prim_id == shrunk.prim_id
    return same, exact


def assert_agree(embree: Hits, ref: Hits, robust: np.ndarray) -> None:
    assert (1.0 - robust.mean()) <= MAX_EDGE_FRACTION, "too many rays near edges to be a test"
    np.testing.assert_array_equal(embree.prim_id[robust], ref.prim_id[robust])
    hit = robust & ref.hit
    assert hit.sum() > 0
    np.testing.assert_allclose(embree.t[hit], ref.t[hit], atol=T_TOL, rtol=0)
    np.testing.assert_allclose(embree.u[hit], ref.u[hit], atol=BARY_TOL, rtol=0)
    np.testing.assert_allclose(embree.v[hit], ref.v[hit], atol=BARY_TOL, rtol=0)
    assert np.all(np.isinf(embree.t[robust & ~ref.hit]))


def test_random_soup_agrees_with_numpy_twin():
    rng = np.random.default_rng(11)
    vertices, faces = random_soup(rng)
    origins, directions = random_rays(rng, 3000, 2.0)
    embree = RayCaster(vertices, faces).intersect(origins, directions)
    robust, ref = robust_rays(vertices, faces, origins, directions)
    assert 0.05 < ref.hit.mean() < 0.95  # both hits and misses are exercised
    assert_agree(embree, ref, robust)


def test_closed_box_agrees_and_does_not_leak():
    rng = np.random.default_rng(12)
    vertices, faces = closed_box()
    # Origins inside the box: every ray must hit a wall (Embree's robust mode is watertight)
    origins = rng.uniform(-1.0, 1.0, (3000, 3)) * np.array([1.9, 1.4, 1.2])
    directions = rng.normal(size=(3000, 3))
    embree = RayCaster(vertices, faces).intersect(origins, directions)
    assert embree.hit.all(), f"{int((~embree.hit).sum())} rays leaked out of the closed box"
    robust, ref = robust_rays(vertices, faces, origins, directions)
    assert_agree(embree, ref, robust)
    # Hit points rebuilt from (u, v) lie where o + t d says
    tri = vertices[faces[embree.prim_id]]
    u, v = embree.u[:, None].astype(float), embree.v[:, None].astype(float)
    from_bary = (1 - u - v) * tri[:, 0] + u * tri[:, 1] + v * tri[:, 2]
    np.testing.assert_allclose(from_bary, embree.points(origins, directions), atol=T_TOL)


def test_t_is_metres_along_unit_direction():
    vertices = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    caster = RayCaster(vertices, [[0, 1, 2]])
    hits = caster.intersect([[0.0, 0.0, 2.5], [0.0, 0.0, 2.5]], [[0.0, 0.0, -7.0], [0, 0, -0.01]])
    np.testing.assert_allclose(hits.t, [2.5, 2.5], atol=1e-6)
    np.testing.assert_array_equal(hits.geom_id, [0, 0])


def test_dtype_and_direction_scale_do_not_change_hits():
    """float32 input, and directions whose float32 squares under- or overflow, cast alike."""
    rng = np.random.default_rng(21)
    vertices, faces = closed_box()
    caster = RayCaster(vertices, faces)
    origins = rng.uniform(-1.0, 1.0, (3 * PARALLEL_MIN_RAYS, 3))
    unit = rng.normal(size=origins.shape)
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    ref = caster.intersect(origins, unit)
    tfar = np.where(rng.uniform(size=len(origins)) < 0.5, 0.5, np.inf)
    ref_blocked = caster.occluded(origins, unit, 0.0, tfar)
    for o, d in (
        (origins.astype(np.float32), unit.astype(np.float32)),
        (origins, unit * 1e-25),  # squares underflow float32
        (origins, unit * 1e25),  # squares overflow float32
    ):
        hits = caster.intersect(o, d)
        np.testing.assert_array_equal(hits.prim_id, ref.prim_id)
        np.testing.assert_allclose(hits.t, ref.t, rtol=1e-5)
        np.testing.assert_array_equal(caster.occluded(o, d, 0.0, tfar), ref_blocked)
    assert 0 < ref_blocked.sum() < len(origins)


def test_occluded_segments_end_at_origin_plus_direction():
    rng = np.random.default_rng(22)
    vertices, faces = closed_box()
    caster = RayCaster(vertices, faces)
    origins = rng.uniform(-1.0, 1.0, (500, 3))
    ends = rng.uniform(-2.2, 2.2, (500, 3))
    seg = ends - origins
    length = np.linalg.norm(seg, axis=1)
    expected = caster.occluded(origins, seg, 0.0, length)
    np.testing.assert_array_equal(caster.occluded_segments(origins, seg), expected)
    half = caster.occluded_segments(origins.astype(np.float32), seg.astype(np.float32), 0.5)
    np.testing.assert_array_equal(half, caster.occluded(origins, seg, 0.0, 0.5 * length))
    assert 0 < expected.sum() < len(origins)
    with pytest.raises(RayCastError, match="both be"):
        caster.occluded_segments(origins, seg[:, :2])


def test_occluded_agrees_with_intersect():
    rng = np.random.default_rng(13)
    vertices, faces = random_soup(rng)
    caster = RayCaster(vertices, faces)
    origins, directions = random_rays(rng, 2000, 2.0)
    hits = caster.intersect(origins, directions)
    np.testing.assert_array_equal(caster.occluded(origins, directions), hits.hit)
    # With a finite per-ray tfar, away from the hit distance itself
    tfar = rng.uniform(0.0, 3.0, len(origins))
    clear = np.abs(hits.t - tfar) > T_TOL
    blocked = caster.occluded(origins, directions, tfar=tfar)
    np.testing.assert_array_equal(blocked[clear], (hits.t <= tfar)[clear])
    assert 0 < blocked.sum() < hits.hit.sum()  # tfar really cut some hits


def test_tnear_and_tfar_are_respected():
    # Two parallel square floors at z = 0 and z = -1
    square = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    vertices = np.vstack([square, square - [0.0, 0.0, 1.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    caster = RayCaster(vertices, faces)
    twin = NumpyRayCaster(vertices, faces)
    o = np.tile([0.1, 0.2, 1.0], (5, 1))
    d = np.tile([0.0, 0.0, -2.0], (5, 1))
    tnear = np.array([0.0, 0.0, 1.01, 1.01, 2.01])
    tfar = np.array([0.99, 1.01, np.inf, 1.5, np.inf])
    for c in (caster, twin):
        hits = c.intersect(o, d, tnear=tnear, tfar=tfar)
        np.testing.assert_array_equal(hits.hit, [False, True, True, False, False])
        np.testing.assert_allclose(hits.t[hits.hit], [1.0, 2.0], atol=1e-6)
        assert set(hits.prim_id[hits.hit][1:]) <= {2, 3}  # tnear skipped the upper floor
        np.testing.assert_array_equal(c.occluded(o, d, tnear, tfar), hits.hit)
    # tfar < tnear is an empty interval: no hit
    assert not caster.intersect(o[:1], d[:1], tnear=1.5, tfar=1.2).hit[0]


@pytest.mark.parametrize("cpus", [None, 1])
def test_parallel_batches_equal_serial_casts(cpus, monkeypatch):
    """Chunked batches (on the pool, or one chunk after another on one core) equal small ones."""
    if cpus is not None:
        monkeypatch.setattr(raycast.os, "cpu_count", lambda: cpus)
    rng = np.random.default_rng(14)
    vertices, faces = closed_box()
    caster = RayCaster(vertices, faces)
    n = 8 * PARALLEL_MIN_RAYS + 17
    origins = rng.uniform(-1.0, 1.0, (n, 3))
    directions = rng.normal(size=(n, 3))
    whole = caster.intersect(origins, directions)
    small = PARALLEL_MIN_RAYS - 1  # below the threshold: cast on the calling thread
    parts = [
        caster.intersect(origins[i : i + small], directions[i : i + small])
        for i in range(0, n, small)
    ]
    np.testing.assert_array_equal(whole.prim_id, np.concatenate([p.prim_id for p in parts]))
    np.testing.assert_array_equal(whole.t, np.concatenate([p.t for p in parts]))


def _transform(rng: np.random.Generator, scale: np.ndarray, shift: np.ndarray) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = np.eye(4)
    m[:3, :3] = q @ np.diag(scale)
    m[:3, 3] = shift
    return m


def test_composite_equals_merged_mesh():
    rng = np.random.default_rng(15)
    room_v, room_f = closed_box()
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    cube = trimesh.creation.box(extents=(0.5, 0.3, 0.8))
    placed = [
        (sphere, _transform(rng, np.array([1.0, 1.5, 0.7]), np.array([0.8, 0.3, -0.5]))),
        (cube, _transform(rng, np.array([1.0, 1.0, 1.0]), np.array([-0.9, -0.4, 0.2]))),
    ]
    composite = CompositeCaster(
        RayCaster(room_v, room_f),
        [ObjectInstance(RayCaster(m.vertices, m.faces), xf) for m, xf in placed],
    )
    # The same geometry as one mesh in world coordinates
    verts, faces, offsets = [room_v], [room_f], [0, len(room_f)]
    base = len(room_v)
    for m, xf in placed:
        verts.append(trimesh.transform_points(m.vertices, xf))
        faces.append(np.asarray(m.faces) + base)
        base += len(m.vertices)
        offsets.append(offsets[-1] + len(m.faces))
    merged = RayCaster(np.vstack(verts), np.vstack(faces))

    origins = rng.uniform(-1.0, 1.0, (4000, 3)) * np.array([1.9, 1.4, 1.2])
    directions = rng.normal(size=(4000, 3))
    a = composite.intersect(origins, directions, tnear=0.05)
    b = merged.intersect(origins, directions, tnear=0.05)
    assert a.hit.all() and b.hit.all()
    np.testing.assert_allclose(a.t, b.t, atol=T_TOL, rtol=0)
    b_geom = np.searchsorted(offsets, b.prim_id, side="right") - 1
    b_prim = b.prim_id - np.asarray(offsets)[b_geom]
    same_t = np.abs(a.t - b.t) < 1e-6
    np.testing.assert_array_equal(a.geom_id[same_t], b_geom[same_t])
    np.testing.assert_array_equal(a.prim_id[same_t], b_prim[same_t])
    assert {1, 2} <= set(a.geom_id.tolist())  # both objects are actually hit
    tfar = rng.uniform(0.0, 2.0, len(origins))
    clear = np.abs(b.t - tfar) > T_TOL
    np.testing.assert_array_equal(
        composite.occluded(origins, directions, tfar=tfar)[clear],
        merged.occluded(origins, directions, tfar=tfar)[clear],
    )


def test_offset_origins_escape_their_surface():
    vertices, faces = closed_box()
    caster = RayCaster(vertices, faces)
    # Points on the floor (z = -1.25), rays straight up to the ceiling
    points = np.array([[0.3, 0.2, -1.25], [-1.0, 0.5, -1.25]])
    up = np.tile([0.0, 0.0, 1.0], (2, 1))
    eps = 1e-3
    # The normal points down (outward): passing the ray direction flips it inward
    start = offset_origins(points, -up, eps, directions=up)
    np.testing.assert_allclose(start[:, 2], -1.25 + eps)
    hits = caster.intersect(start, up)
    np.testing.assert_allclose(hits.t, 2.5 - eps, atol=T_TOL)
    with pytest.raises(RayCastError, match="eps"):
        offset_origins(points, up, 0.0)
    with pytest.raises(RayCastError, match="normals are zero"):
        offset_origins(points, np.zeros((2, 3)), eps)


def test_bad_bounds_in_a_chunked_batch_are_named_by_their_batch_index():
    """Per-ray bounds are checked chunk by chunk on the pool: errors still name the ray."""
    caster = RayCaster(*closed_box())
    n = 3 * raycast.MAX_CHUNK_RAYS + 5
    o = np.zeros((n, 3), np.float32)
    d = np.tile(np.float32([1.0, 0.0, 0.0]), (n, 1))
    tfar = np.full(n, 5.0, np.float32)
    tfar[n - 2] = np.nan
    with pytest.raises(RayCastError, match=f"tfar has NaN at ray {n - 2}"):
        caster.occluded(o, d, tfar=tfar)
    tnear = np.zeros(n)
    tnear[raycast.MAX_CHUNK_RAYS + 1] = -0.5
    with pytest.raises(RayCastError, match=f"tnear must be .* at ray {raycast.MAX_CHUNK_RAYS + 1}"):
        caster.intersect(o, d, tnear=tnear)
    ok = caster.intersect(o, d, tfar=np.where(np.isnan(tfar), 5.0, tfar))
    assert ok.hit.all() and ok.t.dtype == np.float32


def test_degenerate_inputs_raise_clear_errors():
    vertices, faces = closed_box()
    caster = RayCaster(vertices, faces)
    o = np.zeros((3, 3))
    d = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    with pytest.raises(RayCastError, match="no faces"):
        RayCaster(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(RayCastError, match="face indices"):
        RayCaster(vertices, faces + len(vertices))
    with pytest.raises(RayCastError, match="vertices are not finite"):
        RayCaster(np.full((3, 3), np.nan), [[0, 1, 2]])
    nan_d = d.copy()
    nan_d[1, 2] = np.nan
    with pytest.raises(RayCastError, match="directions are not finite.*ray 1"):
        caster.intersect(o, nan_d)
    zero_d = d.copy()
    zero_d[2] = 0.0
    with pytest.raises(RayCastError, match="zero length.*ray 2"):
        caster.occluded(o, zero_d)
    with pytest.raises(RayCastError, match="shape"):
        caster.intersect(o, d[:2])
    with pytest.raises(RayCastError, match="tnear"):
        caster.intersect(o, d, tnear=-1.0)
    with pytest.raises(RayCastError, match="tfar"):
        caster.intersect(o, d, tfar=np.ones(2))
    with pytest.raises(RayCastError, match="singular"):
        ObjectInstance(caster, np.diag([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(RayCastError, match="affine"):
        ObjectInstance(caster, np.ones((4, 4)))
    empty = caster.intersect(np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty.t.shape == (0,) and empty.prim_id.dtype == np.int64
