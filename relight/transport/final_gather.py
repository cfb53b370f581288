"""Final gathering: indirect irradiance at surface points from the radiosity they see.

The better reading of a radiosity solution than the paper's vertex interpolation (Grosch,
Müller, Kresse 2003, section 4; :mod:`relight.transport.indirect`), and the default of
:mod:`relight.transport.render_view`:

    E_ind(x) = int L(w) cos(theta) dw

estimated with m x m stratified cosine-weighted rays from x (Malley's method: E_ind = mean of
B(y_k) over the hit points y_k). The radiosity at a hit y is, with ``secondary="light"``,
``rho(y) (E_dir(y) + E_ind(y))``: its direct irradiance by one shadow ray to a jittered point
of the light, and only the further bounces E_ind(y) from the solution (interpolated); with
``secondary="radiosity"``, the solution's B(y). Rays are cast against the patches themselves,
so a hit names its patch and barycentrics. Surfaces are one-sided like the form factors: a ray
that meets the back of a patch, or nothing, brings no light.

Points can be grouped (the sub-pixels of one pixel): a group shares one set of m x m strata,
dealt out over its valid points in random order, so every point's estimate is unbiased and
the group's mean is stratified over the whole hemisphere. The standard error reported is the
i.i.d. formula with the variance pooled over the group: it overestimates the error of
stratified samples (a conservative report). :func:`smooth_gathered` then pools the estimates
of neighbouring pixels on one surface (image space), which cuts the per-pixel noise of few
rays per pixel without changing the mean over a region.

The reading of the solution at a hit defaults to ``"constant"`` (the hit patch's own value):
on the shared example room it was slightly more accurate than vertex interpolation, whose
vertex averages mix the lit floor with the patches hidden under a box standing on it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from relight.core.sampling import cosine_directions, tangent_frames
from relight.transport.indirect import (
    IndirectError,
    IndirectLight,
    Interpolation,
    PatchSolution,
    Secondary,
)

logger = logging.getLogger(__name__)

RAYS_PER_CHUNK = 1 << 18
"""Gather rays traced (and shaded) per batch: bounds memory to ~100 MB per thread."""

GATHER_THREADS = min(4, os.cpu_count() or 1)
"""Batches processed at once (their NumPy work overlaps the other batches' ray casts)."""


@dataclass(frozen=True)
class GatherLight:
    """The light as final gathering sees it at the points its rays reach.

    Attributes
    ----------
    direct : callable ``(points (N, 3), normals (N, 3), rng) -> E (N, 3)``
        Direct irradiance by one shadow ray per point to a point of the light drawn with
        ``rng`` (visibility included). It is called from several threads at once, each with
        its own generator.
    """

    direct: Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]


def _interpolate(
    triangles: np.ndarray, values: np.ndarray, patch: np.ndarray, u: np.ndarray, v: np.ndarray
) -> np.ndarray:
    """Linear interpolation of vertex values (P_v, 3) in valid patches (no checks), (K, 3)."""
    c = triangles[patch]
    return (
        (1.0 - u - v)[:, None] * values[c[:, 0]]
        + u[:, None] * values[c[:, 1]]
        + v[:, None] * values[c[:, 2]]
    )


def _radiosity_at_hits(
    solution: PatchSolution,
    points: np.ndarray,
    patch: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    secondary: Secondary,
    interpolation: Interpolation,
    light: GatherLight | None,
    rng: np.random.Generator,
) -> np.ndarray:
    """B at hit points on the front of patches, (K, 3): see the module docstring."""
    if secondary == "radiosity":
        if interpolation == "constant":
            return solution.B[patch]
        return _interpolate(solution.patches.triangles, solution.B_vertex, patch, u, v)
    if interpolation == "constant":
        E_ind = solution.E_indirect[patch]
    else:
        tri = solution.patches.triangles
        E_ind = _interpolate(tri, solution.E_indirect_vertex, patch, u, v)
    E_dir = light.direct(points, solution.patches.normals[patch], rng)
    return solution.reflectance[patch] * (E_dir + E_ind)


@dataclass(frozen=True)
class _GatherJob:
    """What every chunk of one gather reads: the points, their frames, how strata are dealt,
    the solution and how it is read at a hit. ``frames`` is (3, G*S, 3): tangents and normal
    of every valid point; ``slots`` (G, S) lists each group's valid points first."""

    flat_x: np.ndarray
    frames: np.ndarray
    slots: np.ndarray
    count_valid: np.ndarray
    S: int
    m: int
    solution: PatchSolution
    secondary: Secondary
    interpolation: Interpolation
    light: GatherLight | None
    ray_offset_m: float


