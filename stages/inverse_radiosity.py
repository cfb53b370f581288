"""Inverse radiosity: the light's goniometric and every polygon's reflectance from photographs.

Grosch, Müller, Kresse 2003, sections 2.2-2.3. In the bundle's convention
(``L = rho/pi (I(w) cos(theta) / r^2 + E_indirect)``, ``B = pi L``) a patch i of polygon k lit
by the light satisfies ``B_i = rho_k (I(w_i) G_i + H_i)``, where ``G_i`` is the mean of
``V cos(theta) / r^2`` over the patch's pixel footprints (:func:`light_geometry`) and
``H_i = sum_j F_ij B_j`` the indirect irradiance from the *measured* radiosities of all other
patches (divided by the patch's :func:`free_fraction` where it is partly buried). Hence

    EQ1   I(w_i) = (B_i / rho_k - H_i) / G_i            (rho_k known)
    EQ2   rho_k  = B_i / (I(w_i) G_i + H_i)              (I(w_i) known)

1. EQ1 on the known polygon's directly lit patches gives the first intensity samples.
2. Propagation (the paper's algorithm): the unknown polygon whose lit patches are seen from the
   light closest in angle to a known sample gets its reflectance from EQ2 (median over its
   patches near the known directions, with the nearest known intensity); its lit patches join
   the samples by EQ1; repeated until every polygon the light sees directly is done.
3. Joint refinement: with ``s_k = 1/rho_k``, EQ1 makes every sample's intensity linear in the
   s_k; the s_k of all polygons are solved together (weighted least squares, Huber IRLS) so
   that every sample's intensity is predicted by its neighbours in direction by a local
   linear fit: the goniometric is parametrised by the samples themselves and asked to be
   locally linear across every polygon border at once, so the propagation chain's error does
   not accumulate. (The known polygon's s is fixed: it sets the scale.)
4. Polygons seen but not lit directly: ``rho = B / H`` (median over patches), flagged.
5. H needs the radiosity of patches no view shows. The first pass fills an unseen patch with
   its polygon's mean measured radiosity (else every seen patch's mean); after each pass they
   are filled by a forward solve ``B_u = rho_u (E_u + F_us B_s + F_uu B_u)`` with the current
   goniometric (it fades to 0 beyond the samples' coverage) and reflectances, unseen polygons
   taking ``unseen_reflectance`` (flagged), and steps 1-4 repeat (``outer_iterations``).

Non-physical intermediates are clamped and counted (``Reconstruction.clamped``): EQ1
numerators ``B/rho - H < 0``, reflectances outside ``[0, max_reflectance]``. Every result has
an error: reflectance standard errors (patch scatter, or the joint fit's covariance), per-sample
intensity errors from the pixel noise and H's error, and the joint fit's roughness.

==========================  ================================================================
``min_lit_fraction``        a patch is lit directly when this fraction of its footprints sees
                            the light (0.5); ``full_lit_fraction`` (0.9): samples prefer these
``min_sample_share``        a lit patch gives an intensity sample when its direct share
                            ``I G / (I G + H)`` is at least this (0.05)
``min_direct_share``        a polygon whose median share is below this is flagged (0.1)
``max_reflectance``         reflectances are clamped to this (0.98)
``joint_neighbours``        neighbours of the joint refinement's local linear fits (8)
``outer_iterations``        passes of steps 1-5 (4)
``unseen_reflectance``      a number (0.7), ``"known"`` (grey at the known reflectance's
                            mean) or ``"mean"`` (area-weighted mean of the recovered ones)
``extrapolation_taper_deg`` the goniometric fades to 0 over this beyond coverage (20)
``fill_uncertainty``        relative error assumed for forward-filled radiosities (0.3)
==========================  ================================================================

The surfaces no view shows are mostly ceilings and the walls behind the camera; their
reflectance cannot be measured, and it sets the unseen part of H, to which the intensities are
sensitive (about 0.3 % per 1 % of reflectance when half of H comes from unseen surfaces; the
reflectances much less, the errors of I and H cancel in EQ2). The default 0.7 grey is a typical
interior value (ceilings 0.7-0.85, walls 0.5-0.7) and the paper's own known reflectance; the
mean of the recovered reflectances is biased low by floors, which every room photograph shows.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
from scipy.spatial import cKDTree

from stages.form_factors import stratified_triangle_points
from stages.goniometric import Goniometric, GoniometricError, frame_from_samples
from stages.patches import Patches
from stages.radiosity import solve_radiosity

logger = logging.getLogger(__name__)

MIN_G = 1e-12
"""Geometric terms (1/m^2) below this count as unlit."""
MAD_TO_SIGMA = 1.4826
"""Median absolute deviation -> standard deviation of a Gaussian."""
REL_NOISE_FLOOR = 0.005
"""Relative error floor of a measured radiosity in the joint fit's weights (model error)."""
HUBER_C = 1.345
"""Huber threshold of the joint refinement, in robust standard deviations."""


