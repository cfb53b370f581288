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
With a caster, each row's exact sum (the hemisphere coverage by patch fronts) is measured and
combined with the sum of the pair estimates, whose error comes from the per-sample row totals
S_ik = sum_j f_ijk; the row is scaled to it (:mod:`relight.transport.form_factor_rows`).
``row_stderr`` is the error of that sum; ``raw_row_sum`` / ``raw_row_stderr`` keep the pair
estimates' own, so their agreement can be checked. ``entry_stderr`` (optional, P x P) is each
entry's standard error. All use the i.i.d. formula, which overestimates the error of
stratified samples: a conservative report. Rows are kept <= 1. The analytic point-to-triangle
form factor is :mod:`relight.transport.point_to_triangle`.

F is dense float32 (P^2 x 4 bytes: 33 MB at 2,873 patches); above ``max_patches`` this module
refuses, naming the memory: a hierarchy (clustering / hierarchical radiosity) is not
implemented. The parameters, with their units and defaults, are those of :func:`form_factors`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from relight.core.sampling import triangle_strata
from relight.transport.form_factor_rows import (
    PairEstimates,
    cap_rows,
    hemisphere_hit_fraction,
    normalise_rows,
)
from relight.transport.point_to_triangle import point_to_triangle_with_targets
from relight.transport.ray_batches import RayQueries

logger = logging.getLogger(__name__)

MAX_PATCHES = 10_000
"""Largest P for a dense F (400 MB float32); above it a hierarchy would be needed."""

MIN_AREA_M2 = 1e-12
"""Patches smaller than this (m^2) are degenerate: their rows and columns of F are 0."""

SAMPLES_PER_CHUNK = 1_000_000
"""Point pairs evaluated (and shadow rays cast) per batch."""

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


@dataclass(frozen=True)
class PatchTriangles:
    """P patches checked for the form factors.

    Attributes
    ----------
    tri : float64 (P, 3, 3), vertices, metres, world frame
    unit : float64 (P, 3), unit normals (0 for degenerate patches)
    area : float64 (P,), m^2
    degenerate : bool (P,), zero-area (or non-finite-normal) patches
    """

    tri: np.ndarray
    unit: np.ndarray
    area: np.ndarray
    degenerate: np.ndarray


@dataclass(frozen=True)
class CandidatePairs:
    """Ordered pairs (i, j) that can exchange light, grouped by row i (int64 arrays)."""

    near_i: np.ndarray
    near_j: np.ndarray
    far_i: np.ndarray
    far_j: np.ndarray


def _check_triangles(triangles: np.ndarray, max_patches: int) -> np.ndarray:
    """The triangles float64 (P, 3, 3), checked for shape, size and finite vertices."""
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
    return tri


def _check_samples(samples_far: int, samples_near: int) -> None:
    for name, s in (("samples_far", samples_far), ("samples_near", samples_near)):
        if int(s) != s or s < 2:
            raise FormFactorError(
                f"{name} must be an integer >= 2 (so that the error can be estimated), got {s}"
            )


def _patch_triangles(tri: np.ndarray, normals: np.ndarray | None) -> PatchTriangles:
    """Unit normals (flipped to agree with ``normals``), areas and degenerate patches."""
    p = tri.shape[0]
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
    return PatchTriangles(tri, unit, area, degenerate)


def _check_options(
    p: int, caster: RayQueries | None, near_factor: float, ray_offset_m: float, strata: int
) -> None:
    """The scalar options, and a caster over exactly the P patch triangles."""
    for name, value in (("near_factor", near_factor), ("ray_offset_m", ray_offset_m)):
        if not (math.isfinite(value) and value > 0):
            raise FormFactorError(f"{name} must be positive and finite, got {value}")
    if int(strata) != strata or strata < 1:
        raise FormFactorError(f"hemisphere_strata must be an integer >= 1, got {strata}")
    faces = getattr(caster, "faces", None)
    if caster is not None and (faces is None or len(faces) != p):
        raise FormFactorError(
            f"caster must be a RayCaster over the {p} patch triangles in order (prim_id = "
            f"patch index), got {caster!r}"
        )


