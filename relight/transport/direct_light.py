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

:func:`light_direct_model` ties a :class:`relight.core.light.Light` to its grid and the scene's
occluders: the :class:`DirectModel` that the view renderer and the patches' direct light of the
radiosity solution shade with.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from relight.core.light import MIN_DISTANCE_M, Light
from relight.core.sampling import LightSampler, SamplingError
from relight.transport.raycast import offset_origins

logger = logging.getLogger(__name__)

RAYS_PER_CHUNK = 1 << 20
"""Shadow rays cast per batch."""


class Occluders(Protocol):
    """What shadow rays are cast against (a :class:`relight.transport.raycast.RayCaster`)."""

    def occluded(
        self, origins: np.ndarray, directions: np.ndarray, tnear: float, tfar: np.ndarray
    ) -> np.ndarray: ...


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
    caster: Occluders | None,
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
        photo radiance units x m^2 (e.g. :meth:`relight.core.light.Light.intensity_world`).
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
    r_min = _clamp_distance(sampler, min_distance_m)
    keys = np.arange(N) if pixel_index is None else np.asarray(pixel_index, dtype=np.int64)
    if keys.shape != (N,):
        raise DirectLightError(f"pixel_index must have shape ({N},), got {keys.shape}")
    w = sampler.weights(n)
    out = _zeros(N, r_min, n)
    rays = 0
    step = max(1, RAYS_PER_CHUNK // n)
    for s in range(0, N, step):
        sl = slice(s, min(N, s + step))
        lpts = sampler.samples(n, keys[sl])  # (m, n, 3)
        f, lit = _unoccluded_terms(x[sl], nrm[sl], lpts, intensity_fn, r_min, out.near_light[sl], s)
        V = lit.astype(np.float64)
        if caster is not None:
            rays += _shadow_rays(x[sl], nrm[sl], lpts, lit, V, caster, ray_offset_m)
        _weigh(f, V, w, out, sl)
    if out.near_light.any():
        logger.info(
            "%d points lie within %.4f m of the light: r clamped there",
            int(out.near_light.sum()),
            r_min,
        )
    return dataclasses.replace(out, rays=rays)


def _zeros(N: int, r_min: float, n: int) -> DirectLight:
    """A :class:`DirectLight` of N points, all zero, to be filled chunk by chunk."""
    return DirectLight(
        E=np.zeros((N, 3)),
        E_unoccluded=np.zeros((N, 3)),
        visibility=np.zeros(N),
        stderr=np.zeros((N, 3)),
        near_light=np.zeros(N, bool),
        min_distance_m=r_min,
        n_samples=n,
        rays=0,
    )


def _clamp_distance(sampler: LightSampler, min_distance_m: float | None) -> float:
    """The clamp on r: ``min_distance_m``, by default max(MIN_DISTANCE_M, half the extent)."""
    r_min = (
        max(MIN_DISTANCE_M, 0.5 * float(sampler.extent.max()))
        if min_distance_m is None
        else float(min_distance_m)
    )
    if not (r_min > 0 and math.isfinite(r_min)):
        raise DirectLightError(f"min_distance_m must be positive and finite, got {min_distance_m}")
    return r_min


def _unoccluded_terms(
    xs: np.ndarray,
    ns: np.ndarray,
    lpts: np.ndarray,
    intensity_fn: Callable[[np.ndarray], np.ndarray],
    r_min: float,
    near: np.ndarray,
    first: int,
) -> tuple[np.ndarray, np.ndarray]:
    """I(w) cos / max(r, r_min)^2 (m, n, 3) of every point (m) and light sample (n), 0 below
    the horizon, and which samples are above it (m, n); sets ``near`` (m,) where a sample is
    closer than r_min. ``first``: index of the first point, for messages."""
    m, n = lpts.shape[:2]
    # Place the light samples and measure distance and angle to each
    to_light = lpts - xs[:, None, :]
    r = np.linalg.norm(to_light, axis=2)
    unit = np.divide(to_light, r[..., None], out=np.zeros_like(to_light), where=r[..., None] > 0)
    cos = np.einsum("mkj,mj->mk", unit, ns)
    lit = (cos > 0) & (r > 0)
    near[:] = (r < r_min).any(axis=1)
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
            f"intensity_fn gave {I[p, k]} (NaN, inf or negative) towards point {first + p}"
        )
    f = np.where(
        lit[..., None], I * (np.maximum(cos, 0.0) / np.maximum(r, r_min) ** 2)[..., None], 0.0
    )
    return f, lit


