"""The direct light inserted objects take from surface points: jittered shadow rays, fused.

Grosch, Müller, Kresse 2003, section 3.1: after an insertion, a pixel's direct light is its
unoccluded direct light weighted with the visibility of the light's jittered grid, recomputed
only where the objects may block it. Here that update is done for points (pixels of the
Pixel Data Array, sub-pixels, patch points) by shadow rays:

* :func:`direct_change` (the update's core): every light sample is cast at the objects
  first, each in its own frame; only the rays an object blocks are cast at the scene; the
  change is exactly 0 where no object blocks a ray. :func:`adaptive_direct_change` chooses
  the rays per point by the paper's variance oracle;
* the light seen through the scene and the objects together (an object's own pixels, its
  patches, a gather ray's secondary light) is :mod:`relight.insertion.direct_visibility`.

The passes are fused for speed (:mod:`relight.insertion.shadow_segments`): the light's sample
points are named by flat indices into one table per frame, segments are built by gathers and
in-place passes over chunks of rays (their temporaries stay in cache), and the chunks run on
threads, each casting its rays itself, so one chunk's NumPy passes overlap another's
traversal.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import numpy as np

from relight.core.light import Light
from relight.core.sampling import LightSampler
from relight.insertion.shadow_segments import (
    ShadowRayError,
    affine_rows,
    check_points,
    dot_rows,
    light_points,
    light_sample_index,
    segments_blocked,
    submit_chunks,
    weighted_spread,
)
from relight.transport.raycast import ObjectInstance, RayCaster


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

    @classmethod
    def zeros(cls, N: int, n_samples: int = 0) -> DirectChange:
        """No change at N points (``n_samples`` each), no rays cast."""
        z = np.zeros((N, 3))
        return cls(z, z.copy(), np.full(N, n_samples, np.int64), np.zeros(N, bool), 0, 0)


_ALL_FREE = np.ones(0, bool)
"""``scene_free`` of :func:`direct_change` when every point is free of the scene."""


@dataclass(frozen=True)
class _DirectPass:
    """What every chunk of one :func:`direct_change` reads (see there).

    o, nrm, x : float64 (N, 3) offset origins, unit normals, the points; keys : int64 (N,);
    n : light samples per point and w (n,) their weights; table : float64 (P, 3) the light's
    points; frames : per object (its caster, its object_from_world, ``table`` in its frame
    float32); scene_free : None, :data:`_ALL_FREE` or bool (N,); intensity : None or (N, 3).
    """

    x: np.ndarray
    nrm: np.ndarray
    o: np.ndarray
    keys: np.ndarray
    n: int
    w: np.ndarray
    light: Light
    table: np.ndarray
    frames: list
    scene: RayCaster
    eps: float
    scene_free: np.ndarray | None
    intensity: np.ndarray | None

    @property
    def sampler(self) -> LightSampler:
        return self.light.drawn()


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
        o_k = affine_rows(o, object_from_world).astype(np.float32)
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
        b = segments_blocked(caster, origins, d, 1.0)
        rays += int(b.size)
        if todo is None:
            blocked = b
        else:
            blocked[todo] = b
    return blocked, rays


def _scene_rays_to_cast(scene_free: np.ndarray | None, hit: np.ndarray, n: int):
    """Which rays ``hit`` (flat, point-major) are cast at the scene: None (none: every point
    is free of it), ``slice(None)`` (all) or their positions in ``hit``."""
    if scene_free is _ALL_FREE:
        return None
    if scene_free is None:
        return slice(None)
    todo = np.flatnonzero(~np.take(scene_free, hit // n))
    if todo.size == 0:
        return None
    if todo.size == hit.size:
        return slice(None)
    return todo


def _unshadowed_weights(p: _DirectPass, sl: slice, index: np.ndarray, hit: np.ndarray):
    """cos / max(r, r_min)^2 of the rays ``hit`` (flat, point-major) of points ``sl`` that
    the scene leaves free.

    index : int64 (m n,) light points of ``p.table`` (float64: the weights are those of
    :func:`relight.transport.direct_light.direct_irradiance` to round-off). Only rays above
    the point's horizon are cast at the scene, stopping ``p.eps`` short of the light. With
    seg = light point - origin, the point is origin - eps n, so the cosine's numerator is
    seg . n + eps and r^2 = |seg|^2 + 2 eps seg . n + eps^2 (no second gather). The rays of
    points ``p.scene_free`` are free without a cast.

    Returns
    -------
    g float64 (K,), the flat ray indices (K,) it belongs to, the scene rays cast.
    """
    n, eps = p.n, p.eps
    pi = hit // n
    origin = np.take(p.o[sl], pi, axis=0)
    seg = np.take(p.table, np.take(index, hit), axis=0)
    seg -= origin
    sn = dot_rows(seg, np.take(p.nrm[sl], pi, axis=0))
    up = sn > -eps
    if not up.all():
        k = np.flatnonzero(up)
        hit, sn = np.take(hit, k), np.take(sn, k)
        seg, origin = np.take(seg, k, axis=0), np.take(origin, k, axis=0)
    if hit.size == 0:
        return np.zeros(0), hit, 0
    length = np.sqrt(dot_rows(seg, seg))
    free = p.scene_free
    todo = _scene_rays_to_cast(free if free is None or free is _ALL_FREE else free[sl], hit, n)
    cast = 0
    if todo is not None:
        if isinstance(todo, slice):
            o_s, seg_s, len_s = origin, seg, length
        else:
            o_s, seg_s, len_s = (np.take(a, todo, axis=0) for a in (origin, seg, length))
        blocked = segments_blocked(
            p.scene,
            o_s.astype(np.float32),
            seg_s.astype(np.float32),
            ((len_s - eps) / len_s).astype(np.float32),
        )
        cast = int(blocked.size)
        if blocked.any():
            free_rays = np.ones(hit.size, bool)
            free_rays[todo] = ~blocked
            k = np.flatnonzero(free_rays)
            hit, sn, length = np.take(hit, k), np.take(sn, k), np.take(length, k)
    r_min = p.light.min_distance_m
    r2 = length * length + 2.0 * eps * sn + eps * eps
    g = (sn + eps) / np.sqrt(r2) / np.maximum(r2, r_min * r_min)
    return g, hit, cast


def _direct_chunk(p: _DirectPass, out: DirectChange, sl: slice) -> tuple[int, int]:
    """dE, stderr and changed of the points ``sl`` into ``out`` (the light's intensity only
    toward those that changed); returns the object and scene rays cast."""
    index = light_sample_index(p.sampler, p.n, p.keys[sl]).reshape(-1)
    blocked, obj_rays = _blocked_by_objects(p.o[sl], index, p.frames)
    hit = np.flatnonzero(blocked)
    if hit.size == 0:
        return obj_rays, 0
    g, hit, scene_rays = _unshadowed_weights(p, sl, index, hit)
    if hit.size == 0:
        return obj_rays, scene_rays
    # G = sum_k w_k g_k over the samples that changed, and its variance
    g_all = np.zeros((sl.stop - sl.start) * p.n)
    g_all[hit] = g
    G, G_var = weighted_spread(g_all.reshape(-1, p.n), p.w)
    idx = np.flatnonzero(G > 0)
    if idx.size:
        rows = idx + sl.start
        if p.intensity is None:
            I_c = p.light.intensity_toward(np.take(p.x, rows, axis=0))
        else:
            I_c = np.take(p.intensity, rows, axis=0).astype(np.float64)
        if I_c.shape != (idx.size, 3) or not np.isfinite(I_c).all():
            raise ShadowRayError("the light's intensity function gave NaN or a wrong shape")
        out.changed[rows] = True
        out.dE[rows] = -I_c * np.take(G, idx)[:, None]
        if G_var is not None:
            out.stderr[rows] = I_c * np.sqrt(np.take(G_var, idx))[:, None]
    return obj_rays, scene_rays


def _checked_scene_free(scene_free: np.ndarray | None, N: int) -> np.ndarray | None:
    """``scene_free`` as bool (N,), :data:`_ALL_FREE` if all, None if none or not given."""
    if scene_free is None:
        return None
    scene_free = np.asarray(scene_free, dtype=bool)
    if scene_free.shape != (N,):
        raise ShadowRayError(f"scene_free must have shape ({N},), got {scene_free.shape}")
    if scene_free.all():
        return _ALL_FREE
    return scene_free if scene_free.any() else None


def direct_change(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    n_samples: int,
    light: Light,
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
    and the distance clamped at :attr:`relight.core.light.Light.min_distance_m`. The points
    are taken in chunks (:func:`relight.insertion.shadow_segments.submit_chunks`); the light's
    points are gathered from one table per frame, float32 for the object rays, float64 for
    the scene rays' weights.

    Parameters
    ----------
    points, normals : float (N, 3): points on the scene (metres) and their unit normals
    keys : int (N,): which precomputed light points each point gets (distinct per pixel)
    n_samples : int: light samples per point (1 for a point light)
    light : Light with its sampler (:meth:`relight.core.light.Light.with_sampler`)
    objects : the inserted objects, each with its BVH in its own frame
    scene : RayCaster over the real geometry
    ray_offset_m : float, metres: rays leave the surface by this, and the scene rays stop
        this short of the light
    scene_free : optional bool (N,): points the scene cannot shadow (no scene triangle meets
        their segments to the light's box: :func:`relight.insertion.shafts.scene_free_pixels`);
        their rays an object blocks are taken as free of the scene without casting them
    intensity : optional float (N, 3): the light's intensity toward the points from its
        centre (:meth:`relight.core.light.Light.intensity_toward`, e.g. kept in the Pixel
        Data Array), else computed at the points that change
    """
    x, nrm = check_points(points, normals)
    keys = np.asarray(keys, dtype=np.int64)
    N = x.shape[0]
    if keys.shape != (N,):
        raise ShadowRayError(f"keys must have shape ({N},), got {keys.shape}")
    scene_free = _checked_scene_free(scene_free, N)
    if intensity is not None and np.shape(intensity) != (N, 3):
        raise ShadowRayError(f"intensity must have shape ({N}, 3), got {np.shape(intensity)}")
    n = light.samples_for(n_samples)
    eps = float(ray_offset_m)
    table = light_points(light.drawn())
    frames = [
        (o.caster, o.object_from_world, affine_rows(table, o.object_from_world).astype(np.float32))
        for o in objects
    ]
    p = _DirectPass(
        x=x,
        nrm=nrm,
        o=x + eps * nrm,
        keys=keys,
        n=n,
        w=light.drawn().weights(n),
        light=light,
        table=table,
        frames=frames,
        scene=scene,
        eps=eps,
        scene_free=scene_free,
        intensity=intensity,
    )
    out = DirectChange.zeros(N, n)
    rays = [job.result() for job in submit_chunks(partial(_direct_chunk, p, out), N, n)]
    return dataclasses.replace(
        out, object_rays=sum(r[0] for r in rays), scene_rays=sum(r[1] for r in rays)
    )


def adaptive_direct_change(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    E_reference: np.ndarray,
    light: Light,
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
    out = DirectChange.zeros(N)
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
        if n >= max_rays or light.is_point:
            break
        # The oracle: more rays only where the estimate is still too uncertain
        todo = todo[d.stderr.max(axis=1) > target[todo]]
        n = min(4 * n, int(max_rays))
    return dataclasses.replace(out, object_rays=rays[0], scene_rays=rays[1])