def _candidate_pairs(patches: PatchTriangles, near_factor: float) -> CandidatePairs:
    """Ordered pairs (i, j) that can exchange light, split into near and far.

    Culls i == j, degenerate patches and pairs where j lies wholly behind i's plane or i
    wholly behind j's (coplanar patches included).
    """
    tri, unit = patches.tri, patches.unit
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
    ok[patches.degenerate] = False
    ok[:, patches.degenerate] = False
    np.fill_diagonal(ok, False)
    near_i, near_j = np.nonzero(ok & near)
    far_i, far_j = np.nonzero(ok & ~near)
    return CandidatePairs(near_i, near_j, far_i, far_j)


def _pair_kernel(
    jj: np.ndarray,
    x: np.ndarray,
    nx: np.ndarray,
    ny: np.ndarray,
    patches: PatchTriangles,
    rng: np.random.Generator,
    analytic: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Unoccluded estimates f (M, n) of F_ij per point x_k (M, n, 3), and their targets y_k.

    ``jj`` (M,): the patches j; ``nx``, ``ny`` (M, 3): the unit normals of i and j.
    ``analytic``: the point-to-triangle form factor at x_k (near pairs); else the
    point-to-point kernel between x_k and a stratified y_k on j (far pairs).
    """
    M, n = x.shape[:2]
    tri = patches.tri
    y = triangle_strata(tri[jj], n, rng)  # (M, n, 3)
    if analytic:
        f, y = point_to_triangle_with_targets(
            x.reshape(-1, 3),
            np.repeat(nx, n, axis=0),
            np.repeat(tri[jj], n, axis=0),
            np.repeat(ny, n, axis=0),
            y.reshape(-1, 3),
            rng,
        )
        return f.reshape(M, n), y.reshape(M, n, 3)
    # Point-to-point kernel cos cos / (pi r^2) A_j, broadcast over the n samples
    d = y - x
    r2 = np.einsum("mkc,mkc->mk", d, d)
    cx = np.maximum(np.einsum("mkc,mc->mk", d, nx), 0.0)
    cy = np.maximum(-np.einsum("mkc,mc->mk", d, ny), 0.0)
    f = cx * cy * (patches.area[jj] / math.pi)[:, None] / np.maximum(r2, 1e-300) ** 2
    return f, y


def _shadow(
    f: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    nx: np.ndarray,
    ny: np.ndarray,
    caster: RayQueries,
    ray_offset_m: float,
) -> int:
    """Zero the estimates f (M, n) whose segment x_k -> y_k is blocked; the rays cast."""
    # Trace shadow rays from x_k to y_k, both pushed off their surfaces
    pi, ki = np.nonzero(f > 0)
    if not pi.size:
        return 0
    o = x[pi, ki] + ray_offset_m * nx[pi]
    d = y[pi, ki] + ray_offset_m * ny[pi] - o
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    blocked = caster.occluded(o, d, 0.0, np.maximum(dist - ray_offset_m, 0.0))
    f[pi[blocked], ki[blocked]] = 0.0
    return int(pi.size)


@dataclass(frozen=True)
class _Sampling:
    """How the pairs are sampled: points per far / near pair, shadows, random source."""

    samples_far: int
    samples_near: int
    caster: RayQueries | None
    ray_offset_m: float
    entry_stderr: bool
    rng: np.random.Generator


def _estimate_pairs(
    patches: PatchTriangles, pairs: CandidatePairs, how: _Sampling
) -> PairEstimates:
    """Monte Carlo estimates of every candidate pair, visibility included, and row sums."""
    p = patches.tri.shape[0]
    F = np.zeros((p, p), np.float32)
    err = np.zeros((p, p), np.float32) if how.entry_stderr else None
    part_sum = np.zeros((2, p))  # far, near parts of each row
    row_var = np.zeros(p)
    rays = 0
    parts = (
        (pairs.far_i, pairs.far_j, how.samples_far),
        (pairs.near_i, pairs.near_j, how.samples_near),
    )
    for part, (ii_all, jj_all, n) in enumerate(parts):
        # One stratified set of points x_k per patch, shared by all pairs of its row
        X = triangle_strata(patches.tri, n, how.rng)
        S = np.zeros((p, n))  # per-sample row totals
        step = max(1, SAMPLES_PER_CHUNK // n)
        for s in range(0, ii_all.shape[0], step):
            ii, jj = ii_all[s : s + step], jj_all[s : s + step]
            x = X[ii]  # (M, n, 3)
            nx, ny = patches.unit[ii], patches.unit[jj]  # (M, 3)
            f, y = _pair_kernel(jj, x, nx, ny, patches, how.rng, analytic=part == 1)
            if how.caster is not None:
                rays += _shadow(f, x, y, nx, ny, how.caster, how.ray_offset_m)
            F[ii, jj] = f.mean(axis=1)
            if err is not None:
                err[ii, jj] = f.std(axis=1, ddof=1) / math.sqrt(n)
            np.add.at(S, ii, f)
        part_sum[part] = S.mean(axis=1)
        row_var += S.var(axis=1, ddof=1) / n
    return PairEstimates(
        F=F,
        entry_stderr=err,
        part_sum=part_sum,
        raw_row_sum=part_sum.sum(axis=0),
        raw_row_stderr=np.sqrt(row_var),
        far_i=pairs.far_i,
        far_j=pairs.far_j,
        rays=rays,
    )


def _row_sums(
    est: PairEstimates,
    patches: PatchTriangles,
    how: _Sampling,
    strata: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Each row's sum and its standard error (P,), and all the rays cast.

    Without a caster, the pair sums. With one, measure each row's exact sum, the hemisphere
    coverage by patch fronts; combine it with the pair sum (inverse-variance weights) and
    scale the rows of ``est.F`` to that.
    """
    if how.caster is None:
        return est.raw_row_sum, est.raw_row_stderr, est.rays
    H, H_stderr = hemisphere_hit_fraction(
        patches.tri,
        patches.unit,
        patches.degenerate,
        how.caster,
        how.rng,
        strata,
        how.ray_offset_m,
    )
    rays = est.rays + int((~patches.degenerate).sum()) * strata**2
    row_sum, row_stderr = normalise_rows(est, H, H_stderr, patches.degenerate)
    return row_sum, row_stderr, rays


def form_factors(
    triangles: np.ndarray,
    caster: RayQueries | None = None,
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
        :class:`relight.transport.raycast.RayCaster` built over exactly these triangles, in
        this order (``prim_id`` j is patch j); None: no occlusion and no row normalisation.
    rng : numpy Generator, the source of the stratified sample positions
    normals : optional float array (P, 3)
        Patch normals; each triangle's orientation is flipped to agree with them.
    samples_far, samples_near : int >= 2, points per ordered far / near pair (squares m^2
        give jittered grids, other counts Latin hypercubes)
    near_factor : a pair is near when its centre distance < near_factor x the larger
        patch diameter
    hemisphere_strata : m: m x m cosine-weighted rays per patch measure its row sum
    ray_offset_m : shadow rays start and end this far (metres) off their patches
    entry_stderr : also return the standard error of every entry (another P^2 float32)
    max_patches : refuse above this many patches (dense memory)

    Raises
    ------
    FormFactorError
        Bad shapes, NaN vertices, sample counts < 2, non-positive ``near_factor`` or
        ``ray_offset_m``, P > ``max_patches``, a caster over other triangles.
    """
    t0 = time.perf_counter()
    tri = _check_triangles(triangles, max_patches)
    _check_samples(samples_far, samples_near)
    patches = _patch_triangles(tri, normals)
    p = tri.shape[0]
    _check_options(p, caster, near_factor, ray_offset_m, hemisphere_strata)
    pairs = _candidate_pairs(patches, near_factor)
    how = _Sampling(samples_far, samples_near, caster, ray_offset_m, entry_stderr, rng)
    est = _estimate_pairs(patches, pairs, how)
    row_sum, row_stderr, rays = _row_sums(est, patches, how, hemisphere_strata)
    # Keep every row <= 1 (noise in visibility)
    row_sum = cap_rows(est.F, row_sum)
    seconds = time.perf_counter() - t0
    near, far = int(pairs.near_i.shape[0]), int(pairs.far_i.shape[0])
    logger.info(
        "form factors: P=%d, %d near + %d far pairs, %d rays, %.1f s, max row stderr %.2e",
        p,
        near,
        far,
        rays,
        seconds,
        row_stderr.max(),
    )
    return FormFactors(
        F=est.F,
        row_sum=row_sum,
        row_stderr=row_stderr,
        raw_row_sum=est.raw_row_sum,
        raw_row_stderr=est.raw_row_stderr,
        entry_stderr=est.entry_stderr,
        degenerate=patches.degenerate,
        near_pairs=near,
        far_pairs=far,
        rays=rays,
        memory_bytes=dense_memory_bytes(p, entry_stderr),
        seconds=seconds,
    )