class InverseRadiosityError(ValueError):
    """The inversion cannot start (says which polygon or input and why)."""


@dataclasses.dataclass(frozen=True)
class InverseOptions:
    """Parameters of :func:`reconstruct` (see the module table)."""

    min_lit_fraction: float = 0.5
    full_lit_fraction: float = 0.9
    min_sample_share: float = 0.05
    min_direct_share: float = 0.1
    max_reflectance: float = 0.98
    joint: bool = True
    joint_neighbours: int = 8
    outer_iterations: int = 4
    unseen_reflectance: str | float = 0.7
    extrapolation_taper_deg: float = 20.0
    fill_uncertainty: float = 0.3


@dataclasses.dataclass(frozen=True)
class LightGeometry:
    """The light's geometric term at every patch.

    direction : float64 (P, 3), unit world direction from the light to the patch (G-weighted
        mean over its points; to the points' centroid where unlit)
    G : float64 (P,), mean over the points of ``V max(cos theta, 0) / r^2``, 1/m^2
    lit_fraction : float64 (P,), fraction of points facing and seeing the light
    distance_m : float64 (P,), light to the points' centroid
    """

    direction: np.ndarray
    G: np.ndarray
    lit_fraction: np.ndarray
    distance_m: np.ndarray


def light_geometry(
    patches: Patches,
    caster,
    light_position: np.ndarray,
    point_offsets: np.ndarray,
    points: np.ndarray,
    *,
    rng: np.random.Generator,
    extent: np.ndarray | None = None,
    fill_strata: int = 4,
    min_points: int = 4,
    ray_offset_m: float = 1e-4,
) -> LightGeometry:
    """``V cos(theta) / r^2`` of every patch, averaged over its pixel footprints.

    Parameters
    ----------
    patches : the patches; ``caster`` a RayCaster over the scene (any triangulation of it)
    light_position : (3,) world metres
    point_offsets, points : CSR footprints per patch (``PatchRadiosity.point_offsets/points``);
        patches with fewer than ``min_points`` use ``fill_strata``^2 stratified points instead
    rng : random generator of the fill points and the light-box jitter
    extent : (3,) metres, the light's axis-aligned box; each point's shadow ray goes to one
        uniform point of it (None or zeros: the centre)
    """
    x_L = np.asarray(light_position, dtype=np.float64).reshape(3)
    if not np.isfinite(x_L).all():
        raise InverseRadiosityError(f"light position {x_L} is not finite")
    p = len(patches)
    counts = np.diff(np.asarray(point_offsets))
    if counts.shape != (p,) or len(points) != counts.sum():
        raise InverseRadiosityError(f"point_offsets must be ({p + 1},) and match the points")
    own = counts >= min_points
    fill = np.flatnonzero(~own)
    fill_pts = stratified_triangle_points(
        patches.vertices[patches.triangles[fill]], fill_strata, rng
    ).reshape(-1, 3)
    sel = np.repeat(own, counts)
    pts = np.concatenate([np.asarray(points, np.float64)[sel], fill_pts])
    owner = np.concatenate([np.repeat(np.arange(p), counts)[sel], np.repeat(fill, fill_strata**2)])
    n = patches.normals[owner]
    # Trace one shadow ray per point to a jittered point of the light's box
    target = np.broadcast_to(x_L, pts.shape).copy()
    if extent is not None and np.any(np.asarray(extent) > 0):
        target += (rng.random(pts.shape) - 0.5) * np.asarray(extent, dtype=np.float64)
    to_light = target - pts
    r = np.maximum(np.linalg.norm(to_light, axis=1), 1e-9)
    cos = np.einsum("ij,ij->i", to_light, n) / r
    facing = cos > 0
    vis = np.zeros(len(pts), bool)
    if facing.any():
        o = pts[facing] + ray_offset_m * n[facing]
        d = target[facing] - o
        dist = np.linalg.norm(d, axis=1)
        vis[facing] = ~caster.occluded(o, d, 0.0, np.maximum(dist - ray_offset_m, 0.0))
    g = np.where(facing & vis, cos, 0.0) / r**2
    num = np.maximum(np.bincount(owner, minlength=p), 1)

    def mean(values: np.ndarray) -> np.ndarray:
        return np.bincount(owner, weights=values, minlength=p) / num

    G = mean(g)
    unit = (pts - x_L) / np.linalg.norm(pts - x_L, axis=1, keepdims=True).clip(1e-12)
    to_c = np.stack([mean(pts[:, c]) for c in range(3)], 1) - x_L
    mean_dir = np.stack([mean(g * unit[:, c]) for c in range(3)], 1)
    mean_dir = np.where((G > MIN_G)[:, None], mean_dir, to_c)
    mean_dir /= np.linalg.norm(mean_dir, axis=1, keepdims=True).clip(1e-12)
    return LightGeometry(
        direction=mean_dir,
        G=G,
        lit_fraction=mean((vis & facing) * 1.0),
        distance_m=np.linalg.norm(to_c, axis=1),
    )