def _shadow_rays(
    xs: np.ndarray,
    ns: np.ndarray,
    lpts: np.ndarray,
    lit: np.ndarray,
    V: np.ndarray,
    caster: Occluders,
    ray_offset_m: float,
) -> int:
    """Trace shadow rays from the surface to each light sample above its horizon; zero the
    visibility ``V`` (m, n) of those blocked. Returns the rays cast."""
    pi, ki = np.nonzero(lit)
    if not pi.size:
        return 0
    o = offset_origins(xs[pi], ns[pi], ray_offset_m)
    d = lpts[pi, ki] - o
    tfar = np.maximum(np.linalg.norm(d, axis=1) - ray_offset_m, 0.0)
    blocked = caster.occluded(o, d, 0.0, tfar)
    V[pi[blocked], ki[blocked]] = 0.0
    return int(pi.size)


def _weigh(f: np.ndarray, V: np.ndarray, w: np.ndarray, out: DirectLight, sl: slice) -> None:
    """Write the weighted sums over the light samples of points ``sl`` into ``out``: E, E
    unoccluded, visibility and the standard error."""
    n = w.shape[0]
    g = f * V[..., None]
    out.E[sl] = np.einsum("k,mkc->mc", w, g)
    out.E_unoccluded[sl] = np.einsum("k,mkc->mc", w, f)
    out.visibility[sl] = V @ w
    dev = g - out.E[sl][:, None, :]
    if n > 1:
        out.stderr[sl] = np.sqrt(n / (n - 1) * np.einsum("k,mkc->mc", w**2, dev**2))


@dataclass(frozen=True)
class DirectResult:
    """Direct irradiance at points (the fields of
    :class:`relight.transport.direct_light.DirectLight`)."""

    E: np.ndarray
    E_unoccluded: np.ndarray
    visibility: np.ndarray
    stderr: np.ndarray


@dataclass(frozen=True)
class DirectModel:
    """The light as the renderer uses it.

    Attributes
    ----------
    shade : ``(points (N,3), normals (N,3), n_samples, keys (N,) int) -> DirectResult``
        Direct irradiance with ``n_samples`` shadow rays per point; ``keys`` choose which of
        the light's precomputed points each point gets (the same key, the same points).
        Called from several threads at once.
    min_samples : int
        Fewest samples ``shade`` accepts (1 for a point light).
    """

    shade: Callable[[np.ndarray, np.ndarray, int, np.ndarray], DirectResult]
    min_samples: int = 1


def light_direct_model(
    light: Light,
    caster: Occluders | None,
    shadow_rays: int,
    rng: np.random.Generator,
    ray_offset_m: float = 1e-4,
) -> DirectModel:
    """The light's box (a point for no extent) with shadow rays to its jittered grid, drawn
    here from ``rng`` finely enough for ``shadow_rays`` samples
    (:meth:`relight.core.light.Light.with_sampler`): what the view renderer and the patches'
    direct light shade with."""
    sampler = light.with_sampler(shadow_rays, rng).drawn()

    def shade(
        points: np.ndarray, normals: np.ndarray, n_samples: int, keys: np.ndarray
    ) -> DirectResult:
        d = direct_irradiance(
            points,
            normals,
            light.intensity_world,
            sampler,
            caster,
            n_samples,
            pixel_index=keys,
            ray_offset_m=ray_offset_m,
        )
        return DirectResult(d.E, d.E_unoccluded, d.visibility, d.stderr)

    return DirectModel(shade, 1 if sampler.is_point else 2)
