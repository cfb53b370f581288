"""What a point light lights of the surface a pixel sees: visibility, shading, lit fraction.

Used by the photometric refinement of the light position (:mod:`relight.light.refine`,
Grosch, Müller, Kresse 2003, section 2.4). ``lit_fraction`` is the lit area fraction of a
pixel's square footprint (a box pixel filter), exact for a straight shadow edge: the corners
and the centre are tested with Embree occlusion rays, the sides whose corners differ
multisected to 1/4096 px, the lit polygon's area taken (shoelace), and squares holding a
shadow corner split 2×2 (twice). So the objective built on it is continuous in the light's
position. Points are world metres; pixel offsets are in pixels.
"""

from __future__ import annotations

import numpy as np

from relight.core.cameras import ViewCamera
from relight.transport.raycast import RayCaster

RAY_EPS_M = 1e-4
"""Shadow-ray origins are moved this far off their surface, and stop this short of the light."""
CORNERS = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
"""A pixel's corners around it, offsets from its centre in pixels."""
SECTION_POINTS, SECTION_ROUNDS = 15, 3
"""A shadow edge on a pixel side is located by 3 rounds of 15 points: to 16⁻³ = 1/4096 px."""
CHORD_PROBE = 0.05
"""A square's edge counts as straight when points this far (× the side) either side of the
chord between its crossings (at ¼, ½, ¾) are lit and shadowed as the chord says."""


