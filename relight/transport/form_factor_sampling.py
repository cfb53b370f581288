"""Patch-to-patch form factors with visibility, and their Monte Carlo error.

The form factors F_ij of the radiosity equation of Grosch, Müller, Kresse 2003 ("Inverse
lighting for photorealistic object insertion", section 2.1) are::

    F_ij = 1/A_i  int_{A_i} int_{A_j}  cos(theta_i) cos(theta_j) / (pi r^2)  V(x, y)  dA_j dA_i

estimated from n stratified points x_k on patch i (shared by the whole row) and n stratified
points y_k on patch j, with shadow rays x_k -> y_k cast through
:meth:`relight.transport.raycast.RayCaster.occluded` in large batches:

* **near pairs** (centre distance < ``near_factor`` x the larger patch diameter, where the
  kernel is nearly singular): ``samples_near`` points, each the *analytic* form factor from the
  differential area at x_k to triangle j (Lambert's contour integral over j clipped to the
  hemisphere above x_k) times the visibility V(x_k, y_k), y_k drawn in the clipped part;
  bounded however close the patches are;
* **far pairs**: ``samples_far`` points of the point-to-point kernel
  cos(theta_x) cos(theta_y) / (pi r^2) A_j V(x_k, y_k) (r is bounded below there).

(Visibility is sampled uniformly in area over j rather than in proportion to the kernel:
unbiased when j is wholly visible or hidden, a small bias in penumbrae of near pairs.)

Row sums and error report
-------------------------
The exact row sum, sum_j F_ij, is the cosine-weighted fraction of patch i's hemisphere that
lands on the front of some patch (1 in a closed scene). With a caster it is measured directly
(``hemisphere_strata``^2 cosine-weighted rays per patch, binomial error with a Laplace estimate,
so a closed scene reports about 1/N rather than 0) and combined, by inverse-variance weights,
with the sum of the pair estimates (whose error comes from the per-sample row totals
S_ik = sum_j f_ijk); each row is scaled to that combined sum, the far entries absorbing the
correction (they share the row's points x_k). ``row_stderr`` is the error of that sum;
``raw_row_sum`` / ``raw_row_stderr`` keep the pair estimates' own, so their agreement can be
checked (a row more than 4 standard errors off is logged: leaky or overlapping geometry).
``entry_stderr`` (optional, P x P) is each entry's standard error. All use the i.i.d.
formula, which overestimates the error of stratified samples: a conservative report. Rows are
kept <= 1.

F is dense float32 (P^2 x 4 bytes: 33 MB at 2,873 patches); above ``max_patches`` this module
refuses, naming the memory: a hierarchy (clustering / hierarchical radiosity) is not
implemented.

=======================  =====================================================================
``triangles``            float (P, 3, 3) metres, one triangle per patch, world frame
``normals``              optional float (P, 3): orients each triangle (flipped to agree)
``caster``               RayCaster over exactly these triangles in order, or None (no shadows,
                         no hemisphere measurement)
``samples_far``          points per far pair, >= 2, default 4 (a square m^2: jittered m x m
                         grid; else a Latin hypercube)
``samples_near``         points per near pair, >= 2, default 64
``near_factor``          "near" = centre distance < near_factor x the larger patch diameter
``hemisphere_strata``    m: m x m rays per patch measure its row sum, default 24
``ray_offset_m``         shadow-ray origins and ends pushed this far off their surfaces, metres
=======================  =====================================================================
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from relight.core.sampling import tangent_frames

logger = logging.getLogger(__name__)

MAX_PATCHES = 10_000
"""Largest P for a dense F (400 MB float32); above it a hierarchy would be needed."""

MIN_AREA_M2 = 1e-12
"""Patches smaller than this (m^2) are degenerate: their rows and columns of F are 0."""

SAMPLES_PER_CHUNK = 1_000_000
"""Point pairs evaluated (and shadow rays cast) per batch."""

MIN_ROW_STDERR = 1e-4
"""Floor on either row-sum standard error when the two are weighted against each other."""

PLANE_EPS_M = 1e-9
"""A triangle counts as in front of a patch's plane if a vertex is above it by more than this."""


class FormFactorError(ValueError):
    """Bad input to the form factor computation (shapes, NaN, too many patches)."""


