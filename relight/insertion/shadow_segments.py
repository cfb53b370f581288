"""The primitives of the fused shadow-ray passes: segments to the light cast in chunks on threads.

Grosch, Müller, Kresse 2003, section 3.1: an insertion recomputes a pixel's direct light by
casting rays to the light's jittered grid. The passes that do it
(:mod:`relight.insertion.shadow_rays`, :mod:`relight.insertion.direct_visibility`) share what
is here: the light's sample points named by flat indices (:func:`light_sample_index`, the
sampler's own hash) into one table (:func:`light_points`), row-wise arithmetic on (N, 3)
arrays without broadcasting, segment casts that skip the ray caster's checks
(:func:`segments_blocked`, :func:`segments_occluded`), and the pool the chunks of
:data:`RAYS_PER_CHUNK` rays run on (:func:`submit_chunks`: their temporaries stay in cache,
and one chunk's NumPy passes overlap another's traversal).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.core.sampling import LightSampler
from relight.transport.raycast import CompositeCaster, RayCaster

if TYPE_CHECKING:
    from relight.transport.direct_light import Occluders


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
POOL = ThreadPoolExecutor(max_workers=THREADS, thread_name_prefix=_POOL_PREFIX)
"""Their pool (its own: a job casts its rays in its own thread, see
:func:`segments_blocked`; threads start on first use)."""


def check_points(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points float64 (N, 3) and their normals made unit; raises on non-finite or zero ones."""
    x = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or n.shape != x.shape:
        raise ShadowRayError(f"points and normals must both be (N, 3), got {x.shape}, {n.shape}")
    length = np.sqrt(dot_rows(n, n))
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


def affine_rows(points: np.ndarray, m: np.ndarray, translate: bool = True) -> np.ndarray:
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


def dot_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products (N,) of (N, 3) arrays (column by column: faster than einsum)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def unit_rows(d: np.ndarray) -> np.ndarray:
    """Normalise the rows of ``d`` (N, 3) in place; returns their lengths (N,)."""
    length = np.sqrt(dot_rows(d, d))
    d /= length[:, None]
    return length


def weighted_spread(samples: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Per row of ``samples`` (m, n), overwritten: G = sum_k w_k g_k and the variance of that
    estimate, n/(n-1) sum_k w_k^2 (g_k - G)^2 (None for n = 1)."""
    n = w.size
    G = np.einsum("ij,j->i", samples, w)
    if n == 1:
        return G, None
    samples -= G[:, None]
    samples *= samples
    return G, n / (n - 1) * np.einsum("ij,j->i", samples, w * w)


def segments_blocked(
    caster: RayCaster, origins: np.ndarray, d: np.ndarray, t_end: float | np.ndarray
) -> np.ndarray:
    """bool (N,): the caster's mesh meets origin + t d for some t in [0, t_end].

    origins, d : float32 (N, 3) C-contiguous in the caster's frame, d of any non-zero length
    (t in units of it: t_end = 1 ends at origin + d); t_end : float or float32 (N,).

    Cast serially in the calling thread (the shadow-ray passes run their chunks on
    :data:`POOL`; the ray caster's own pool would split each chunk again), without the ray
    caster's checks and normalisation (the rays are built from checked points and the
    light's finite box): :meth:`RayCaster.occluded_segments`.
    """
    return caster.occluded_segments(origins, d, t_end)


def segments_occluded(
    caster: Occluders, origins: np.ndarray, seg: np.ndarray, eps: float
) -> np.ndarray:
    """bool (K,): something of ``caster`` lies on the segments from the origins (K, 3) along
    seg (K, 3), world metres, stopping ``eps`` short of their ends: the scene first, then each
    object (in its frame, the same fraction of the segment: an affine map keeps it) for the
    segments still free. ``caster``: a RayCaster, a CompositeCaster, or anything with
    ``occluded`` (cast as it casts)."""
    length = np.sqrt(dot_rows(seg, seg))
    if not isinstance(caster, RayCaster | CompositeCaster):
        return np.asarray(caster.occluded(origins, seg, 0.0, length - eps), bool)
    t_end = ((length - eps) / length).astype(np.float32)
    scene = caster if isinstance(caster, RayCaster) else caster.scene
    blocked = segments_blocked(scene, origins.astype(np.float32), seg.astype(np.float32), t_end)
    for obj in [] if isinstance(caster, RayCaster) else caster.objects:
        todo = np.flatnonzero(~blocked)
        if todo.size == 0:
            break
        m = obj.object_from_world
        o_k = affine_rows(np.take(origins, todo, axis=0), m).astype(np.float32)
        d_k = affine_rows(np.take(seg, todo, axis=0), m, translate=False).astype(np.float32)
        blocked[todo] = segments_blocked(obj.caster, o_k, d_k, np.take(t_end, todo))
    return blocked


@dataclass(frozen=True)
class _Done:
    """A job run in the calling thread, with the ``result()`` of a future."""

    value: object

    def result(self) -> object:
        return self.value


def submit_chunks(
    job: Callable[[slice], object], n_items: int, per_item: int
) -> list[Future | _Done]:
    """``job(slice)`` over chunks of ``range(n_items)`` of items of ``per_item`` rays each.

    A chunk holds at most :data:`RAYS_PER_CHUNK` rays; chunks are started on :data:`POOL`
    when there are several (at least :data:`MIN_RAYS_PER_JOB` rays each, two per thread:
    one job's NumPy passes run while another's rays are cast), else (and on a thread of the
    pool, which must not wait on the pool it occupies) run here. Returns their futures, in
    order."""
    step = max(1, RAYS_PER_CHUNK // per_item)
    min_step = max(1, MIN_RAYS_PER_JOB // per_item)
    step = min(step, max(min_step, -(-n_items // (2 * THREADS))))
    slices = [slice(s, min(n_items, s + step)) for s in range(0, n_items, step)]
    on_pool = threading.current_thread().name.startswith(_POOL_PREFIX)
    if len(slices) < 2 or THREADS < 2 or on_pool:
        return [_Done(job(sl)) for sl in slices]
    return [POOL.submit(job, sl) for sl in slices]