def surface_hits(
    cam: ViewCamera, pixels: np.ndarray, caster: RayCaster, face_polygon: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hits of pixel rays: points (N,3), camera-side unit normals (N,3), polygon (N,)
    (-1 on a miss)."""
    origins, dirs = cam.pixel_rays(pixels)
    hits = caster.intersect(origins, dirs)
    polygon = np.where(hits.hit, face_polygon[np.maximum(hits.prim_id, 0)], -1)
    points = origins + np.where(hits.hit, hits.t, 0.0)[:, None] * dirs
    normals = caster.face_normals[np.maximum(hits.prim_id, 0)]
    normals = np.where((np.einsum("ij,ij->i", normals, dirs) > 0)[:, None], -normals, normals)
    return points, normals, polygon


def visible(origins: np.ndarray, lights: np.ndarray, caster: RayCaster) -> np.ndarray:
    """bool (M,): nothing between the (offset) surface points and the lights, (M,3) each."""
    d = lights - origins
    r = np.linalg.norm(d, axis=1)
    return ~caster.occluded(origins, d, 0.0, np.maximum(r - RAY_EPS_M, 0.0))


def cosine(centres: np.ndarray, normals: np.ndarray, light: np.ndarray) -> np.ndarray:
    """cos⁺θ (N,) of the light's direction at the pixel centres against their normals."""
    d = light - centres
    return np.maximum(np.einsum("ij,ij->i", normals, d), 0.0) / np.linalg.norm(d, axis=1)


def shading(centres: np.ndarray, normals: np.ndarray, light: np.ndarray) -> np.ndarray:
    """cos⁺θ / r² (N,) at the pixel centres for one light position, m⁻²."""
    d = light - centres
    r2 = np.einsum("ij,ij->i", d, d)
    return np.maximum(np.einsum("ij,ij->i", normals, d), 0.0) / r2**1.5


def bilinear(st: np.ndarray) -> np.ndarray:
    """Weights (..., 4) of a square's corners (``CORNERS`` order) at offsets ``st`` (..., 2)
    from its centre, in units of its side."""
    s, t = st[..., 0] + 0.5, st[..., 1] + 0.5
    return np.stack([(1 - s) * (1 - t), s * (1 - t), s * t, (1 - s) * t], -1)


def subdivide(corners: np.ndarray) -> np.ndarray:
    """The 2×2 sub-squares (4M, 4, 3) of squares (M, 4, 3) (corners in ``CORNERS`` order),
    bilinear on the surface (a pixel's footprint is planar)."""
    child = np.array([0.5 * CORNERS + 0.5 * c for c in CORNERS])  # (4 children, 4 corners, 2)
    return np.einsum("kcp,mpx->mkcx", bilinear(child), corners).reshape(-1, 4, 3)


def _multisect(corners, lit, cross, lights, caster):
    """Multisect the sides whose corners differ, to the shadow edge (its first crossing):
    the (square, side) of each crossed side and the bracket [lo, hi] of its crossing, in
    units of the side from its first corner."""
    rows, side = np.nonzero(cross)
    p0, p1 = corners[rows, side], corners[rows, (side + 1) % 4]
    lo, hi, state, at = np.zeros(len(rows)), np.ones(len(rows)), lit[rows, side], lights[rows]
    steps = np.arange(1, SECTION_POINTS + 1) / (SECTION_POINTS + 1)
    for _ in range(SECTION_ROUNDS if len(rows) else 0):
        t = lo[:, None] + (hi - lo)[:, None] * steps  # (S, K)
        p = p0[:, None] + t[..., None] * (p1 - p0)[:, None]
        seen = visible(p.reshape(-1, 3), np.repeat(at, SECTION_POINTS, axis=0), caster)
        differ = seen.reshape(t.shape) != state[:, None]
        j = np.where(differ.any(axis=1), np.argmax(differ, axis=1), SECTION_POINTS)
        grid = np.concatenate([lo[:, None], t, hi[:, None]], axis=1)
        lo, hi = grid[np.arange(len(j)), j], grid[np.arange(len(j)), j + 1]
    return rows, side, lo, hi


def _lit_area(lit: np.ndarray, cross: np.ndarray, at_cross: np.ndarray) -> np.ndarray:
    """The lit polygon's area (shoelace) of squares (E,) with a crossed side: its lit corners
    and edge points ``at_cross`` (E, 4, 2) in order around the square."""
    verts = np.stack([np.broadcast_to(CORNERS, at_cross.shape), at_cross], 2).reshape(-1, 8, 2)
    valid = np.stack([lit, cross], 2).reshape(-1, 8)
    order = np.argsort(~valid, axis=1, kind="stable")
    v = np.take_along_axis(verts, order[..., None], axis=1)
    count = valid.sum(axis=1, keepdims=True)
    j = np.arange(8)[None]
    w = np.take_along_axis(v, np.where(j + 1 < count, j + 1, 0)[..., None], axis=1)
    term = np.where(j < count, v[..., 0] * w[..., 1] - w[..., 0] * v[..., 1], 0.0)
    return np.clip(0.5 * np.abs(term.sum(axis=1)), 0.0, 1.0)


def _straight(sq, lit, cross, at_cross, mid, lights, caster):
    """Whether each square with two crossed sides has a straight shadow edge: the centre,
    and points either side of the chord's middle (at ¼, ½, ¾) lit as the chord says; and the
    rays cast. ``sq`` (T, 4, 3) corners, ``lit``/``cross`` (T, 4), ``at_cross`` (T, 4, 2)."""
    first = np.argsort(~cross, axis=1, kind="stable")[:, :2]
    a, b = (np.take_along_axis(at_cross, first[:, k, None, None], 1)[:, 0] for k in (0, 1))
    ab = b - a
    lit_corner = CORNERS[np.argmax(lit, axis=1)]

    def lit_side(p):  # does the straight edge put p on the lit corner's side?
        cr = lambda q: ab[:, 0] * (q - a)[:, 1] - ab[:, 1] * (q - a)[:, 0]  # noqa: E731
        return np.sign(cr(p)) == np.sign(cr(lit_corner))

    normal = np.stack([-ab[:, 1], ab[:, 0]], 1) / np.linalg.norm(ab, axis=1, keepdims=True)
    probes = [a + f * ab + k * CHORD_PROBE * normal for f in (0.25, 0.5, 0.75) for k in (-1, 1)]
    pts = np.concatenate([np.einsum("mc,mcx->mx", bilinear(p), sq) for p in probes])
    seen = visible(pts, np.tile(lights, (len(probes), 1)), caster).reshape(len(probes), -1)
    ok = lit_side(np.zeros_like(a)) == mid
    for p, s in zip(probes, seen, strict=True):
        ok &= lit_side(p) == s
    return ok, seen.size


def lit_fraction(
    corners: np.ndarray,
    lights: np.ndarray,
    caster: RayCaster,
    depth: int = 2,
    force: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Lit fraction (M,) of squares on the surface whose corners are ``corners`` (M, 4, 3)
    (offset surface points, ``CORNERS`` order), each for its point light ``lights`` (M, 3);
    and the rays cast.

    The corners and the centre are tested, sides whose corners differ multisected to the
    shadow edge, and the lit polygon's area taken: exact for a straight edge. A square where
    the centre or probes either side of the chord contradict a straight edge (a shadow corner
    inside it), or with more than two crossed sides, is split 2×2, ``depth`` times; squares
    where ``force`` (M,) is set are split at every level (the caller knows a shadow corner is
    near: one poking through a side, missing the centre, is not seen otherwise).
    """
    n = len(corners)
    force = np.zeros(n, dtype=bool) if force is None else force
    tests = np.concatenate([corners.reshape(-1, 3), corners.mean(axis=1)])
    seen = visible(tests, np.concatenate([np.repeat(lights, 4, axis=0), lights]), caster)
    lit, mid = seen[: 4 * n].reshape(n, 4), seen[4 * n :]
    cross = lit != np.roll(lit, -1, axis=1)  # side k: from corner k to corner k + 1
    rows, side, lo, hi = _multisect(corners, lit, cross, lights, caster)
    rays = 5 * n + SECTION_ROUNDS * SECTION_POINTS * len(rows)
    frac = lit.all(axis=1).astype(np.float64)
    split = ~cross.any(axis=1) & (mid != lit[:, 0])
    edge = np.flatnonzero(cross.any(axis=1))
    if len(edge):
        # The lit polygon: lit corners and edge points in order around the square (shoelace)
        t = np.zeros((n, 4))
        t[rows, side] = 0.5 * (lo + hi)
        at_cross = CORNERS + t[edge][..., None] * (np.roll(CORNERS, -1, axis=0) - CORNERS)
        frac[edge] = _lit_area(lit[edge], cross[edge], at_cross)
        # Is the edge straight? The centre, and points either side of the chord's middle
        two = np.flatnonzero(cross[edge].sum(axis=1) == 2)
        e2 = edge[two]
        ok, cast = _straight(
            corners[e2], lit[e2], cross[e2], at_cross[two], mid[e2], lights[e2], caster
        )
        rays += cast
        split[edge] = True
        split[e2] = ~ok
    split |= force
    if depth and split.any():
        sub, more = lit_fraction(
            subdivide(corners[split]), np.repeat(lights[split], 4, axis=0), caster, depth - 1,
            np.repeat(force[split], 4),
        )  # fmt: skip
        frac[split] = sub.reshape(-1, 4).mean(axis=1)
        rays += more
    return frac, rays


def reachable(x0: np.ndarray, points: np.ndarray, caster: RayCaster) -> np.ndarray:
    """``points`` (M,3) pulled back towards ``x0`` to just before the first surface between."""
    d = points - x0
    r = np.linalg.norm(d, axis=1)
    out, move = points.copy(), r > 2 * RAY_EPS_M
    if move.any():
        hits = caster.intersect(np.broadcast_to(x0, d[move].shape), d[move], 0.0, r[move])
        t = np.where(hits.hit, np.maximum(hits.t - 10 * RAY_EPS_M, 0.0), r[move])
        out[move] = x0 + d[move] / r[move, None] * t[:, None]
    return out
