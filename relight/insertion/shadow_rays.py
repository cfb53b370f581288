"""The direct light inserted objects take from surface points: jittered shadow rays, fused.

Grosch, Müller, Kresse 2003, section 3.1: after an insertion, a pixel's direct light is its
unoccluded direct light weighted with the visibility of the light's jittered grid, recomputed
only where the objects may block it. Here that update is done for points (pixels of the
Pixel Data Array, sub-pixels, patch points) by shadow rays:

* :func:`direct_change` (the update's core): every light sample is cast at the objects
  first, each in its own frame; only the rays an object blocks are cast at the scene; the
  change is exactly 0 where no object blocks a ray. :func:`adaptive_direct_change` chooses
  the rays per point by the paper's variance oracle;
* :func:`direct_visibility` (an object's own pixels, its patches): the unoccluded light
  from the light's centre times the visibility of the samples, scene and objects together;
* :func:`direct_one_sample`: one jittered sample (a gather ray's secondary light).

The passes are fused for speed: the light's sample points are named by flat indices
(:func:`light_sample_index`, the sampler's own hash) into one table per frame, segments are
built by gathers and in-place passes over chunks of :data:`RAYS_PER_CHUNK` rays (their
temporaries stay in cache), and the chunks run on :data:`THREADS` threads, each casting its
rays itself (:func:`_segments_blocked`), so one chunk's NumPy passes overlap another's
traversal.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from relight.core.sampling import LightSampler
from relight.transport.direct_light import MIN_DISTANCE_M
from relight.transport.raycast import CompositeCaster, ObjectInstance, RayCaster


class ShadowRayError(ValueError):
    """Bad input to a shadow-ray pass (shapes, non-finite points, a bad intensity function)."""


RAYS_PER_CHUNK = 1 << 16
"""Shadow rays set up (and cast) per chunk: few enough for their temporaries to stay in
cache, many enough for the per-chunk overhead (~60 NumPy calls) not to count."""

MIN_RAYS_PER_JOB = 1 << 13
"""Chunks of fewer rays are not worth a thread of their own."""

THREADS = os.cpu_count() or 1
"""Threads the chunks of the shadow-ray passes run on."""

_POOL_PREFIX = "shadow-rays"
_POOL = ThreadPoolExecutor(max_workers=THREADS, thread_name_prefix=_POOL_PREFIX)
"""Their pool (its own: a job casts its rays in its own thread, see
:func:`_segments_blocked`; threads start on first use)."""

LIGHT_POINTS_PER_CELL = 8
"""Precomputed random points per finest cell of the light's box (paper, section 3.1)."""


@dataclass(frozen=True)
class LightModel:
    """The light as insertion uses it: intensity and the jittered grid of its box.

    Attributes
    ----------
    intensity_fn : ``I(dir_in_world (N, 3) unit, from the light) -> (N, 3)`` RGB, photo
        radiance units x m^2 (e.g. a :class:`relight.core.goniometric.Goniometric`'s
        ``intensity_world`` in its frame)
    sampler : LightSampler over the light's box
    """

    intensity_fn: Callable[[np.ndarray], np.ndarray]
    sampler: LightSampler

    @property
    def min_distance_m(self) -> float:
        """The clamp on r of :func:`relight.transport.direct_light.direct_irradiance`."""
        return max(MIN_DISTANCE_M, 0.5 * float(self.sampler.extent.max()))

    def samples_for(self, n: int, at_least: int = 1) -> int:
        """The sample count used for n asked: 1 for a point light, else n clipped to
        [at_least, the grid's cells] (:func:`relight.transport.direct_light.direct_irradiance`
        needs 2
        to estimate its error)."""
        if self.sampler.is_point:
            return 1
        return max(int(at_least), min(int(n), self.sampler.max_samples))


def make_light(
    intensity_fn: Callable[[np.ndarray], np.ndarray],
    position: np.ndarray,
    extent: np.ndarray | None,
    max_rays: int,
    rng: np.random.Generator,
) -> LightModel:
    """A :class:`LightModel` whose grid is split finely enough for ``max_rays`` samples."""
    levels = max(1, int(math.ceil(math.log2(max(int(max_rays), 2)))))
    return LightModel(
        intensity_fn, LightSampler(position, extent, levels, LIGHT_POINTS_PER_CELL, rng)
    )