def free_fraction(
    patches: Patches,
    caster,
    *,
    rng: np.random.Generator,
    strata: int = 3,
    rays: int = 8,
    ray_offset_m: float = 1e-4,
) -> np.ndarray:
    """Fraction (P,) of each patch's area not buried inside other geometry.

    A point is buried (under a box standing on the floor) when at least 3/4 of ``rays``
    cosine-distributed rays from it hit the back of a face. A buried part receives no
    indirect light, so the patch mean ``H = F B`` understates what its visible part gets by
    this fraction; :func:`reconstruct` divides it out.
    """
    m = strata * strata
    x = stratified_triangle_points(patches.vertices[patches.triangles], strata, rng)
    n = np.repeat(patches.normals, m * rays, axis=0)
    x = np.repeat(x.reshape(-1, 3), rays, axis=0)
    # Cosine-weighted directions about each normal
    u1, u2 = rng.random(len(x)), rng.random(len(x))
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    r, phi = np.sqrt(u1), 2 * math.pi * u2
    d = (r * np.cos(phi))[:, None] * t1 + (r * np.sin(phi))[:, None] * t2
    d += np.sqrt(np.maximum(1 - u1, 0))[:, None] * n
    hits = caster.intersect(x + ray_offset_m * n, d)
    back = hits.hit.copy()
    nh = caster.face_normals[np.maximum(hits.prim_id, 0)]
    back[back] = np.einsum("ij,ij->i", d[back], nh[back]) > 0
    buried = back.reshape(-1, rays).mean(axis=1) >= 0.75
    return 1.0 - buried.reshape(len(patches), m).mean(axis=1)


@dataclasses.dataclass(frozen=True)
class Reconstruction:
    """What :func:`reconstruct` recovers (K polygons, P patches, S samples).

    rho : float64 (K, 3), reflectance per polygon (the assumed value for unseen ones)
    rho_stderr : float64 (K, 3), standard error (0 for the known, inf where assumed)
    status : K of ``known``, ``direct``, ``indirect`` (seen, not lit directly), ``unseen``
    uncertain : {polygon name: reason}
    sample_patch : int64 (S,), the patches the intensity samples come from
    sample_direction : float64 (S, 3), unit world directions from the light
    sample_intensity, sample_stderr : float64 (S, 3), photo units x m^2
    goniometric : fitted to the samples, in the frame ``luminaire_from_world`` (rows =
        luminaire x, y, z axes in world; z = -beam axis)
    B_filled : float64 (P, 3), measured radiosities, the unseen ones forward-filled
    H : float64 (P, 3), indirect irradiance ``F B_filled``; ``H_stderr`` its error
    order : polygon names in the order the propagation recovered them
    propagation_rho : float64 (K, 3), reflectances of step 2 (before the joint refinement)
    direct_share : float64 (K,), median ``I G / (I G + H)`` over each polygon's samples
    clamped : {what: count} of non-physical intermediates clamped
    roughness : relative RMS of the joint fit's intensity prediction residuals
    iterations, rho_change : outer passes run, and the last one's max relative change
    unseen_rho : (3,) the reflectance assumed for unseen polygons
    """

    rho: np.ndarray
    rho_stderr: np.ndarray
    status: tuple[str, ...]
    uncertain: dict[str, str]
    sample_patch: np.ndarray
    sample_direction: np.ndarray
    sample_intensity: np.ndarray
    sample_stderr: np.ndarray
    goniometric: Goniometric
    luminaire_from_world: np.ndarray
    B_filled: np.ndarray
    H: np.ndarray
    H_stderr: np.ndarray
    order: tuple[str, ...]
    propagation_rho: np.ndarray
    direct_share: np.ndarray
    clamped: dict[str, int]
    roughness: float
    iterations: int
    rho_change: float
    unseen_rho: np.ndarray