@dataclass(frozen=True)
class _GatherSums:
    """What the chunks write (disjoint rows): per point the sum of its rays' values and their
    count, per group the variance of its rays' values."""

    E_sum: np.ndarray
    count: np.ndarray
    group_var: np.ndarray


def _check_points(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals as float64 arrays of one shape (..., 3)."""
    x = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if x.shape[-1:] != (3,) or n.shape != x.shape:
        raise IndirectError(f"points and normals must both be (..., 3), got {x.shape}, {n.shape}")
    return x, n


def _check_gather(
    points: np.ndarray,
    normals: np.ndarray,
    valid: np.ndarray | None,
    strata: int,
    secondary: Secondary,
    interpolation: Interpolation,
    light: GatherLight | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Points and normals as (G, S, 3), the valid mask (G, S) and whether the input was flat;
    :class:`IndirectError` for bad input."""
    x, n = _check_points(points, normals)
    single = x.ndim == 2
    if single:
        x, n = x[:, None], n[:, None]
    if x.ndim != 3:
        raise IndirectError(f"points must be (N, 3) or (G, S, 3), got {np.shape(points)}")
    G, S = x.shape[:2]
    ok = np.ones((G, S), bool) if valid is None else np.asarray(valid, bool).reshape(G, S)
    if not np.isfinite(x[ok]).all() or not np.isfinite(n[ok]).all():
        raise IndirectError("points or normals are NaN or inf at a valid point")
    if (np.einsum("ij,ij->i", n[ok], n[ok]) < 1e-24).any():
        raise IndirectError("a valid point has a zero normal (a zero-area triangle?)")
    if int(strata) < 1:
        raise IndirectError(f"strata must be >= 1, got {strata}")
    if secondary not in ("light", "radiosity"):
        raise IndirectError(f"secondary must be 'light' or 'radiosity', got {secondary!r}")
    if interpolation not in ("vertex", "constant"):
        raise IndirectError(f"interpolation must be 'vertex' or 'constant', got {interpolation!r}")
    if secondary == "light" and light is None:
        raise IndirectError("secondary='light' needs a GatherLight (the light to relight hits)")
    return x, n, ok, single


def _point_frames(n: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(3, G*S, 3): unit tangents t1, t2 and the unit normal of every valid point (0 else)."""
    G, S = ok.shape
    flat_n = n.reshape(-1, 3)
    sel = ok.ravel()
    frames = np.zeros((3, G * S, 3))
    unit = flat_n[sel] / np.sqrt(np.einsum("ij,ij->i", flat_n[sel], flat_n[sel]))[:, None]
    frames[0, sel], frames[1, sel] = tangent_frames(unit)
    frames[2, sel] = unit
    return frames


def _gather_chunk(
    job: _GatherJob, sums: _GatherSums, g: np.ndarray, chunk_rng: np.random.Generator
) -> None:
    """Cast and shade the rays of groups ``g``; write their points' sums (disjoint rows)."""
    S, m = job.S, job.m
    K = m * m
    if S == 1:
        order = np.broadcast_to(np.arange(K), (g.size, K))  # one point takes every stratum
    else:
        order = np.argsort(chunk_rng.random((g.size, K)), axis=1)
    slot = np.take_along_axis(
        job.slots[g], np.arange(K)[None, :] % job.count_valid[g, None], axis=1
    )
    local = (np.arange(g.size)[:, None] * S + slot).ravel()  # point of every ray, in chunk
    owner = (g[:, None] * S + slot).ravel()  # the same, flat over all points
    nrm = job.frames[2, owner]
    basis = (job.frames[0, owner], job.frames[1, owner], nrm)
    d = cosine_directions(basis, order.ravel(), m, chunk_rng)
    o = job.flat_x[owner] + job.ray_offset_m * nrm
    value = _trace_gather_rays(job, o, d, chunk_rng)

    # Accumulate per point; pool the variance over each group's rays
    rows = (g[:, None] * S + np.arange(S)[None, :]).ravel()
    for c in range(3):
        sums.E_sum[rows, c] = np.bincount(local, weights=value[:, c], minlength=g.size * S)
    sums.count[rows] = np.bincount(local, minlength=g.size * S)
    vals = value.reshape(g.size, K, 3)
    # (one ray per group has no variance estimate: its own square is the bound used)
    sums.group_var[g] = vals.var(axis=1, ddof=1) if K > 1 else vals[:, 0] ** 2


def _trace_gather_rays(
    job: _GatherJob, o: np.ndarray, d: np.ndarray, chunk_rng: np.random.Generator
) -> np.ndarray:
    """(R, 3): the radiosity each gather ray brings back; only patch fronts carry any."""
    solution = job.solution
    hits = solution.caster.intersect(o, d)
    value = np.zeros((o.shape[0], 3))
    front = hits.prim_id >= 0
    pid = hits.prim_id[front]
    front[front] = np.einsum("ij,ij->i", d[front], solution.patches.normals[pid]) < 0
    k = np.flatnonzero(front)
    if k.size:
        pid = hits.prim_id[k]
        y = o[k] + hits.t[k, None].astype(np.float64) * d[k]
        u = hits.u[k].astype(np.float64)
        v = hits.v[k].astype(np.float64)
        value[k] = _radiosity_at_hits(
            solution, y, pid, u, v, job.secondary, job.interpolation, job.light, chunk_rng
        )
    return value


def _run_chunks(
    job: _GatherJob, sums: _GatherSums, live: np.ndarray, rng: np.random.Generator
) -> None:
    """Chunks of groups on a few threads (NumPy and Embree release the GIL), one rng each."""
    step = max(1, RAYS_PER_CHUNK // (job.m * job.m))
    chunks = [live[i : i + step] for i in range(0, live.size, step)]
    rngs = rng.spawn(len(chunks))

    def run(g: np.ndarray, r: np.random.Generator) -> None:
        _gather_chunk(job, sums, g, r)

    if len(chunks) > 1 and GATHER_THREADS > 1:
        with ThreadPoolExecutor(max_workers=GATHER_THREADS) as pool:
            for _ in pool.map(run, chunks, rngs):
                pass
    else:
        for g, r in zip(chunks, rngs, strict=True):
            run(g, r)


def gather_indirect(
    points: np.ndarray,
    normals: np.ndarray,
    solution: PatchSolution,
    *,
    rng: np.random.Generator,
    strata: int = 6,
    valid: np.ndarray | None = None,
    secondary: Secondary = "light",
    interpolation: Interpolation = "constant",
    light: GatherLight | None = None,
    ray_offset_m: float = 1e-4,
) -> IndirectLight:
    """Final gathering: indirect irradiance at points from the radiosity they see.

    Parameters
    ----------
    points : float (G, S, 3) or (N, 3), metres, world
        Surface points, in G groups of S points (e.g. the sub-pixels of G pixels); (N, 3)
        means N groups of one point.
    normals : float, same shape, unit normals on the side the light is gathered from
    solution : PatchSolution
    rng : numpy Generator (ray jitter, the dealing of strata, the light's samples)
    strata : int m >= 1: each group casts m x m rays
    valid : bool (G, S) or (N,), optional: points to gather for (others get 0, no rays)
    secondary : ``"light"`` (direct light at each hit by one shadow ray; needs ``light``) or
        ``"radiosity"`` (the solution's B at each hit)
    interpolation : ``"vertex"`` or ``"constant"``: how the solution is read at a hit
    light : GatherLight, required for ``secondary="light"``
    ray_offset_m : float > 0, metres

    Returns
    -------
    IndirectLight with ``E``, ``stderr`` of the points' shape and ``rays`` per point.

    Raises
    ------
    IndirectError
        Shapes, non-finite points, ``strata`` < 1, a missing light, unknown options.
    """
    x, n, ok, single = _check_gather(
        points, normals, valid, strata, secondary, interpolation, light
    )
    G, S = ok.shape
    sums = _GatherSums(np.zeros((G * S, 3)), np.zeros(G * S, np.int64), np.zeros((G, 3)))
    # Deal every group's strata over its valid points in random order
    count_valid = ok.sum(axis=1)
    live = np.flatnonzero(count_valid > 0)
    slots = np.argsort(~ok, axis=1, kind="stable")  # valid points first, in order
    job = _GatherJob(
        x.reshape(-1, 3),
        _point_frames(n, ok),
        slots,
        count_valid,
        S,
        int(strata),
        solution,
        secondary,
        interpolation,
        light,
        ray_offset_m,
    )
    _run_chunks(job, sums, live, rng)

    count = sums.count
    E = np.divide(
        sums.E_sum, count[:, None], out=np.zeros_like(sums.E_sum), where=count[:, None] > 0
    )
    pooled = np.repeat(sums.group_var, S, axis=0)
    stderr = np.sqrt(
        np.divide(pooled, count[:, None], out=np.zeros_like(pooled), where=count[:, None] > 0)
    )
    shape = (G, 3) if single else (G, S, 3)
    logger.debug("gathered %d rays for %d points", int(count.sum()), int(ok.sum()))
    return IndirectLight(
        E=E.reshape(shape),
        stderr=stderr.reshape(shape),
        rays=count.reshape(shape[:-1]),
    )


def smooth_gathered(
    gathered: IndirectLight,
    point: np.ndarray,
    normal: np.ndarray,
    surface_id: np.ndarray,
    radius: int,
    *,
    normal_cos: float = 0.95,
    plane_slope: float = 0.1,
) -> IndirectLight:
    """Pool gathered irradiance over neighbouring samples of the same surface (image space).

    Final gathering with few rays per pixel is noisy, while indirect light varies slowly
    over a surface: each sample's estimate is replaced by the ray-weighted mean over the
    samples of a (2 radius + 1)^2 window that lie on the same surface (same ``surface_id``,
    normals within ``acos(normal_cos)``, the offset between the points within
    ``plane_slope`` of the sample's tangent plane). A symmetric window cancels the
    first-order change of the irradiance across it; where the window is cut by an edge the
    estimate leans by at most ``radius`` samples towards the side kept.

    Parameters
    ----------
    gathered : IndirectLight with ``E``, ``stderr`` (Hs, Ws, 3) and ``rays`` (Hs, Ws)
    point, normal : float (Hs, Ws, 3), world metres and unit normals of the samples
    surface_id : int (Hs, Ws), equal on one surface, -1 where there is no sample
    radius : int >= 0, window half-width in samples (0: no pooling)

    Returns
    -------
    IndirectLight, pooled; ``rays`` counts the rays pooled into each sample.
    """
    if radius < 0:
        raise IndirectError(f"radius must be >= 0, got {radius}")
    E = np.asarray(gathered.E, dtype=np.float64)
    n_rays = np.asarray(gathered.rays, dtype=np.float64)
    if E.ndim != 3 or n_rays.shape != E.shape[:2] or point.shape != E.shape:
        raise IndirectError(f"gathered buffers must be (Hs, Ws, 3) images, got {E.shape}")
    if radius == 0:
        return gathered
    h, w = n_rays.shape
    # Per-ray variance back from each sample's standard error, as sums over its rays
    ray_var = np.asarray(gathered.stderr, dtype=np.float64) ** 2 * n_rays[..., None]
    total = np.zeros_like(E)
    total_var = np.zeros_like(E)
    weight = np.zeros((h, w))
    pad = radius
    P = np.pad(point, ((pad, pad), (pad, pad), (0, 0)))
    N = np.pad(normal, ((pad, pad), (pad, pad), (0, 0)))
    ID = np.pad(surface_id, pad, constant_values=-1)
    S = np.pad(E * n_rays[..., None], ((pad, pad), (pad, pad), (0, 0)))
    V = np.pad(ray_var * n_rays[..., None], ((pad, pad), (pad, pad), (0, 0)))
    R = np.pad(n_rays, pad)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            win = (slice(pad + dy, pad + dy + h), slice(pad + dx, pad + dx + w))
            offset = P[win] - point
            same = (ID[win] == surface_id) & (surface_id >= 0)
            same &= np.einsum("ijk,ijk->ij", N[win], normal) >= normal_cos
            dist = np.sqrt(np.einsum("ijk,ijk->ij", offset, offset))
            same &= np.abs(np.einsum("ijk,ijk->ij", offset, normal)) <= plane_slope * dist
            wgt = np.where(same, R[win], 0.0)
            weight += wgt
            total += np.where(same[..., None], S[win], 0.0)
            total_var += np.where(same[..., None], V[win], 0.0)
    ok = weight > 0
    E_out = np.where(ok[..., None], total / np.where(ok, weight, 1.0)[..., None], E)
    se = np.where(
        ok[..., None], np.sqrt(total_var) / np.where(ok, weight, 1.0)[..., None], gathered.stderr
    )
    return IndirectLight(E=E_out, stderr=se, rays=weight.astype(np.int64))