@dataclass(frozen=True)
class FormFactors:
    """Form factors of P patches and their error.

    Attributes
    ----------
    F : float32 (P, P)
        F[i, j] form factor from patch i to patch j (visibility included), rows <= 1.
    row_sum : float64 (P,)
        Sum of each row of F: with a caster, the measured hemisphere coverage by patch fronts
        combined with the pair sum (the row was scaled to it); without, the pair sum.
    row_stderr : float64 (P,)
        Standard error of ``row_sum``.
    raw_row_sum, raw_row_stderr : float64 (P,)
        Sum of the pair estimates before normalisation, and its standard error (their
        difference from ``row_sum`` checks the pair estimates).
    entry_stderr : float32 (P, P) or None
        Standard error of each entry (when asked for), scaled like its entry.
    degenerate : bool (P,)
        Zero-area (or non-finite-normal) patches: their rows and columns are 0.
    near_pairs : int
        Ordered pairs that got ``samples_near`` points.
    far_pairs : int
        Ordered pairs that got ``samples_far`` points (the rest were culled: facing away).
    rays : int
        Shadow rays cast.
    memory_bytes : int
        Bytes of ``F`` (plus ``entry_stderr`` when present).
    seconds : float
        Wall time of the computation.
    """

    F: np.ndarray
    row_sum: np.ndarray
    row_stderr: np.ndarray
    raw_row_sum: np.ndarray
    raw_row_stderr: np.ndarray
    entry_stderr: np.ndarray | None
    degenerate: np.ndarray
    near_pairs: int
    far_pairs: int
    rays: int
    memory_bytes: int
    seconds: float


def dense_memory_bytes(p: int, entry_stderr: bool = False) -> int:
    """Bytes a dense float32 F (and optionally its entry_stderr) of P patches takes."""
    return p * p * 4 * (2 if entry_stderr else 1)


def _unit_square_strata(n: int, count: int, rng: np.random.Generator):
    """n stratified points in the unit square, (count, n) each for u1 and u2.

    A jittered m x m grid when n = m^2, else a Latin hypercube (n strata along each axis,
    paired by a random permutation per row).
    """
    m = math.isqrt(n)
    if m * m == n:
        i, j = np.divmod(np.arange(n), m)
        return (i + rng.random((count, n))) / m, (j + rng.random((count, n))) / m
    perm = np.argsort(rng.random((count, n)), axis=1)
    u1 = (np.arange(n) + rng.random((count, n))) / n
    u2 = (perm + rng.random((count, n))) / n
    return u1, u2