class _Counter(dict):
    def add(self, key: str, n: int) -> None:
        self[key] = self.get(key, 0) + int(n)


def eq1_intensity(B, rho, H, G, counter: _Counter | None = None) -> np.ndarray:
    """EQ1: ``I = (B/rho - H) / G`` per channel, (N, 3); negative numerators clamped to 0."""
    num = np.asarray(B) / np.asarray(rho) - np.asarray(H)
    if counter is not None:
        counter.add("eq1_negative", int((num < 0).sum()))
    return np.maximum(num, 0.0) / np.maximum(np.asarray(G), MIN_G)[..., None]


def eq2_reflectance(B, I, G, H, max_rho: float, counter: _Counter | None = None) -> np.ndarray:
    """EQ2: ``rho = B / (I G + H)`` per channel, (N, 3), clamped to [0, max_rho] (counted)."""
    den = np.asarray(I) * np.asarray(G)[..., None] + np.asarray(H)
    rho = np.divide(B, den, out=np.full(np.shape(B), float(max_rho)), where=den > 0)
    if counter is not None:
        counter.add("reflectance_above_max", int((rho > max_rho).sum()))
        counter.add("reflectance_negative", int((rho < 0).sum()))
    return np.clip(rho, 0.0, max_rho)


def _robust_mean(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median per column of (n, 3) and its standard error (MAD, x 1.2533 for the median)."""
    med = np.median(values, axis=0)
    mad = np.median(np.abs(values - med), axis=0)
    return med, 1.2533 * MAD_TO_SIGMA * mad / math.sqrt(max(values.shape[0] - 1, 1))


def _angles(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angle (radians) from each unit row of ``b`` to its nearest row of ``a``, and its index."""
    chord, idx = cKDTree(a).query(b, k=1)
    return 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0)), idx


def _spacing(d: np.ndarray) -> float:
    """Median angle (radians) from each unit row of ``d`` to its nearest other row."""
    if len(d) < 2:
        return 0.0
    chord, _ = cKDTree(d).query(d, k=2)
    return float(np.median(2.0 * np.arcsin(np.clip(chord[:, 1] / 2.0, 0.0, 1.0))))


def _propagate(lit, full, B, H, geo, polygon, known, rho_known, opts, counter):
    """Steps 1-2. ``lit``: patches the light sees; ``full``: fully lit ones (preferred).

    Returns rho (K, 3), rho_stderr (K, 3), done (K,) bool, order (polygon indices) and the
    sample patches (int64).
    """
    K = int(polygon.max()) + 1
    rho, err, done = np.zeros((K, 3)), np.full((K, 3), np.inf), np.zeros(K, bool)
    rho[known], err[known], done[known] = rho_known, 0.0, True

    def candidates(k: int) -> np.ndarray:
        c = np.flatnonzero(full & (polygon == k))
        return c if c.size else np.flatnonzero(lit & (polygon == k))

    def samples_of(k: int) -> tuple[np.ndarray, np.ndarray]:
        c = candidates(k)
        I_c = eq1_intensity(B[c], rho[k], H[c], geo.G[c], counter)
        direct = I_c * geo.G[c, None]
        keep = (direct / np.maximum(direct + H[c], 1e-30)).mean(axis=1) >= opts.min_sample_share
        if not keep.any() and k == known:
            keep[:] = True  # a barely lit known polygon still anchors the intensities (flagged)
        return c[keep], I_c[keep]

    sample_idx, I = samples_of(known)
    order = [known]
    while sample_idx.size and (lit & ~done[polygon]).any():
        dirs = geo.direction[sample_idx]
        # Choose the polygon closest in angle to a known intensity (its 3rd-closest patch)
        best, best_score = -1, np.inf
        for k in np.unique(polygon[lit & ~done[polygon]]):
            a = np.sort(_angles(dirs, geo.direction[candidates(int(k))])[0])
            if a[min(2, a.size - 1)] < best_score:
                best, best_score = int(k), a[min(2, a.size - 1)]
        # EQ2 on its patches near known directions, with the nearest known intensity
        c = candidates(best)
        a, nn = _angles(dirs, geo.direction[c])
        near = a <= max(2.0 * best_score, _spacing(dirs), 1e-9)
        rho_i = eq2_reflectance(
            B[c[near]], I[nn[near]], geo.G[c[near]], H[c[near]], opts.max_reflectance, counter
        )
        rho[best], err[best] = _robust_mean(rho_i)
        rho[best] = np.maximum(rho[best], 1e-6)
        done[best] = True
        order.append(best)
        logger.info(
            "propagation: polygon %d from %d patches %.2f deg from known directions: rho %s",
            best,
            int(near.sum()),
            math.degrees(best_score),
            np.round(rho[best], 4),
        )
        # Its own directions join the known ones
        new_idx, new_I = samples_of(best)
        sample_idx, I = np.concatenate([sample_idx, new_idx]), np.concatenate([I, new_I])
    return rho, err, done, order, sample_idx