@dataclass(frozen=True)
class DirectChange:
    """The change of direct irradiance at N points when the objects are inserted.

    Attributes
    ----------
    dE : float64 (N, 3), E_with - E_without (<= 0), photo radiance units
    stderr : float64 (N, 3), its standard error over the light samples
    n_samples : int64 (N,), light samples used per point
    changed : bool (N,), some sample was blocked by an object and not by the scene
    object_rays, scene_rays : int, rays cast at the objects and at the scene
    """

    dE: np.ndarray
    stderr: np.ndarray
    n_samples: np.ndarray
    changed: np.ndarray
    object_rays: int
    scene_rays: int

    @property
    def rays(self) -> int:
        return self.object_rays + self.scene_rays


def check_points(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points float64 (N, 3) and their normals made unit; raises on non-finite or zero ones."""
    x = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or n.shape != x.shape:
        raise ShadowRayError(f"points and normals must both be (N, 3), got {x.shape}, {n.shape}")
    length = np.sqrt(_dot_rows(n, n))
    if not (np.isfinite(x.sum()) and np.isfinite(length.sum()) and (length >= 1e-12).all()):
        bad = ~np.isfinite(x).all(axis=1) | ~np.isfinite(length) | (length < 1e-12)
        raise ShadowRayError(
            f"{int(bad.sum())} points or normals are not finite or zero (first: {np.argmax(bad)})"
        )
    return x, n / length[:, None]


def light_sample_index(sampler: LightSampler, n: int, keys: np.ndarray) -> np.ndarray:
    """int64 (N, n): the sampler's light points for ``keys`` as flat indices into
    :func:`light_points` (:meth:`LightSampler.sample_index`)."""
    return sampler.sample_index(n, keys)


def light_points(sampler: LightSampler) -> np.ndarray:
    """float64 (P, 3) world metres: the table :func:`light_sample_index` indexes."""
    if sampler.is_point:
        return sampler.position[None, :]
    return sampler.points.reshape(-1, 3)


def _affine(points: np.ndarray, m: np.ndarray, translate: bool = True) -> np.ndarray:
    """float64 (N, 3): points (N, 3) mapped by the affine 4x4 ``m`` (vectors: its linear part
    only, ``translate=False``), one output coordinate at a time (no BLAS threads, no
    broadcasting over rows of 3)."""
    p = [points[:, a] for a in range(3)]
    out = np.empty((points.shape[0], 3))
    for r in range(3):
        out[:, r] = m[r, 0] * p[0] + m[r, 1] * p[1] + m[r, 2] * p[2]
        if translate:
            out[:, r] += m[r, 3]
    return out


def _dot_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products (N,) of (N, 3) arrays (column by column: faster than einsum)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _unit_rows(d: np.ndarray) -> np.ndarray:
    """Normalise the rows of ``d`` (N, 3) in place; returns their lengths (N,)."""
    length = np.sqrt(_dot_rows(d, d))
    d /= length[:, None]
    return length


def _segments_blocked(caster: RayCaster, origins: np.ndarray, d: np.ndarray, t_end) -> np.ndarray:
    """bool (N,): the caster's mesh meets origin + t d for some t in [0, t_end].

    origins, d : float32 (N, 3) C-contiguous in the caster's frame, d of any non-zero length
    (t in units of it: t_end = 1 ends at origin + d); t_end : float or float32 (N,).

    Cast serially in the calling thread (the shadow-ray passes run their chunks on
    :data:`_POOL`; the ray caster's own pool would split each chunk again), without the ray
    caster's checks and normalisation (the rays are built from checked points and the
    light's finite box): :meth:`RayCaster.occluded_segments`.
    """
    return caster.occluded_segments(origins, d, t_end)


def _blocked_by_objects(o: np.ndarray, index: np.ndarray, frames: list) -> tuple[np.ndarray, int]:
    """bool (m n,): which segments from the origins to their light points an object blocks.

    o : float64 (m, 3) world ray origins; index : int64 (m n,) light points (flat, point
    major); frames : per object (its caster, its object_from_world, the light's points in its
    frame float32 (P, 3)). Each segment is cast in the object's frame (an affine map keeps
    points on it), from the origin to the light point; a segment one object blocks skips the
    next. Returns the mask and the rays cast.
    """
    n = index.size // o.shape[0]
    blocked = np.zeros(index.size, bool)
    rays = 0
    for caster, object_from_world, table in frames:
        o_k = _affine(o, object_from_world).astype(np.float32)
        if rays == 0:
            todo = None
            origins = np.repeat(o_k, n, axis=0)
            d = np.take(table, index, axis=0)
        else:
            todo = np.flatnonzero(~blocked)
            if todo.size == 0:
                break
            origins = np.take(o_k, todo // n, axis=0)
            d = np.take(table, np.take(index, todo), axis=0)
        d -= origins
        b = _segments_blocked(caster, origins, d, 1.0)
        rays += int(b.size)
        if todo is None:
            blocked = b
        else:
            blocked[todo] = b
    return blocked, rays


def direct_change(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    n_samples: int,
    light: LightModel,
    objects: list[ObjectInstance],
    scene: RayCaster,
    ray_offset_m: float,
    scene_free: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
) -> DirectChange:
    """The direct light the objects take from surface points (shadow rays, fused passes).

    Every sample k of the light's jittered grid is cast at the objects first (each in its own
    frame, from the offset origin to the light point); only the rays an object blocks are
    cast at the scene (stopping ``ray_offset_m`` short of the light). The light lost is
    ``dE = -I(w_c) sum_k w_k cos_k / r_k^2`` over the samples blocked by an object and not by
    the scene, with the goniometric taken toward the light's centre once per point (as the
    paper's unoccluded form factor; it changes little over a light box of a few centimetres)
    and the distance clamped like :func:`relight.transport.direct_light.direct_irradiance`.

    The points are taken in chunks of :data:`RAYS_PER_CHUNK` rays (their temporaries stay in
    cache); the light's points are gathered from one table per frame, float32 for the
    object rays, float64 for the scene rays' weights.

    Parameters
    ----------
    points, normals : float (N, 3): points on the scene (metres) and their unit normals
    keys : int (N,): which precomputed light points each point gets (distinct per pixel)
    n_samples : int: light samples per point (1 for a point light)
    light : LightModel
    objects : the inserted objects, each with its BVH in its own frame
    scene : RayCaster over the real geometry
    ray_offset_m : float, metres: rays leave the surface by this, and the scene rays stop
        this short of the light
    scene_free : optional bool (N,): points the scene cannot shadow (no scene triangle meets
        their segments to the light's box: :func:`relight.insertion.shafts.scene_free_pixels`);
        their
        rays an object blocks are taken as free of the scene without casting them
    intensity : optional float (N, 3): the light's intensity toward the points from its
        centre (:func:`intensity_toward`, e.g. kept in the Pixel Data Array), else computed
        at the points that change

    Returns
    -------
    DirectChange
    """
    x, nrm = check_points(points, normals)
    keys = np.asarray(keys, dtype=np.int64)
    N = x.shape[0]
    if keys.shape != (N,):
        raise ShadowRayError(f"keys must have shape ({N},), got {keys.shape}")
    if scene_free is not None:
        scene_free = np.asarray(scene_free, dtype=bool)
        if scene_free.shape != (N,):
            raise ShadowRayError(f"scene_free must have shape ({N},), got {scene_free.shape}")
        if scene_free.all():
            scene_free = _ALL_FREE
        elif not scene_free.any():
            scene_free = None
    if intensity is not None and np.shape(intensity) != (N, 3):
        raise ShadowRayError(f"intensity must have shape ({N}, 3), got {np.shape(intensity)}")
    n = light.samples_for(n_samples)
    w = light.sampler.weights(n)
    eps = float(ray_offset_m)
    o = x + eps * nrm
    table = light_points(light.sampler)
    frames = [
        (
            obj.caster,
            obj.object_from_world,
            _affine(table, obj.object_from_world).astype(np.float32),
        )
        for obj in objects
    ]
    dE = np.zeros((N, 3))
    stderr = np.zeros((N, 3))
    changed = np.zeros(N, bool)

    def chunk(sl: slice) -> tuple[int, int]:
        """dE, stderr and changed of the points ``sl`` (the light's intensity only toward
        those that changed); returns the object and scene rays cast."""
        index = light_sample_index(light.sampler, n, keys[sl]).reshape(-1)
        blocked, obj_rays = _blocked_by_objects(o[sl], index, frames)
        hit = np.flatnonzero(blocked)
        if hit.size == 0:
            return obj_rays, 0
        free = scene_free if scene_free is None or scene_free is _ALL_FREE else scene_free[sl]
        g, hit, scene_rays = _unshadowed_weights(
            o[sl], nrm[sl], index, hit, n, table, scene, eps, light.min_distance_m, free
        )
        if hit.size == 0:
            return obj_rays, scene_rays
        # G = sum_k w_k g_k over the samples that changed, and its variance
        G, G_var = _weighted_sums(g, hit, sl.stop - sl.start, w)
        idx = np.flatnonzero(G > 0)
        if idx.size:
            rows = idx + sl.start
            if intensity is None:
                I_c = intensity_toward(
                    light.intensity_fn, light.sampler.position, np.take(x, rows, axis=0)
                )
            else:
                I_c = np.take(intensity, rows, axis=0).astype(np.float64)
            if I_c.shape != (idx.size, 3) or not np.isfinite(I_c).all():
                raise ShadowRayError("the light's intensity function gave NaN or a wrong shape")
            changed[rows] = True
            dE[rows] = -I_c * np.take(G, idx)[:, None]
            if G_var is not None:
                stderr[rows] = I_c * np.sqrt(np.take(G_var, idx))[:, None]
        return obj_rays, scene_rays

    jobs = _submit_chunks(chunk, N, max(1, RAYS_PER_CHUNK // n), max(1, MIN_RAYS_PER_JOB // n))
    rays = [job.result() for job in jobs]
    obj_rays = sum(r[0] for r in rays)
    scene_rays = sum(r[1] for r in rays)
    return DirectChange(
        dE=dE,
        stderr=stderr,
        n_samples=np.full(N, n, np.int64),
        changed=changed,
        object_rays=obj_rays,
        scene_rays=scene_rays,
    )


def intensity_toward(intensity_fn, position: np.ndarray, x: np.ndarray) -> np.ndarray:
    """float64 (N, 3): ``intensity_fn`` (see :class:`LightModel`) toward points x (N, 3)
    world metres from the light's centre ``position`` (3,) (0 at a point on the centre,
    which no shadow ray can reach)."""
    u = np.asarray(x, dtype=np.float64) - position
    length = _unit_rows(u)
    away = length > 0
    if away.all():
        return np.asarray(intensity_fn(u), dtype=np.float64)
    out = np.zeros((x.shape[0], 3))
    out[away] = np.asarray(intensity_fn(u[away]), dtype=np.float64)
    return out


def _weighted_sums(g: np.ndarray, hit: np.ndarray, m: int, w: np.ndarray):
    """Per point of m: G = sum_k w_k g_k over its n samples (g is 0 off ``hit``) and
    n/(n-1) sum_k w_k^2 (g_k - G)^2 (None for n = 1)."""
    n = w.size
    g_all = np.zeros(m * n)
    g_all[hit] = g
    g_all = g_all.reshape(m, n)
    G = np.einsum("ij,j->i", g_all, w)
    if n == 1:
        return G, None
    g_all -= G[:, None]
    g_all *= g_all
    return G, n / (n - 1) * np.einsum("ij,j->i", g_all, w * w)


def _submit_chunks(job, n_items: int, step: int, min_step: int) -> list:
    """``job(slice)`` over chunks of ``range(n_items)`` of at most ``step`` items, started on
    :data:`_POOL` when there are several (at least ``min_step`` items each, two per thread:
    one job's NumPy passes run while another's rays are cast), else (and on a thread of the
    pool, which must not wait on the pool it occupies) run here. Returns their futures, in
    order."""
    step = min(step, max(min_step, -(-n_items // (2 * THREADS))))
    slices = [slice(s, min(n_items, s + step)) for s in range(0, n_items, step)]
    on_pool = threading.current_thread().name.startswith(_POOL_PREFIX)
    if len(slices) < 2 or THREADS < 2 or on_pool:
        return [_Done(job(sl)) for sl in slices]
    return [_POOL.submit(job, sl) for sl in slices]


@dataclass(frozen=True)
class _Done:
    """A job run in the calling thread, with the ``result()`` of a future."""

    value: object

    def result(self):
        return self.value


_ALL_FREE = np.ones(0, bool)
"""``scene_free`` of :func:`direct_change` when every point is free of the scene."""


def _unshadowed_weights(o, nrm, index, hit, n, table, scene, eps, r_min, scene_free=None):
    """cos / max(r, r_min)^2 of the rays ``hit`` (flat, point-major) the scene leaves free.

    o, nrm : float64 (m, 3) offset origins and unit normals; index : int64 (m n,) light
    points of ``table`` float64 (P, 3) (float64: the weights are those of
    :func:`relight.transport.direct_light.direct_irradiance` to round-off). Only rays above the
    point's
    horizon are cast at the scene, stopping ``eps`` short of the light. With seg = light
    point - origin, the point is origin - eps n, so the cosine's numerator is seg . n + eps
    and r^2 = |seg|^2 + 2 eps seg . n + eps^2 (no second gather). The rays of points
    ``scene_free`` (bool (m,), or :data:`_ALL_FREE`) are free without a cast.

    Returns
    -------
    g float64 (K,), the flat ray indices (K,) it belongs to, the scene rays cast.
    """
    pi = hit // n
    origin = np.take(o, pi, axis=0)
    seg = np.take(table, np.take(index, hit), axis=0)
    seg -= origin
    sn = _dot_rows(seg, np.take(nrm, pi, axis=0))
    up = sn > -eps
    if not up.all():
        k = np.flatnonzero(up)
        hit, sn = np.take(hit, k), np.take(sn, k)
        seg, origin = np.take(seg, k, axis=0), np.take(origin, k, axis=0)
    if hit.size == 0:
        return np.zeros(0), hit, 0
    length = np.sqrt(_dot_rows(seg, seg))
    if scene_free is _ALL_FREE:
        todo = None
    elif scene_free is None:
        todo = slice(None)
    else:
        todo = np.flatnonzero(~np.take(scene_free, hit // n))
        if todo.size == 0:
            todo = None
        elif todo.size == hit.size:
            todo = slice(None)
    cast = 0
    if todo is not None:
        if isinstance(todo, slice):
            o_s, seg_s, len_s = origin, seg, length
        else:
            o_s, seg_s, len_s = (np.take(a, todo, axis=0) for a in (origin, seg, length))
        blocked = _segments_blocked(
            scene,
            o_s.astype(np.float32),
            seg_s.astype(np.float32),
            ((len_s - eps) / len_s).astype(np.float32),
        )
        cast = int(blocked.size)
        if blocked.any():
            free = np.ones(hit.size, bool)
            free[todo] = ~blocked
            k = np.flatnonzero(free)
            hit, sn, length = np.take(hit, k), np.take(sn, k), np.take(length, k)
    r2 = length * length + 2.0 * eps * sn + eps * eps
    g = (sn + eps) / np.sqrt(r2) / np.maximum(r2, r_min * r_min)
    return g, hit, cast


def adaptive_direct_change(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    E_reference: np.ndarray,
    light: LightModel,
    objects: list[ObjectInstance],
    scene: RayCaster,
    ray_offset_m: float,
    *,
    min_rays: int,
    max_rays: int,
    rel_stderr: float,
    scene_free: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
) -> DirectChange:
    """:func:`direct_change` with the paper's oracle choosing the rays per point.

    Every point starts with ``min_rays`` samples; while the standard error of its ``dE``
    exceeds ``rel_stderr`` x its irradiance ``E_reference`` (a point whose samples all agree,
    wholly lit or wholly shadowed, has none) it is redone with 4x more, up to ``max_rays``.

    Parameters
    ----------
    E_reference : float (N, 3), the points' irradiance without the objects (direct +
        indirect), photo radiance units: the scale of the error allowed
    min_rays, max_rays : int, 1 <= min_rays <= max_rays
    rel_stderr : float > 0
    scene_free, intensity : optional, as for :func:`direct_change`

    Returns
    -------
    DirectChange; ``object_rays`` and ``scene_rays`` count every pass.
    """
    if not (1 <= int(min_rays) <= int(max_rays)) or not rel_stderr > 0:
        raise ShadowRayError(
            f"oracle needs 1 <= min_rays <= max_rays and rel_stderr > 0, got {min_rays}, "
            f"{max_rays}, {rel_stderr}"
        )
    x, nrm = check_points(points, normals)
    N = x.shape[0]
    keys = np.asarray(keys, dtype=np.int64)
    target = rel_stderr * np.asarray(E_reference, dtype=np.float64).reshape(N, 3).max(axis=1)
    out = DirectChange(
        np.zeros((N, 3)), np.zeros((N, 3)), np.zeros(N, np.int64), np.zeros(N, bool), 0, 0
    )
    rays = [0, 0]
    todo = np.arange(N)
    n = int(min_rays)
    while todo.size:
        d = direct_change(
            x[todo],
            nrm[todo],
            keys[todo],
            n,
            light,
            objects,
            scene,
            ray_offset_m,
            None if scene_free is None else np.asarray(scene_free, bool)[todo],
            None if intensity is None else np.asarray(intensity)[todo],
        )
        out.dE[todo], out.stderr[todo] = d.dE, d.stderr
        out.n_samples[todo], out.changed[todo] = d.n_samples, d.changed
        rays[0] += d.object_rays
        rays[1] += d.scene_rays
        if n >= max_rays or light.sampler.is_point:
            break
        # The oracle: more rays only where the estimate is still too uncertain
        todo = todo[d.stderr.max(axis=1) > target[todo]]
        n = min(4 * n, int(max_rays))
    return DirectChange(out.dE, out.stderr, out.n_samples, out.changed, rays[0], rays[1])


def direct_one_sample(points, normals, keys, light, caster, ray_offset_m):
    """Direct irradiance (N, 3) from one jittered light sample per point (a gather ray's
    secondary light: unbiased, its noise averaged by the gather)."""
    x, n = check_points(points, normals)
    lpt = light.sampler.samples(1, np.asarray(keys, np.int64)).reshape(-1, 3)
    to_light = lpt - x
    r = np.sqrt(np.einsum("ij,ij->i", to_light, to_light))
    cos = np.einsum("ij,ij->i", to_light, n) / np.maximum(r, 1e-300)
    E = np.zeros((x.shape[0], 3))
    up = np.flatnonzero((cos > 0) & (r > 0))
    if up.size == 0:
        return E
    o = x[up] + ray_offset_m * n[up]
    seg = lpt[up] - o
    free = ~caster.occluded(o, seg, 0.0, np.linalg.norm(seg, axis=1) - ray_offset_m)
    up = up[free]
    intensity = np.asarray(light.intensity_fn(-to_light[up] / r[up, None]), np.float64)
    E[up] = intensity * (cos[up] / np.maximum(r[up], light.min_distance_m) ** 2)[:, None]
    return E


def direct_visibility(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    n_samples: int,
    light: LightModel,
    caster,
    ray_offset_m: float,
    intensity: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """The paper's direct light: the unoccluded irradiance from the light's centre, weighted
    with the visibility of its jittered grid (section 3.1). One intensity look-up per point
    (the goniometric is taken constant over the light's box, as its form factor is).

    Parameters
    ----------
    points, normals : float (N, 3); keys : int (N,), which precomputed light points
    n_samples : int, shadow rays per point; light : LightModel
    caster : a RayCaster or CompositeCaster (the scene and the objects; cast segment by
        segment, in chunks on threads), or anything with ``occluded``; ray_offset_m : metres
    intensity : optional float (N, 3): the light's intensity toward the points, when the
        caller has it (e.g. once per pixel for its sub-pixels)

    Returns
    -------
    E float64 (N, 3), its standard error (N, 3) over the samples, rays cast.
    """
    x, nrm = check_points(points, normals)
    N = x.shape[0]
    keys = np.asarray(keys, dtype=np.int64)
    n = light.samples_for(n_samples)
    w = light.sampler.weights(n)
    to_c = light.sampler.position - x
    r_c = np.sqrt(_dot_rows(to_c, to_c))
    cos_c = _dot_rows(to_c, nrm) / np.maximum(r_c, 1e-300)
    E = np.zeros((N, 3))
    se = np.zeros((N, 3))
    up = np.flatnonzero(cos_c > 0)
    if up.size == 0:
        return E, se, 0
    if intensity is None:
        u = np.take(to_c, up, axis=0) / np.take(r_c, up)[:, None]
        I_up = np.asarray(light.intensity_fn(-u), np.float64)
    else:
        I_up = np.take(np.asarray(intensity, np.float64).reshape(N, 3), up, axis=0)
    r_up = np.maximum(np.take(r_c, up), light.min_distance_m)
    E_unocc = I_up * (np.take(cos_c, up) / (r_up * r_up))[:, None]
    # Visibility of the jittered samples (each above the point's horizon)
    eps = float(ray_offset_m)
    n_up = np.take(nrm, up, axis=0)
    o = np.take(x, up, axis=0) + eps * n_up
    k_up = np.take(keys, up)
    table = light_points(light.sampler)
    V = np.zeros((up.size, n))
    rays = np.zeros(up.size, np.int64)

    def chunk(sl: slice) -> None:
        index = light_sample_index(light.sampler, n, k_up[sl]).reshape(-1)
        origins = np.repeat(o[sl], n, axis=0)
        seg = np.take(table, index, axis=0)
        seg -= origins
        above = np.flatnonzero(_dot_rows(seg, np.repeat(n_up[sl], n, axis=0)) > 0)
        free = np.zeros(index.size)
        if above.size:
            free[above] = ~_segments_occluded(
                caster, np.take(origins, above, axis=0), np.take(seg, above, axis=0), eps
            )
        V[sl] = free.reshape(-1, n)
        rays[sl.start] = above.size

    jobs = _submit_chunks(
        chunk, up.size, max(1, RAYS_PER_CHUNK // n), max(1, MIN_RAYS_PER_JOB // n)
    )
    for job in jobs:
        job.result()
    vis = np.einsum("ij,j->i", V, w)
    E[up] = E_unocc * vis[:, None]
    if n > 1:
        V -= vis[:, None]
        V *= V
        se[up] = E_unocc * np.sqrt(n / (n - 1) * np.einsum("ij,j->i", V, w * w))[:, None]
    return E, se, int(rays.sum())


def _segments_occluded(caster, origins: np.ndarray, seg: np.ndarray, eps: float) -> np.ndarray:
    """bool (K,): something of ``caster`` lies on the segments from the origins (K, 3) along
    seg (K, 3), world metres, stopping ``eps`` short of their ends: the scene first, then each
    object (in its frame, the same fraction of the segment: an affine map keeps it) for the
    segments still free."""
    length = np.sqrt(_dot_rows(seg, seg))
    if not isinstance(caster, RayCaster | CompositeCaster):
        return np.asarray(caster.occluded(origins, seg, 0.0, length - eps), bool)
    t_end = ((length - eps) / length).astype(np.float32)
    scene = caster if isinstance(caster, RayCaster) else caster.scene
    blocked = _segments_blocked(scene, origins.astype(np.float32), seg.astype(np.float32), t_end)
    for obj in [] if isinstance(caster, RayCaster) else caster.objects:
        todo = np.flatnonzero(~blocked)
        if todo.size == 0:
            break
        m = obj.object_from_world
        o_k = _affine(np.take(origins, todo, axis=0), m).astype(np.float32)
        d_k = _affine(np.take(seg, todo, axis=0), m, translate=False).astype(np.float32)
        blocked[todo] = _segments_blocked(obj.caster, o_k, d_k, np.take(t_end, todo))
    return blocked