def _triangle_points(triangles: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n stratified uniform points on each triangle, float64 (M, n, 3).

    Stratified unit-square points mapped by the area-preserving warp
    p = (1 - sqrt(u1)) v0 + sqrt(u1) (1 - u2) v1 + sqrt(u1) u2 v2.
    """
    tri = np.asarray(triangles, dtype=np.float64)
    u1, u2 = _unit_square_strata(n, tri.shape[0], rng)
    s = np.sqrt(u1)
    w = np.stack([1.0 - s, s * (1.0 - u2), s * u2], axis=-1)  # (M, n, 3) barycentrics
    return np.matmul(w, tri)


def stratified_triangle_points(
    triangles: np.ndarray, m: int, rng: np.random.Generator
) -> np.ndarray:
    """m x m stratified uniform points on each triangle (jittered grid, area-preserving warp).

    Parameters
    ----------
    triangles : float array (M, 3, 3), metres
    m : int, strata per side (m*m points)
    rng : numpy Generator

    Returns
    -------
    float64 (M, m*m, 3) points, metres.
    """
    return _triangle_points(triangles, m * m, rng)


def _edge_term(Ra, Rb, n):
    """n . unit(Ra x Rb) x angle(Ra, Rb): one edge of Lambert's contour integral.

    Ra, Rb, n: tuples of three float64 (K,) component arrays. Returns (K,).
    """
    cx = Ra[1] * Rb[2] - Ra[2] * Rb[1]
    cy = Ra[2] * Rb[0] - Ra[0] * Rb[2]
    cz = Ra[0] * Rb[1] - Ra[1] * Rb[0]
    length = np.sqrt(cx * cx + cy * cy + cz * cz)
    angle = np.arctan2(length, Ra[0] * Rb[0] + Ra[1] * Rb[1] + Ra[2] * Rb[2])
    ok = length > 1e-30
    return (
        np.where(ok, (n[0] * cx + n[1] * cy + n[2] * cz) / np.where(ok, length, 1.0), 0.0) * angle
    )


def _clip_to_hemisphere(R, h):
    """Triangles clipped to h > 0 (Sutherland-Hodgman), as quads (K, 4, 3) relative vertices.

    R: float64 (K, 3, 3) vertices relative to the points; h: (K, 3) heights above the tangent
    planes, at least one > 0. A clipped triangle keeps 3 vertices (the 4th repeats the 1st,
    a zero-length edge) or gets 4.
    """
    k = R.shape[0]
    slots = np.zeros((k, 6, 3))
    valid = np.zeros((k, 6), bool)
    inside = h > 0
    for a in range(3):
        b = (a + 1) % 3
        ia, ib = inside[:, a], inside[:, b]
        dh = h[:, a] - h[:, b]
        t = np.where(ia != ib, h[:, a] / np.where(dh != 0, dh, 1.0), 0.0)
        slots[:, 2 * a] = R[:, a]
        valid[:, 2 * a] = ia
        slots[:, 2 * a + 1] = R[:, a] + t[:, None] * (R[:, b] - R[:, a])
        valid[:, 2 * a + 1] = ia != ib
    # Compact the emitted vertices, in order, into the first slots
    order = np.argsort(~valid, axis=1, kind="stable")[:, :4]
    quad = np.take_along_axis(slots, order[:, :, None], axis=1)
    three = valid.sum(axis=1) == 3
    quad[three, 3] = quad[three, 0]
    return quad


def _contour(P, n):
    """Lambert's contour sum over closed polygons P (K, V, 3) seen from the origin. (K,)"""
    total = np.zeros(P.shape[0])
    nc = tuple(n[:, c] for c in range(3))
    for a in range(P.shape[1]):
        b = (a + 1) % P.shape[1]
        total += _edge_term(
            tuple(P[:, a, c] for c in range(3)), tuple(P[:, b, c] for c in range(3)), nc
        )
    return total


def _point_to_triangle(x, nx, tri, tri_normals, y=None, rng=None):
    """Point-to-triangle form factor (K,), and visibility targets y (K, 3) inside the
    part of each triangle above the point's tangent plane (``y`` replaced where needed)."""
    R = tri - x[:, None, :]
    h = np.einsum("kvj,kj->kv", R, nx)
    above = h > 0
    whole = above.all(axis=1)
    total = np.where(whole, _contour(R, nx), 0.0)
    # Triangles crossing the tangent plane: clip them to the hemisphere first
    cut = np.flatnonzero(~whole & above.any(axis=1))
    if cut.size:
        quad = _clip_to_hemisphere(R[cut], h[cut])
        total[cut] = _contour(quad, nx[cut])
        if y is not None:
            # Aim the shadow rays inside the clipped part (fan triangles 012, 023 by area)
            a1 = 0.5 * np.linalg.norm(
                np.cross(quad[:, 1] - quad[:, 0], quad[:, 2] - quad[:, 0]), axis=1
            )
            a2 = 0.5 * np.linalg.norm(
                np.cross(quad[:, 2] - quad[:, 0], quad[:, 3] - quad[:, 0]), axis=1
            )
            u = rng.random((cut.size, 3))
            second = u[:, 0] * (a1 + a2) < a2
            v1 = np.where(second[:, None], quad[:, 2], quad[:, 1])
            v2 = np.where(second[:, None], quad[:, 3], quad[:, 2])
            s = np.sqrt(u[:, 1:2])
            y = y.copy()
            y[cut] = x[cut] + (1 - s) * quad[:, 0] + s * (1 - u[:, 2:]) * v1 + s * u[:, 2:] * v2
    # One-sided: a point behind the triangle's plane sees its back
    facing = -np.einsum("kj,kj->k", R[:, 0], tri_normals) > 0
    f = np.where(facing, np.minimum(np.abs(total) / (2.0 * math.pi), 1.0), 0.0)
    return f, y


def point_to_triangle_form_factor(
    points: np.ndarray, normals: np.ndarray, triangles: np.ndarray, triangle_normals: np.ndarray
) -> np.ndarray:
    """Unoccluded form factor from differential areas to triangles (Lambert's formula).

    F = |sum_edges n . unit(R_a x R_b) angle(R_a, R_b)| / (2 pi) over the triangle clipped
    to the half-space above the point's tangent plane (the clip edge included); 0 when the
    point is behind the triangle's plane (one-sided patches).

    Parameters
    ----------
    points : float (K, 3) metres; normals : float (K, 3) unit normals at the points
    triangles : float (K, 3, 3) metres; triangle_normals : float (K, 3) their unit normals

    Returns
    -------
    float64 (K,) in [0, 1].
    """
    f, _ = _point_to_triangle(
        np.asarray(points, dtype=np.float64),
        np.asarray(normals, dtype=np.float64),
        np.asarray(triangles, dtype=np.float64),
        np.asarray(triangle_normals, dtype=np.float64),
    )
    return f


def _validate(triangles, normals, max_patches, samples_far, samples_near):
    tri = np.asarray(triangles, dtype=np.float64)
    if tri.ndim != 3 or tri.shape[1:] != (3, 3):
        raise FormFactorError(f"triangles must have shape (P, 3, 3), got {tri.shape}")
    p = tri.shape[0]
    if p == 0:
        raise FormFactorError("no patches: triangles is empty")
    if p > max_patches:
        raise FormFactorError(
            f"{p} patches exceed max_patches={max_patches}: a dense float32 F would take "
            f"{dense_memory_bytes(p) / 1e9:.2f} GB; hierarchical radiosity (clustering) is not "
            "implemented, so use larger patches"
        )
    bad = ~np.isfinite(tri).all(axis=(1, 2))
    if bad.any():
        raise FormFactorError(f"triangle of patch {int(np.argmax(bad))} has NaN or inf vertices")
    for name, s in (("samples_far", samples_far), ("samples_near", samples_near)):
        if int(s) != s or s < 2:
            raise FormFactorError(
                f"{name} must be an integer >= 2 (so that the error can be estimated), got {s}"
            )
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    twice_area = np.linalg.norm(cross, axis=1)
    area = 0.5 * twice_area
    degenerate = area < MIN_AREA_M2
    unit = np.divide(
        cross, twice_area[:, None], out=np.zeros_like(cross), where=~degenerate[:, None]
    )
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != (p, 3):
            raise FormFactorError(f"normals must have shape ({p}, 3), got {nrm.shape}")
        flip = np.einsum("ij,ij->i", unit, nrm) < 0
        unit[flip] *= -1
        degenerate |= ~np.isfinite(nrm).all(axis=1)
    if degenerate.any():
        logger.warning(
            "%d degenerate (zero-area) patches get zero form factors, first: patch %d",
            int(degenerate.sum()),
            int(np.argmax(degenerate)),
        )
    return tri, unit, area, degenerate


def _candidate_pairs(tri, unit, degenerate, near_factor):
    """Ordered pairs (i, j) that can exchange light, split into near and far.

    Culls i == j, degenerate patches and pairs where j lies wholly behind i's plane or i
    wholly behind j's (coplanar patches included). Returns int64 arrays near_i, near_j,
    far_i, far_j, grouped by row i.
    """
    p = tri.shape[0]
    centers = tri.mean(axis=1)
    edges = tri - np.roll(tri, 1, axis=1)
    diameter = np.linalg.norm(edges, axis=2).max(axis=1)
    offset = np.einsum("ij,ij->i", unit, tri[:, 0])  # plane of i: n_i . x = offset_i
    flat = tri.reshape(-1, 3)
    front = np.empty((p, p), bool)  # front[i, j]: some vertex of j above the plane of i
    near = np.empty((p, p), bool)
    block = max(1, 4_000_000 // (3 * p))
    for s in range(0, p, block):
        rows = slice(s, min(p, s + block))
        # Height of every vertex of every patch above the planes of this block of rows
        h = (flat @ unit[rows].T).reshape(p, 3, -1) - offset[rows]
        front[rows] = (h > PLANE_EPS_M).any(axis=1).T
        d2 = ((centers[rows, None, :] - centers[None, :, :]) ** 2).sum(axis=2)
        reach = near_factor * np.maximum(diameter[rows, None], diameter[None, :])
        near[rows] = d2 < reach**2
    ok = front & front.T
    del front
    ok[degenerate] = False
    ok[:, degenerate] = False
    np.fill_diagonal(ok, False)
    near_i, near_j = np.nonzero(ok & near)
    far_i, far_j = np.nonzero(ok & ~near)
    return near_i, near_j, far_i, far_j


def _evaluate_pairs(ii, jj, X, n, tri, unit, area, caster, ray_offset_m, rng, analytic):
    """f (M, n) for pairs (ii, jj): an estimate of F_ij per point x_k, times visibility.

    ``analytic``: the point-to-triangle form factor at x_k (near pairs); else the
    point-to-point kernel between x_k and a stratified y_k on j (far pairs).
    """
    M = ii.shape[0]
    x = X[ii]  # (M, n, 3)
    nx, ny = unit[ii], unit[jj]  # (M, 3)
    y = _triangle_points(tri[jj], n, rng)  # (M, n, 3)
    if analytic:
        f, y = _point_to_triangle(
            x.reshape(-1, 3),
            np.repeat(nx, n, axis=0),
            np.repeat(tri[jj], n, axis=0),
            np.repeat(ny, n, axis=0),
            y.reshape(-1, 3),
            rng,
        )
        f, y = f.reshape(M, n), y.reshape(M, n, 3)
    else:
        # Point-to-point kernel cos cos / (pi r^2) A_j, broadcast over the n samples
        d = y - x
        r2 = np.einsum("mkc,mkc->mk", d, d)
        cx = np.maximum(np.einsum("mkc,mc->mk", d, nx), 0.0)
        cy = np.maximum(-np.einsum("mkc,mc->mk", d, ny), 0.0)
        f = cx * cy * (area[jj] / math.pi)[:, None] / np.maximum(r2, 1e-300) ** 2
    rays = 0
    if caster is not None:
        # Trace shadow rays from x_k to y_k, both pushed off their surfaces
        pi, ki = np.nonzero(f > 0)
        if pi.size:
            o = x[pi, ki] + ray_offset_m * nx[pi]
            d = y[pi, ki] + ray_offset_m * ny[pi] - o
            dist = np.sqrt(np.einsum("ij,ij->i", d, d))
            blocked = caster.occluded(o, d, 0.0, np.maximum(dist - ray_offset_m, 0.0))
            f[pi[blocked], ki[blocked]] = 0.0
            rays = int(pi.size)
    return f, rays


def hemisphere_hit_fraction(
    tri: np.ndarray,
    unit: np.ndarray,
    degenerate: np.ndarray,
    caster,
    rng: np.random.Generator,
    m: int = 16,
    ray_offset_m: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of each patch's cosine-weighted hemisphere that lands on a patch's front.

    This is the exact row sum of F (sum_j F_ij = 1/A_i int int cos/pi V_front dw dA), measured
    with m x m stratified points on the patch, each paired (in shuffled order) with one of
    m x m stratified cosine-weighted directions (Malley's method), cast by ``intersect``.

    Returns
    -------
    H : float64 (P,) in [0, 1]; 0 for degenerate patches.
    stderr : float64 (P,), binomial standard error with the Laplace estimate
        (hits + 1) / (N + 2), so a closed scene reports about 1/N rather than 0.
    """
    p = tri.shape[0]
    n = m * m
    x = stratified_triangle_points(tri, m, rng)  # (P, n, 3)
    u1, u2 = _unit_square_strata(n, p, rng)
    order = np.argsort(rng.random((p, n)), axis=1)
    u1, u2 = np.take_along_axis(u1, order, 1), np.take_along_axis(u2, order, 1)
    r, phi = np.sqrt(u1), 2.0 * math.pi * u2
    t1, t2 = tangent_frames(unit)
    d = (
        (r * np.cos(phi))[..., None] * t1[:, None]
        + (r * np.sin(phi))[..., None] * t2[:, None]
        + np.sqrt(np.maximum(1.0 - u1, 0.0))[..., None] * unit[:, None]
    )
    live = np.flatnonzero(~degenerate)
    o = (x[live] + ray_offset_m * unit[live, None]).reshape(-1, 3)
    d = d[live].reshape(-1, 3)
    hits = caster.intersect(o, d)
    j = hits.prim_id
    front = j >= 0
    front[front] = (np.einsum("ij,ij->i", d[front], unit[j[front]]) < 0) & ~degenerate[j[front]]
    count = np.zeros(p)
    count[live] = front.reshape(live.size, n).sum(axis=1)
    H = count / n
    laplace = (count + 1.0) / (n + 2.0)
    stderr = np.sqrt(laplace * (1.0 - laplace) / n)
    H[degenerate] = 0.0
    stderr[degenerate] = 0.0
    return H, stderr


def form_factors(
    triangles: np.ndarray,
    caster=None,
    *,
    rng: np.random.Generator,
    normals: np.ndarray | None = None,
    samples_far: int = 4,
    samples_near: int = 64,
    near_factor: float = 2.0,
    hemisphere_strata: int = 24,
    ray_offset_m: float = 1e-4,
    entry_stderr: bool = False,
    max_patches: int = MAX_PATCHES,
) -> FormFactors:
    """Form factors between every pair of triangular patches, visibility included.

    Parameters
    ----------
    triangles : float array (P, 3, 3)
        Vertex coordinates of each patch, metres, world frame; the normal is
        (v1 - v0) x (v2 - v0) unless ``normals`` says otherwise.
    caster : RayCaster or None
        :class:`relight.transport.raycast.RayCaster` built over exactly these triangles, in this
        order
        (``prim_id`` j is patch j); None: no occlusion and no row normalisation.
    rng : numpy Generator
        Source of the stratified sample positions.
    normals : optional float array (P, 3)
        Patch normals; each triangle's orientation is flipped to agree with them.
    samples_far, samples_near : int >= 2 (squares m^2 give jittered grids)
        Points per ordered pair for far and near pairs.
    near_factor : float
        A pair is near when its centre distance < near_factor x the larger patch diameter.
    hemisphere_strata : int
        m: m x m cosine-weighted rays per patch measure its row sum (with a caster).
    ray_offset_m : float
        Shadow rays start and end this far (metres) off their patches.
    entry_stderr : bool
        Also return the standard error of every entry (another P^2 float32).
    max_patches : int
        Refuse above this many patches (dense memory).

    Returns
    -------
    FormFactors

    Raises
    ------
    FormFactorError
        Bad shapes, NaN vertices, sample counts < 2, non-positive ``near_factor`` or
        ``ray_offset_m``, P > ``max_patches``, a caster over other triangles.
    """
    t0 = time.perf_counter()
    tri, unit, area, degenerate = _validate(
        triangles, normals, max_patches, samples_far, samples_near
    )
    p = tri.shape[0]
    for name, value in (("near_factor", near_factor), ("ray_offset_m", ray_offset_m)):
        if not (math.isfinite(value) and value > 0):
            raise FormFactorError(f"{name} must be positive and finite, got {value}")
    if int(hemisphere_strata) != hemisphere_strata or hemisphere_strata < 1:
        raise FormFactorError(f"hemisphere_strata must be an integer >= 1, got {hemisphere_strata}")
    faces = getattr(caster, "faces", None)
    if caster is not None and (faces is None or len(faces) != p):
        raise FormFactorError(
            f"caster must be a RayCaster over the {p} patch triangles in order (prim_id = "
            f"patch index), got {caster!r}"
        )
    near_i, near_j, far_i, far_j = _candidate_pairs(tri, unit, degenerate, near_factor)

    F = np.zeros((p, p), np.float32)
    err = np.zeros((p, p), np.float32) if entry_stderr else None
    part_sum = np.zeros((2, p))  # far, near parts of each row
    row_var = np.zeros(p)
    rays = 0
    pairs = ((far_i, far_j, samples_far), (near_i, near_j, samples_near))
    for part, (ii_all, jj_all, n) in enumerate(pairs):
        # One stratified set of points x_k per patch, shared by all pairs of its row
        X = _triangle_points(tri, n, rng)
        S = np.zeros((p, n))  # per-sample row totals
        step = max(1, SAMPLES_PER_CHUNK // n)
        for s in range(0, ii_all.shape[0], step):
            ii, jj = ii_all[s : s + step], jj_all[s : s + step]
            f, r = _evaluate_pairs(
                ii, jj, X, n, tri, unit, area, caster, ray_offset_m, rng, analytic=part == 1
            )
            rays += r
            F[ii, jj] = f.mean(axis=1)
            if err is not None:
                err[ii, jj] = f.std(axis=1, ddof=1) / math.sqrt(n)
            np.add.at(S, ii, f)
        part_sum[part] = S.mean(axis=1)
        row_var += S.var(axis=1, ddof=1) / n
    raw_row_sum = part_sum.sum(axis=0)
    raw_row_stderr = np.sqrt(row_var)

    if caster is not None:
        # Measure each row's exact sum: the hemisphere coverage by patch fronts
        H, H_stderr = hemisphere_hit_fraction(
            tri, unit, degenerate, caster, rng, hemisphere_strata, ray_offset_m
        )
        rays += int((~degenerate).sum()) * hemisphere_strata**2
        # Combine it with the pair sum (inverse-variance weights) and normalise rows to that
        var_raw = np.maximum(raw_row_stderr**2, MIN_ROW_STDERR**2)
        var_H = np.maximum(H_stderr**2, MIN_ROW_STDERR**2)
        T = (raw_row_sum / var_raw + H / var_H) / (1.0 / var_raw + 1.0 / var_H)
        T = np.where(degenerate, 0.0, T)
        far_sum, near_sum = part_sum
        # The far entries share their points x_k, so they absorb the error of the row
        # (where the far part can: else the whole row is scaled)
        s_far = np.divide(T - near_sum, far_sum, out=np.zeros(p), where=far_sum > 0)
        by_far = (far_sum > 0) & (s_far >= 0.5) & (s_far <= 2.0)
        s_all = np.divide(T, raw_row_sum, out=np.zeros(p), where=raw_row_sum > 0)
        sel = by_far[far_i]
        fi, fj = far_i[sel], far_j[sel]
        F[fi, fj] *= s_far[fi].astype(np.float32)
        F[~by_far] *= s_all[~by_far, None].astype(np.float32)
        if err is not None:
            err[fi, fj] *= s_far[fi].astype(np.float32)
            err[~by_far] *= s_all[~by_far, None].astype(np.float32)
        row_sum = T
        row_stderr = np.where(degenerate, 0.0, np.sqrt(1.0 / (1.0 / var_raw + 1.0 / var_H)))
        # Flag rows whose pair estimates disagree with the measured coverage
        z = np.abs(raw_row_sum - H) / np.maximum(np.hypot(raw_row_stderr, H_stderr), 1e-12)
        if (z > 4).any():
            worst = int(np.argmax(z))
            logger.warning(
                "%d rows: pair sum and hemisphere coverage differ by > 4 standard errors; "
                "worst patch %d: %.4f vs %.4f (leaky or overlapping geometry?)",
                int((z > 4).sum()),
                worst,
                raw_row_sum[worst],
                H[worst],
            )
    else:
        row_sum, row_stderr = raw_row_sum, raw_row_stderr
        by_far = np.zeros(p, bool)

    # Keep every row <= 1 (noise in visibility)
    over = F.sum(axis=1, dtype=np.float64) > 1.0
    if over.any():
        F[over] /= F[over].sum(axis=1, dtype=np.float64, keepdims=True).astype(np.float32)
        row_sum = np.minimum(row_sum, 1.0)
    seconds = time.perf_counter() - t0
    logger.info(
        "form factors: P=%d, %d near + %d far pairs, %d rays, %.1f s, max row stderr %.2e",
        p,
        near_i.shape[0],
        far_i.shape[0],
        rays,
        seconds,
        row_stderr.max(),
    )
    return FormFactors(
        F=F,
        row_sum=row_sum,
        row_stderr=row_stderr,
        raw_row_sum=raw_row_sum,
        raw_row_stderr=raw_row_stderr,
        entry_stderr=err,
        degenerate=degenerate,
        near_pairs=int(near_i.shape[0]),
        far_pairs=int(far_i.shape[0]),
        rays=rays,
        memory_bytes=dense_memory_bytes(p, entry_stderr),
        seconds=seconds,
    )