def _local_linear_weights(d: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Weights predicting each unit direction's value from its k nearest others, exact for
    values linear in the tangent plane (Gaussian-weighted local plane fit; a weighted mean
    where the neighbours are collinear). Returns idx (N, k) and w (N, k)."""
    k = min(k, len(d) - 1)
    chord, idx = cKDTree(d).query(d, k=k + 1)
    chord, idx = chord[:, 1:], idx[:, 1:]
    h = max(float(np.median(chord)), 1e-9)
    omega = np.exp(-((chord / h) ** 2))
    helper = np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(d, e1)
    rel = d[idx] - d[:, None, :]
    X = np.stack(
        [
            np.ones_like(chord),
            np.einsum("nkc,nc->nk", rel, e1) / h,
            np.einsum("nkc,nc->nk", rel, e2) / h,
        ],
        axis=-1,
    )
    XtW = X.transpose(0, 2, 1) * omega[:, None, :]
    normal = XtW @ X
    w = omega / omega.sum(axis=1, keepdims=True)
    ok = np.linalg.cond(normal) < 1e6
    if ok.any():
        w[ok] = np.linalg.solve(normal[ok], XtW[ok])[:, 0, :]
    return idx, w


def _joint(samples, B, B_err, H, geo, polygon, known, rho0, opts, counter):
    """Step 3 (module docstring), per channel. Returns rho (K, 3), rho_stderr (K, 3) (inf for
    polygons without samples, which keep ``rho0``) and the relative RMS roughness."""
    rho, err = rho0.copy(), np.full_like(rho0, np.inf)
    cols = [int(k) for k in np.unique(polygon[samples]) if k != known]
    if not cols or len(samples) < 4:
        return rho, err, 0.0
    col_of = np.full(rho0.shape[0], -1)
    col_of[cols] = np.arange(len(cols))
    poly, G = polygon[samples], geo.G[samples]
    idx, w = _local_linear_weights(geo.direction[samples], opts.joint_neighbours)
    n, m = len(samples), len(cols)
    rows = np.repeat(np.arange(n), idx.shape[1]).reshape(idx.shape)
    is_known = poly == known
    rough = []
    for c in range(3):
        Bc, Hc = B[samples, c], H[samples, c]
        # I_i = D_i s_k + h_i (EQ1); the known polygon's s is fixed
        D, h = Bc / G, -Hc / G
        h[is_known] += D[is_known] / rho0[known, c]
        D[is_known] = 0.0
        M = np.zeros((n, m))
        M[np.flatnonzero(~is_known), col_of[poly[~is_known]]] += D[~is_known]
        nb = col_of[poly[idx]]
        np.add.at(M, (rows[nb >= 0], nb[nb >= 0]), -(w * D[idx])[nb >= 0])
        r0 = h - (w * h[idx]).sum(axis=1)
        # Weights: each sample's relative intensity noise (propagation values as the scale)
        I0 = np.abs((Bc / rho0[poly, c] - Hc) / G) + 1e-30
        rel = np.maximum(B_err[samples, c] / np.maximum(Bc, 1e-30), REL_NOISE_FLOOR)
        base = 1.0 / (I0 * rel * (1.0 + Bc / rho0[poly, c] / np.maximum(I0 * G, 1e-30)))
        robust = np.ones(n)
        for _ in range(5):
            Mw = M * (base * robust)[:, None]
            x, *_ = np.linalg.lstsq(Mw, -r0 * base * robust, rcond=None)
            z = (M @ x + r0) * base
            scale = MAD_TO_SIGMA * np.median(np.abs(z)) + 1e-30
            robust = np.minimum(1.0, HUBER_C * scale / np.maximum(np.abs(z), 1e-300))
        res = M @ x + r0
        s2 = float(np.sum((res * base * robust) ** 2) / max(n - m, 1))
        cov = s2 * np.linalg.pinv(Mw.T @ Mw)
        rough.append(float(np.sqrt(np.median((res / I0) ** 2))))
        for k in cols:
            s = x[col_of[k]]
            if not s > 1.0 / opts.max_reflectance:
                counter.add("reflectance_above_max", 1)
                s = 1.0 / opts.max_reflectance
            rho[k, c] = 1.0 / s
            err[k, c] = math.sqrt(max(cov[col_of[k], col_of[k]], 0.0)) * rho[k, c] ** 2
    return rho, err, float(np.sqrt(np.mean(np.square(rough))))


def _forward_fill(F, B_meas, seen, polygon, rho_poly, E):
    """Radiosity of unseen patches: B_u = rho_u (E_u + F_us B_s + F_uu B_u), B_s measured."""
    B = B_meas.copy()
    u, s = np.flatnonzero(~seen), np.flatnonzero(seen)
    if u.size:
        E_u = E[u] + F[np.ix_(u, s)] @ B_meas[s]
        rho_u = np.clip(rho_poly[polygon[u]], 0.0, 0.999)
        sol = solve_radiosity(
            F[np.ix_(u, u)], rho_u, E_u, method="gmres", tol=1e-5, raise_on_failure=False
        )
        B[u] = sol.B
    return B


def _unseen_prior(opts: InverseOptions, rho_known, rho_rec, area_rec) -> np.ndarray:
    u = opts.unseen_reflectance
    if u == "known":
        return np.full(3, float(np.mean(rho_known)))
    if u == "mean":
        return (area_rec[:, None] * rho_rec).sum(0) / max(area_rec.sum(), 1e-30)
    value = float(u)
    if not 0 <= value < 1:
        raise InverseRadiosityError(f"unseen_reflectance must be in [0, 1), got {value}")
    return np.full(3, value)


def fit_goniometric(
    dir_in_world: np.ndarray, I: np.ndarray, taper_deg: float = 20.0
) -> tuple[Goniometric, np.ndarray]:
    """The goniometric of intensity samples and its frame ``luminaire_from_world``.

    The frame puts nadir on the samples' intensity-weighted mean direction (the world frame if
    they have no dominant axis). Beyond the samples' coverage the table fades linearly to 0
    over ``taper_deg``: no sample says the light shines there, and an intensity carried on
    from the nearest samples would light surfaces (a ceiling above a downlight) it never lit.
    """
    try:
        frame = frame_from_samples(dir_in_world, weights=I.sum(axis=1) + 1e-30)
    except GoniometricError:
        logger.warning("intensity samples have no dominant axis: luminaire frame = world")
        frame = np.eye(3)
    d = dir_in_world @ frame.T
    if len(I) < 3:  # from_samples needs 3: repeat the first, nudged
        pad = 3 - len(I)
        d = np.vstack([d, d[:1] + np.array([[1e-3, 0, 0], [0, 1e-3, 0]])[:pad]])
        I = np.vstack([I, np.repeat(I[:1], pad, axis=0)])
    g = Goniometric.from_samples(d, I)
    beyond = np.maximum(g.nearest_sample_deg - g.coverage_deg, 0.0)
    fade = np.clip(1.0 - beyond / taper_deg, 0.0, 1.0)
    return dataclasses.replace(g, rgb=g.rgb * fade[:, :, None]), frame


def reconstruct(
    patches: Patches,
    B: np.ndarray,
    B_stderr: np.ndarray,
    seen: np.ndarray,
    F: np.ndarray,
    geo: LightGeometry,
    known_polygon: int,
    known_rho: np.ndarray,
    options: InverseOptions | None = None,
    *,
    F_row_stderr: np.ndarray | None = None,
    B_unseen: np.ndarray | None = None,
    free: np.ndarray | None = None,
) -> Reconstruction:
    """Steps 1-5 of the module docstring.

    Parameters
    ----------
    patches : the scene's P patches
    B, B_stderr : float (P, 3), measured radiosity (pi x mean radiance) and its standard error
    seen : bool (P,), patches some view measured
    F : float (P, P), form factors (patch i to patch j)
    geo : :class:`LightGeometry` at the light position
    known_polygon, known_rho : index of the polygon of known reflectance, its RGB (3,)
    options : :class:`InverseOptions`
    F_row_stderr : optional float (P,), standard error of F's row sums (enters H's error)
    B_unseen : optional float (P, 3), a first estimate of the unseen patches' radiosity
        (e.g. a forward model's); default their polygon's mean measured radiosity
    free : optional float (P,), :func:`free_fraction`: H of a patch partly buried in other
        geometry is divided by it (its seen part gets all of the patch's indirect light)

    Raises
    ------
    InverseRadiosityError
        Shapes disagree, a known reflectance outside (0, 1), or the known polygon has no seen
        patch the light shines on (nothing anchors the intensities).
    """
    opts = options or InverseOptions()
    names = patches.polygon_names
    K, P = len(names), len(patches)
    polygon = np.asarray(patches.polygon)
    B = np.asarray(B, dtype=np.float64)
    B_err = np.asarray(B_stderr, dtype=np.float64)
    seen = np.asarray(seen, bool)
    rho_known = np.asarray(known_rho, dtype=np.float64).reshape(3)
    if B.shape != (P, 3) or B_err.shape != (P, 3) or seen.shape != (P,) or F.shape != (P, P):
        raise InverseRadiosityError(
            f"shapes disagree with {P} patches: B {B.shape}, B_stderr {B_err.shape}, "
            f"seen {seen.shape}, F {F.shape}"
        )
    if not (rho_known.min() > 0 and rho_known.max() < 1):
        raise InverseRadiosityError(f"known reflectance {rho_known} must lie in (0, 1)")
    if not (np.isfinite(B).all() and np.isfinite(B_err).all()):
        raise InverseRadiosityError("measured radiosities B or B_stderr are not finite")
    lit = seen & (geo.lit_fraction >= opts.min_lit_fraction) & (geo.G > MIN_G)
    full = lit & (geo.lit_fraction >= opts.full_lit_fraction)
    if not (lit & (polygon == known_polygon)).any():
        n_seen = int((seen & (polygon == known_polygon)).sum())
        why = (
            "is seen in no view"
            if n_seen == 0
            else f"has {n_seen} seen patches but the light shines directly on none of them "
            f"(lit fraction >= {opts.min_lit_fraction})"
        )
        raise InverseRadiosityError(
            f"known polygon {names[known_polygon]!r} {why}: no intensity can be anchored; "
            "give the reflectance of a seen polygon the light shines on"
        )
    counter = _Counter()
    area = np.bincount(polygon, weights=patches.areas, minlength=K)
    seen_poly = np.bincount(polygon[seen], minlength=K) > 0
    Ff = np.asarray(F, dtype=np.float64)

    # First fill of unseen patches: their polygon's mean measured radiosity, else the scene's
    B_fill = B.copy()
    for k in range(K):
        u, s = (polygon == k) & ~seen, (polygon == k) & seen
        B_fill[u] = B[s].mean(axis=0) if s.any() else B[seen].mean(axis=0)
    if B_unseen is not None:
        B_fill[~seen] = np.asarray(B_unseen, dtype=np.float64)[~seen]
    rho = np.zeros((K, 3))
    rho_change, it, rough = np.inf, 0, 0.0
    free_f = np.ones(P) if free is None else np.clip(np.asarray(free, np.float64), 0.05, 1.0)
    for it in range(1, max(opts.outer_iterations, 1) + 1):
        counter = _Counter()  # the clamps of the last pass are reported
        H = (Ff @ B_fill) / free_f[:, None]
        rho_p, err, done, order, samples = _propagate(
            lit, full, B, H, geo, polygon, known_polygon, rho_known, opts, counter
        )
        rho_new = rho_p.copy()
        if opts.joint:
            rho_j, err_j, rough = _joint(
                samples, B, B_err, H, geo, polygon, known_polygon, rho_p, opts, counter
            )
            refined = np.isfinite(err_j).all(axis=1)
            rho_new[refined], err[refined] = rho_j[refined], err_j[refined]
        # Polygons seen but not lit directly: rho = B / H
        for k in np.flatnonzero(seen_poly & ~done):
            sk = np.flatnonzero(seen & (polygon == k) & (H.min(axis=1) > 0))
            if sk.size:
                zero = np.zeros(sk.size)
                rho_k = eq2_reflectance(
                    B[sk], zero[:, None], zero, H[sk], opts.max_reflectance, counter
                )
                rho_new[k], err[k] = _robust_mean(rho_k)
        recovered = seen_poly & (rho_new.max(axis=1) > 0)
        prior = _unseen_prior(opts, rho_known, rho_new[recovered], area[recovered])
        rho_new[~recovered] = prior
        rho_change = float(np.max(np.abs(rho_new - rho) / np.maximum(rho_new, 1e-6)))
        rho_prev, rho = rho, rho_new
        # Intensity samples by EQ1 with the current reflectances; the goniometric from them
        I_s = eq1_intensity(B[samples], rho[polygon[samples]], H[samples], geo.G[samples])
        gonio, frame = fit_goniometric(geo.direction[samples], I_s, opts.extrapolation_taper_deg)
        logger.info(
            "outer pass %d: max relative reflectance change %.2e (polygon %r)",
            it,
            rho_change,
            names[
                int(np.argmax(np.max(np.abs(rho_new - rho_prev) / np.maximum(rho_new, 1e-6), 1)))
            ],
        )
        if it == opts.outer_iterations or seen.all():
            break
        # Forward-fill the unseen patches with the current light and reflectances
        E = gonio.intensity_world(geo.direction, frame) * geo.G[:, None]
        B_fill = _forward_fill(Ff, B, seen, polygon, rho, E)

    # Errors of H (pixel noise, F's row error, the fill) and of the samples
    row_err = np.zeros(P) if F_row_stderr is None else np.asarray(F_row_stderr, np.float64)
    H_err = np.sqrt(
        (Ff**2) @ (B_err**2)
        + (opts.fill_uncertainty * (Ff[:, ~seen] @ B_fill[~seen])) ** 2
        + (row_err[:, None] * H) ** 2
    )
    I_err = np.sqrt((B_err[samples] / rho[polygon[samples]]) ** 2 + H_err[samples] ** 2)
    I_err /= geo.G[samples, None]
    direct = I_s * geo.G[samples, None]
    frac = (direct / np.maximum(direct + H[samples], 1e-30)).mean(axis=1)
    share = np.zeros(K)
    for k in np.unique(polygon[samples]):
        share[k] = float(np.median(frac[polygon[samples] == k]))

    # Status and flags of every polygon
    status, uncertain = [], {}
    for k in range(K):
        if k == known_polygon:
            status.append("known")
        elif done[k]:
            status.append("direct")
        elif seen_poly[k]:
            status.append("indirect")
            uncertain[names[k]] = "not lit directly: reflectance from indirect light alone"
        else:
            status.append("unseen")
            uncertain[names[k]] = (
                f"seen in no view: reflectance assumed {np.round(prior, 3).tolist()} "
                f"(unseen_reflectance={opts.unseen_reflectance!r}) for the indirect light"
            )
            err[k] = np.inf
        if status[-1] in ("known", "direct") and share[k] < opts.min_direct_share:
            uncertain[names[k]] = (
                f"barely lit directly (direct share {share[k]:.3f} of its irradiance): "
                "its intensities and reflectance are uncertain"
            )
    err[known_polygon] = 0.0
    return Reconstruction(
        rho=rho,
        rho_stderr=err,
        status=tuple(status),
        uncertain=uncertain,
        sample_patch=samples,
        sample_direction=geo.direction[samples],
        sample_intensity=I_s,
        sample_stderr=I_err,
        goniometric=gonio,
        luminaire_from_world=frame,
        B_filled=B_fill,
        H=H,
        H_stderr=H_err,
        order=tuple(names[k] for k in order),
        propagation_rho=rho_p,
        direct_share=share,
        clamped=dict(counter),
        roughness=rough,
        iterations=it,
        rho_change=rho_change,
        unseen_rho=prior,
    )
