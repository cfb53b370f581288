"""The light seen through the scene and the inserted objects together: jittered shadow rays.

Grosch, Müller, Kresse 2003, section 3.1: a point's direct light is its unoccluded direct
light from the light's centre weighted with the visibility of the light's jittered grid.
:func:`direct_visibility` computes it for points that may be shadowed by anything (an
object's own pixels and sub-pixels, its patches), its segments fused into chunks on threads
(:mod:`relight.insertion.shadow_segments`); :func:`direct_one_sample` takes one jittered
sample (a gather ray's secondary light).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from relight.core.light import Light
from relight.insertion.shadow_segments import (
    check_points,
    dot_rows,
    light_points,
    light_sample_index,
    segments_occluded,
    submit_chunks,
    weighted_spread,
)

if TYPE_CHECKING:
    from relight.transport.direct_light import Occluders


def direct_one_sample(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    light: Light,
    caster: Occluders,
    ray_offset_m: float,
) -> np.ndarray:
    """Direct irradiance (N, 3) from one jittered light sample per point (a gather ray's
    secondary light: unbiased, its noise averaged by the gather). ``caster``: anything with
    ``occluded`` (a RayCaster, a CompositeCaster)."""
    x, n = check_points(points, normals)
    lpt = light.drawn().samples(1, np.asarray(keys, np.int64)).reshape(-1, 3)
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
    intensity = np.asarray(light.intensity_world(-to_light[up] / r[up, None]), np.float64)
    E[up] = intensity * (cos[up] / np.maximum(r[up], light.min_distance_m) ** 2)[:, None]
    return E


@dataclass(frozen=True)
class _VisibilityPass:
    """The points above the light's horizon one :func:`direct_visibility` casts from: offset
    origins o, unit normals n_up (float64 (M, 3)), keys (M,), ``n`` samples each, and the
    light's point table (P, 3); ``V`` (M, n) and ``rays`` (M,) are filled per chunk."""

    o: np.ndarray
    n_up: np.ndarray
    keys: np.ndarray
    n: int
    light: Light
    table: np.ndarray
    caster: Occluders
    eps: float
    V: np.ndarray
    rays: np.ndarray


def _visibility_chunk(p: _VisibilityPass, sl: slice) -> None:
    """Visibility (0 or 1) of the n samples of the points ``sl``, each above its horizon."""
    n = p.n
    index = light_sample_index(p.light.drawn(), n, p.keys[sl]).reshape(-1)
    origins = np.repeat(p.o[sl], n, axis=0)
    seg = np.take(p.table, index, axis=0)
    seg -= origins
    above = np.flatnonzero(dot_rows(seg, np.repeat(p.n_up[sl], n, axis=0)) > 0)
    free = np.zeros(index.size)
    if above.size:
        free[above] = ~segments_occluded(
            p.caster, np.take(origins, above, axis=0), np.take(seg, above, axis=0), p.eps
        )
    p.V[sl] = free.reshape(-1, n)
    p.rays[sl.start] = above.size


def _unoccluded(
    x: np.ndarray, nrm: np.ndarray, light: Light, intensity: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """The points above the light centre's horizon (M,) and their unoccluded irradiance
    (M, 3) from its centre (one intensity look-up per point, or ``intensity`` (N, 3))."""
    to_c = light.position_in_world - x
    r_c = np.sqrt(dot_rows(to_c, to_c))
    cos_c = dot_rows(to_c, nrm) / np.maximum(r_c, 1e-300)
    up = np.flatnonzero(cos_c > 0)
    if up.size == 0:
        return up, np.zeros((0, 3))
    if intensity is None:
        u = np.take(to_c, up, axis=0) / np.take(r_c, up)[:, None]
        I_up = np.asarray(light.intensity_world(-u), np.float64)
    else:
        I_up = np.take(np.asarray(intensity, np.float64).reshape(x.shape[0], 3), up, axis=0)
    r_up = np.maximum(np.take(r_c, up), light.min_distance_m)
    return up, I_up * (np.take(cos_c, up) / (r_up * r_up))[:, None]


def direct_visibility(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    n_samples: int,
    light: Light,
    caster: Occluders,
    ray_offset_m: float,
    intensity: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """The paper's direct light: the unoccluded irradiance from the light's centre, weighted
    with the visibility of its jittered grid (section 3.1). One intensity look-up per point
    (the goniometric is taken constant over the light's box, as its form factor is).

    Parameters
    ----------
    points, normals : float (N, 3); keys : int (N,), which precomputed light points
    n_samples : int, shadow rays per point; light : Light with its sampler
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
    w = light.drawn().weights(n)
    E = np.zeros((N, 3))
    se = np.zeros((N, 3))
    up, E_unocc = _unoccluded(x, nrm, light, intensity)
    if up.size == 0:
        return E, se, 0
    # Visibility of the jittered samples (each above the point's horizon)
    eps = float(ray_offset_m)
    n_up = np.take(nrm, up, axis=0)
    p = _VisibilityPass(
        o=np.take(x, up, axis=0) + eps * n_up,
        n_up=n_up,
        keys=np.take(keys, up),
        n=n,
        light=light,
        table=light_points(light.drawn()),
        caster=caster,
        eps=eps,
        V=np.zeros((up.size, n)),
        rays=np.zeros(up.size, np.int64),
    )
    for job in submit_chunks(partial(_visibility_chunk, p), up.size, n):
        job.result()
    vis, vis_var = weighted_spread(p.V, w)
    E[up] = E_unocc * vis[:, None]
    if vis_var is not None:
        se[up] = E_unocc * np.sqrt(vis_var)[:, None]
    return E, se, int(p.rays.sum())
