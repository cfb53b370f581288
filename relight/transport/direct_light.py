"""Direct irradiance from a goniometric light of finite extent, with jittered shadow samples.

Section 3.1 of Grosch, Müller, Kresse 2003 ("Inverse lighting for photorealistic object
insertion"): visibility of the light is ray cast to "a few rays placed around the light
source position in a jittered grid. The shape of the grid is provided by the user and
approximates the extent of the real light source. This grid is recursively subdivided along
the longest axis. For each resulting small box, several random points are precomputed and
stored. One point of each small box is selected for visibility computation." Because the
subdivision is binary, a jittered set of *any* size n exists: the 2^k cells of level
k = floor(log2 n) with the first n - 2^k of them split once more (cells weighted by volume).

In the bundle's convention a diffuse patch shows L = rho/pi (I(w) cos(theta) / r^2 + E_ind),
so the direct irradiance at a surface point x with unit normal n is estimated as::

    E(x) = sum_k w_k I(w_k) max(cos(theta_k), 0) / max(r_k, r_min)^2 V_k

over the light's sample points l_k (weights w_k = cell volume fractions, 1/n for n = 2^k),
w_k = (x - l_k)/r_k the direction *from the light*, theta_k the angle between n and l_k - x,
V_k = 1 when the segment x -> l_k is free (:meth:`relight.transport.raycast.RayCaster.occluded`).

=====================  ======================================================================
``position``           light centre, world metres, (3,)
``extent``             box size, metres, (3,), axis-aligned in world, centred on ``position``;
                       None or zeros: a point light (one sample, no sampling error)
``levels``             the box is split into 2^levels cells (at most 2^levels samples)
``points_per_cell``    random points precomputed per finest cell
``r_min``              distances below max(``MIN_DISTANCE_M``, half the largest extent) are
                       clamped to it and the point is flagged ``near_light`` (the 1/r^2 law
                       does not hold inside a light's own size)
=====================  ======================================================================
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from relight.core.sampling import LightSampler, SamplingError
from relight.transport.raycast import offset_origins

logger = logging.getLogger(__name__)

MIN_DISTANCE_M = 1e-3
"""Smallest light distance (metres) used in I/r^2, for any light (a point light too)."""


RAYS_PER_CHUNK = 1 << 20
"""Shadow rays cast per batch."""


class DirectLightError(SamplingError):
    """Bad input to the direct-light computation (shapes, NaN, intensities, sample counts)."""


@dataclass(frozen=True)
class DirectLight:
    """Direct irradiance at N surface points.

    Attributes
    ----------
    E : float64 (N, 3)
        Irradiance sum_k w_k I cos / r^2 V_k, photo radiance units (RGB).
    E_unoccluded : float64 (N, 3)
        The same without visibility.
    visibility : float64 (N,)
        Weighted fraction of light samples that are above the surface's horizon and unblocked.
    stderr : float64 (N, 3)
        Standard error of E over the light samples (i.i.d. formula, conservative for the
        stratified set; 0 for a point light, which has no sampling error).
    near_light : bool (N,)
        Points with a light sample closer than ``min_distance_m`` (there r was clamped).
    min_distance_m : float
        The clamp on r, metres.
    n_samples : int
        Light samples per point (1 for a point light).
    rays : int
        Shadow rays cast.
    """

    E: np.ndarray
    E_unoccluded: np.ndarray
    visibility: np.ndarray
    stderr: np.ndarray
    near_light: np.ndarray
    min_distance_m: float
    n_samples: int
    rays: int


def _check_points(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or nrm.shape != x.shape:
        raise DirectLightError(
            f"points and normals must both be (N, 3), got {x.shape}, {nrm.shape}"
        )
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        raise DirectLightError(f"{int(bad.sum())} points are not finite (first: {np.argmax(bad)})")
    length = np.linalg.norm(nrm, axis=1)
    bad = ~np.isfinite(length) | (length < 1e-12)
    if bad.any():
        raise DirectLightError(
            f"{int(bad.sum())} normals are zero or not finite (first: point {np.argmax(bad)}; "
            "a zero-area patch has no normal)"
        )
    return x, nrm / length[:, None]


def direct_irradiance(
    points: np.ndarray,
    normals: np.ndarray,
    intensity_fn: Callable[[np.ndarray], np.ndarray],
    sampler: LightSampler,
    caster,
    n_samples: int,
    *,
    pixel_index: np.ndarray | None = None,
    min_distance_m: float | None = None,
    ray_offset_m: float = 1e-4,
) -> DirectLight:
    """Direct irradiance from a (possibly extended) goniometric light, with shadows.

    Parameters
    ----------
    points : float (N, 3), world metres, on surfaces
    normals : float (N, 3), surface normals there (any non-zero length)
    intensity_fn : callable
        ``I(dir_in_world (M, 3) unit vectors from the light) -> (M, 3)`` RGB intensity,
        photo radiance units x m^2 (e.g. ``lambda d: gonio.intensity_world(d, lum_from_world)``).
    sampler : LightSampler
    caster : RayCaster-like or None
        Anything with ``occluded(origins, directions, tnear, tfar)``; None: no shadows.
    n_samples : int
        Light samples per point, 2..sampler.max_samples (ignored for a point light: 1).
    pixel_index : optional int (N,)
        Per-point key choosing the precomputed light points (default 0..N-1).
    min_distance_m : optional float
        Clamp on r (default max(MIN_DISTANCE_M, half the largest light extent)).
    ray_offset_m : float
        Shadow rays start this far off the surface and stop this short of the light.

    Returns
    -------
    DirectLight

    Raises
    ------
    DirectLightError
        Bad shapes, non-finite points, zero normals, n_samples out of range, an intensity
        function returning the wrong shape, NaN/inf or negative values.
    """
    x, nrm = _check_points(points, normals)
    N = x.shape[0]
    n = 1 if sampler.is_point else int(n_samples)
    if not sampler.is_point and n < 2:
        raise DirectLightError(
            f"an extended light needs n_samples >= 2 to estimate its error, got {n_samples}"
        )
    r_min = (
        max(MIN_DISTANCE_M, 0.5 * float(sampler.extent.max()))
        if min_distance_m is None
        else float(min_distance_m)
    )
    if not (r_min > 0 and math.isfinite(r_min)):
        raise DirectLightError(f"min_distance_m must be positive and finite, got {min_distance_m}")
    keys = np.arange(N) if pixel_index is None else np.asarray(pixel_index, dtype=np.int64)
    if keys.shape != (N,):
        raise DirectLightError(f"pixel_index must have shape ({N},), got {keys.shape}")
    w = sampler.weights(n)

    E = np.zeros((N, 3))
    E_unocc = np.zeros((N, 3))
    vis = np.zeros(N)
    stderr = np.zeros((N, 3))
    near = np.zeros(N, bool)
    rays = 0
    step = max(1, RAYS_PER_CHUNK // n)
    for s in range(0, N, step):
        sl = slice(s, min(N, s + step))
        xs, ns = x[sl], nrm[sl]
        m = xs.shape[0]
        # Place the light samples and measure distance and angle to each
        lpts = sampler.samples(n, keys[sl])  # (m, n, 3)
        to_light = lpts - xs[:, None, :]
        r = np.linalg.norm(to_light, axis=2)
        unit = np.divide(
            to_light, r[..., None], out=np.zeros_like(to_light), where=r[..., None] > 0
        )
        cos = np.einsum("mkj,mj->mk", unit, ns)
        lit = (cos > 0) & (r > 0)
        near[sl] = (r < r_min).any(axis=1)
        # Look up the intensity towards each point (direction from the light)
        I = np.asarray(intensity_fn(-unit.reshape(-1, 3)), dtype=np.float64)
        if I.shape != (m * n, 3):
            raise DirectLightError(f"intensity_fn returned shape {I.shape}, expected ({m * n}, 3)")
        I = I.reshape(m, n, 3)
        bad = ~np.isfinite(I) | (I < 0)
        bad &= lit[..., None]
        if bad.any():
            p, k, _ = np.argwhere(bad)[0]
            raise DirectLightError(
                f"intensity_fn gave {I[p, k]} (NaN, inf or negative) towards point {s + p}"
            )
        f = np.where(
            lit[..., None], I * (np.maximum(cos, 0.0) / np.maximum(r, r_min) ** 2)[..., None], 0.0
        )
        V = lit.astype(np.float64)
        if caster is not None:
            # Trace shadow rays from the surface to each light sample above its horizon
            pi, ki = np.nonzero(lit)
            if pi.size:
                o = offset_origins(xs[pi], ns[pi], ray_offset_m)
                d = lpts[pi, ki] - o
                tfar = np.maximum(np.linalg.norm(d, axis=1) - ray_offset_m, 0.0)
                blocked = caster.occluded(o, d, 0.0, tfar)
                V[pi[blocked], ki[blocked]] = 0.0
                rays += int(pi.size)
        g = f * V[..., None]
        E[sl] = np.einsum("k,mkc->mc", w, g)
        E_unocc[sl] = np.einsum("k,mkc->mc", w, f)
        vis[sl] = V @ w
        dev = g - E[sl][:, None, :]
        if n > 1:
            stderr[sl] = np.sqrt(n / (n - 1) * np.einsum("k,mkc->mc", w**2, dev**2))
    if near.any():
        logger.info(
            "%d points lie within %.4f m of the light: r clamped there", int(near.sum()), r_min
        )
    return DirectLight(
        E=E,
        E_unoccluded=E_unocc,
        visibility=vis,
        stderr=stderr,
        near_light=near,
        min_distance_m=r_min,
        n_samples=n,
        rays=rays,
    )
