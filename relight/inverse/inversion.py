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
   goniometric (extended beyond the samples by the ``extrapolation`` prior) and reflectances,
   unseen polygons taking ``unseen_reflectance`` (flagged), and steps 1-4 repeat
   (``outer_iterations``).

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
``extrapolation``           the prior beyond the samples (``symmetry``: fill from the detected
                            symmetry, hold the level beyond; ``symmetry_taper``: fill, fade
                            beyond; ``taper``: fade only, the default; see
                            :mod:`relight.core.goniometric_extrapolation`)
``extrapolation_taper_deg`` the ``*taper`` priors fade to 0 over this beyond coverage (20)
``..._error_growth_deg``    an assumed direction's error reaches its value this far out (30)
``fill_uncertainty``        relative error assumed for forward-filled radiosities (0.3)
==========================  ================================================================

The surfaces no view shows are mostly ceilings and the walls behind the camera; their
reflectance cannot be measured, and it sets the unseen part of H, to which the intensities are
sensitive (about 0.3 % per 1 % of reflectance when half of H comes from unseen surfaces; the
reflectances much less, the errors of I and H cancel in EQ2). The default 0.7 grey is a typical
interior value (ceilings 0.7-0.85, walls 0.5-0.7) and the paper's own known reflectance; the
mean of the recovered reflectances is biased low by floors, which every room photograph shows.

Why ``taper`` is still the default: on the example room (a Mitsuba spot, true light) the
``symmetry_taper`` prior lights the unseen walls as the spot does (the front wall's direct
irradiance 20.5 against the true 18.4; the fade gave 2.4), and so exposes the 0.7 prior of
those walls (true 0.5-0.6): the intensity samples' median error goes from 2.3 % to 4.9 %; with
``unseen_reflectance=0.6`` it is 2.1 % (p90 2.9 %, the fade's 3.8 %). The fade's good figure is
two errors cancelling; the switch waits for unseen reflectances that are estimated, not assumed.
The ``symmetry`` prior (hold beyond) suits a bare bulb, not a spot (its ceiling is lit: 41 %).

Modules: :mod:`relight.inverse.definitions` (options, result types, error),
:mod:`relight.inverse.light_geometry`
(G, the directions and the free fraction), :mod:`relight.inverse.propagation` (EQ1, EQ2, steps
1-2), :mod:`relight.inverse.joint` (step 3) and this one (steps 4-5, the outer loop, the errors
and flags: :func:`reconstruct`).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from relight.core.artifacts.patches import Patches
from relight.core.goniometric import Goniometric, GoniometricError
from relight.core.goniometric_extrapolation import Extrapolation, extrapolate
from relight.core.goniometric_fit import beam_aligned_luminaire_from_world
from relight.inverse.definitions import (
    MIN_G,
    ClampCounter,
    InverseOptions,
    InverseRadiosityError,
    InversionInputs,
    LightGeometry,
    Reconstruction,
)
from relight.inverse.joint import refine_jointly
from relight.inverse.propagation import eq1_intensity, eq2_reflectance, propagate, robust_mean
from relight.transport.radiosity_solver import solve_radiosity

logger = logging.getLogger(__name__)

FREE_FLOOR = 0.05
"""A patch's free fraction is floored at this (H of an almost buried patch stays finite)."""
FORWARD_RHO_MAX = 0.999
"""Reflectances of the forward fill are clamped below this (the solve must converge)."""
MIN_SYMMETRY_SAMPLES = 30
"""Fewer intensity samples than this are not tested for symmetry (the ``taper`` prior)."""


def _forward_fill(F, B_meas, seen, polygon, rho_poly, E):
    """Radiosity of unseen patches: B_u = rho_u (E_u + F_us B_s + F_uu B_u), B_s measured."""
    B = B_meas.copy()
    u, s = np.flatnonzero(~seen), np.flatnonzero(seen)
    if u.size:
        E_u = E[u] + F[np.ix_(u, s)] @ B_meas[s]
        rho_u = np.clip(rho_poly[polygon[u]], 0.0, FORWARD_RHO_MAX)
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
    dir_in_world: np.ndarray,
    I: np.ndarray,
    taper_deg: float = 20.0,
    *,
    I_err: np.ndarray | None = None,
    prior: str = "taper",
    error_growth_deg: float = 30.0,
    frames: dict[str, np.ndarray] | None = None,
) -> tuple[Goniometric, np.ndarray, Extrapolation]:
    """The goniometric of intensity samples, its ``luminaire_from_world`` and how it was
    extended beyond the samples (:func:`relight.core.goniometric_extrapolation.extrapolate`).

    The luminaire frame starts with nadir on the samples' intensity-weighted mean direction
    (the world frame if they have no dominant axis); under the ``symmetry*`` priors it is
    refined to the detected symmetry's axis and plane, the nodes the samples' mirror images
    reach are filled from them, and the rest either hold the nearest samples' level
    (``symmetry``) or fade to 0 over ``taper_deg`` (``symmetry_taper``, ``taper``: no sample
    says the light shines there). ``I_err`` (default 2 % of each sample plus 1 % of the
    brightest) weighs the symmetry tests; ``frames`` reuses an earlier detection's frames.
    """
    try:
        luminaire_from_world = beam_aligned_luminaire_from_world(
            dir_in_world, weights=I.sum(axis=1) + 1e-30
        )
    except GoniometricError:
        logger.warning("intensity samples have no dominant axis: luminaire frame = world")
        luminaire_from_world = np.eye(3)
    if I_err is None:
        I_err = 0.02 * np.abs(I) + 0.01 * max(float(np.abs(I).max()), 1e-30)
    I_err = np.maximum(I_err, 1e-6 * max(float(np.abs(I).max()), 1e-30))
    d = np.asarray(dir_in_world, dtype=np.float64)
    if len(I) < MIN_SYMMETRY_SAMPLES:  # too few to test: fit_samples needs 3, pad if short
        prior = "taper"
        pad = max(3 - len(I), 0)
        d_l = d @ luminaire_from_world.T
        d_l = np.vstack([d_l, d_l[:1] + np.array([[1e-3, 0, 0], [0, 1e-3, 0]])[:pad]])
        d = d_l @ luminaire_from_world
        I = np.vstack([I, np.repeat(I[:1], pad, axis=0)])
        I_err = np.vstack([I_err, np.repeat(I_err[:1], pad, axis=0)])
    return extrapolate(
        d, I, I_err, luminaire_from_world, prior, taper_deg=taper_deg,
        error_growth_deg=error_growth_deg, frames=frames,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True, eq=False)
class _Pass:
    """One outer pass (steps 1-4): the reflectances, the intensity samples and the goniometric
    fitted to them, with the indirect irradiance H it used and the clamps it counted."""

    H: np.ndarray
    rho_p: np.ndarray
    rho: np.ndarray
    err: np.ndarray
    done: np.ndarray
    order: list[int]
    samples: np.ndarray
    prior: np.ndarray
    I_s: np.ndarray
    goniometric: Goniometric
    luminaire_from_world: np.ndarray
    counter: ClampCounter
    rough: float | None
    H_err: np.ndarray
    I_err: np.ndarray
    extrapolation: Extrapolation


def _check_inputs(patches: Patches, B, B_stderr, seen, F, known_rho):
    """B, B_stderr, seen and the known reflectance as float64 / bool arrays, or an error."""
    P = len(patches)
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
    return B, B_err, seen, rho_known


def _check_anchor(patches: Patches, seen, lit, known_polygon: int, opts: InverseOptions) -> None:
    """The known polygon must have a seen patch the light shines on."""
    polygon = np.asarray(patches.polygon)
    if not (lit & (polygon == known_polygon)).any():
        n_seen = int((seen & (polygon == known_polygon)).sum())
        why = (
            "is seen in no view"
            if n_seen == 0
            else f"has {n_seen} seen patches but the light shines directly on none of them "
            f"(lit fraction >= {opts.min_lit_fraction})"
        )
        raise InverseRadiosityError(
            f"known polygon {patches.polygon_names[known_polygon]!r} {why}: no intensity can "
            "be anchored; give the reflectance of a seen polygon the light shines on"
        )
    if opts.outer_iterations < 1:
        raise InverseRadiosityError(f"outer_iterations must be >= 1, got {opts.outer_iterations}")


def _first_fill(sc: InversionInputs, B_unseen: np.ndarray | None) -> np.ndarray:
    """First fill of unseen patches: their polygon's mean measured radiosity, else the
    scene's (or ``B_unseen`` where given)."""
    B, seen, polygon = sc.B, sc.seen, sc.polygon
    B_fill = B.copy()
    for k in range(len(sc.names)):
        u, s = (polygon == k) & ~seen, (polygon == k) & seen
        B_fill[u] = B[s].mean(axis=0) if s.any() else B[seen].mean(axis=0)
    if B_unseen is not None:
        B_fill[~seen] = np.asarray(B_unseen, dtype=np.float64)[~seen]
    return B_fill


def _outer_pass(
    sc: InversionInputs, B_fill: np.ndarray, opts: InverseOptions, F_row_stderr, frames
) -> _Pass:
    """Steps 1-4 with the indirect irradiance of ``B_fill``, and the goniometric of the
    intensity samples by EQ1 with the reflectances found (weighed by their errors, with the
    symmetry frames ``frames`` of an earlier pass if given)."""
    counter = ClampCounter()  # the clamps of the last pass are reported
    B, polygon, geo = sc.B, sc.polygon, sc.geo
    H = (sc.F @ B_fill) / sc.free[:, None]
    rho_p, err, done, order, samples = propagate(sc, H, opts, counter)
    rho_new, rough = rho_p.copy(), None
    if opts.joint:
        rho_j, err_j, rough = refine_jointly(sc, samples, H, rho_p, opts, counter)
        refined = np.isfinite(err_j).all(axis=1)
        rho_new[refined], err[refined] = rho_j[refined], err_j[refined]
    # Polygons seen but not lit directly: rho = B / H
    for k in np.flatnonzero(sc.seen_poly & ~done):
        sk = np.flatnonzero(sc.seen & (polygon == k) & (H.min(axis=1) > 0))
        if sk.size:
            zero = np.zeros(sk.size)
            rho_k = eq2_reflectance(
                B[sk], zero[:, None], zero, H[sk], opts.max_reflectance, counter
            )
            rho_new[k], err[k] = robust_mean(rho_k)
    recovered = sc.seen_poly & (rho_new.max(axis=1) > 0)
    prior = _unseen_prior(opts, sc.rho_known, rho_new[recovered], sc.area[recovered])
    rho_new[~recovered] = prior
    # Intensity samples by EQ1 with the current reflectances; the goniometric from them
    I_s = eq1_intensity(B[samples], rho_new[polygon[samples]], H[samples], geo.G[samples])
    H_err = _h_error(sc, H, B_fill, F_row_stderr, opts)
    I_err = np.sqrt((sc.B_err[samples] / rho_new[polygon[samples]]) ** 2 + H_err[samples] ** 2)
    I_err /= geo.G[samples, None]
    gonio, luminaire_from_world, extrapolation = fit_goniometric(
        geo.direction[samples], I_s, opts.extrapolation_taper_deg, I_err=I_err,
        prior=opts.extrapolation, error_growth_deg=opts.extrapolation_error_growth_deg,
        frames=frames,
    )  # fmt: skip
    return _Pass(
        H, rho_p, rho_new, err, done, order, samples, prior, I_s, gonio, luminaire_from_world,
        counter, rough, H_err, I_err, extrapolation,
    )  # fmt: skip


def _h_error(sc: InversionInputs, H, B_fill, F_row_stderr, opts: InverseOptions) -> np.ndarray:
    """Error (P, 3) of H: the pixel noise, F's row error and the fill's assumed error."""
    Ff, seen = sc.F, sc.seen
    row_err = np.zeros(len(sc.polygon)) if F_row_stderr is None else np.asarray(F_row_stderr, float)
    return np.sqrt(
        (Ff**2) @ (sc.B_err**2)
        + (opts.fill_uncertainty * (Ff[:, ~seen] @ B_fill[~seen])) ** 2
        + (row_err[:, None] * H) ** 2
    )


def _errors(sc: InversionInputs, p: _Pass):
    """Errors of H (pixel noise, F's row error, the fill) and of the samples, and every
    polygon's median direct share ``I G / (I G + H)``: (H_err (P, 3), I_err (S, 3), share (K,))."""
    H, samples, geo, polygon = p.H, p.samples, sc.geo, sc.polygon
    H_err, I_err = p.H_err, p.I_err
    direct = p.I_s * geo.G[samples, None]
    frac = (direct / np.maximum(direct + H[samples], 1e-30)).mean(axis=1)
    share = np.zeros(len(sc.names))
    for k in np.unique(polygon[samples]):
        share[k] = float(np.median(frac[polygon[samples] == k]))
    return H_err, I_err, share


def _statuses(sc: InversionInputs, p: _Pass, share: np.ndarray, opts: InverseOptions):
    """Status and flags of every polygon: (status, {name: reason}, rho_stderr (K, 3))."""
    names, err = sc.names, p.err
    status, uncertain = [], {}
    for k in range(len(names)):
        if k == sc.known:
            status.append("known")
        elif p.done[k]:
            status.append("direct")
        elif sc.seen_poly[k]:
            status.append("indirect")
            uncertain[names[k]] = "not lit directly: reflectance from indirect light alone"
        else:
            status.append("unseen")
            uncertain[names[k]] = (
                f"seen in no view: reflectance assumed {np.round(p.prior, 3).tolist()} "
                f"(unseen_reflectance={opts.unseen_reflectance!r}) for the indirect light"
            )
            err[k] = np.inf
        if status[-1] in ("known", "direct") and share[k] < opts.min_direct_share:
            uncertain[names[k]] = (
                f"barely lit directly (direct share {share[k]:.3f} of its irradiance): "
                "its intensities and reflectance are uncertain"
            )
    err[sc.known] = 0.0
    return tuple(status), uncertain, err


def _inputs(
    patches: Patches,
    measured: tuple,
    geo: LightGeometry,
    known_polygon: int,
    known_rho,
    free: np.ndarray | None,
    opts: InverseOptions,
) -> InversionInputs:
    """The checked inputs of :func:`reconstruct`; ``measured`` is (B, B_stderr, seen, F)."""
    B, B_stderr, seen, F = measured
    B, B_err, seen, rho_known = _check_inputs(patches, B, B_stderr, seen, F, known_rho)
    lit = seen & (geo.lit_fraction >= opts.min_lit_fraction) & (geo.G > MIN_G)
    full = lit & (geo.lit_fraction >= opts.full_lit_fraction)
    _check_anchor(patches, seen, lit, known_polygon, opts)
    names, P = patches.polygon_names, len(patches)
    polygon = np.asarray(patches.polygon)
    return InversionInputs(
        polygon=polygon,
        names=names,
        area=np.bincount(polygon, weights=patches.areas, minlength=len(names)),
        seen_poly=np.bincount(polygon[seen], minlength=len(names)) > 0,
        B=B,
        B_err=B_err,
        seen=seen,
        F=np.asarray(F, dtype=np.float64),
        free=np.ones(P) if free is None else np.clip(np.asarray(free, np.float64), FREE_FLOOR, 1.0),
        geo=geo,
        lit=lit,
        full=full,
        known=known_polygon,
        rho_known=rho_known,
    )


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
    sc = _inputs(patches, (B, B_stderr, seen, F), geo, known_polygon, known_rho, free, opts)
    names, polygon, seen, B = sc.names, sc.polygon, sc.seen, sc.B
    B_fill = _first_fill(sc, B_unseen)
    rho = np.zeros((len(names), 3))
    rho_change, it, rough, frames = np.inf, 0, 0.0, None
    for it in range(1, opts.outer_iterations + 1):
        p = _outer_pass(sc, B_fill, opts, F_row_stderr, frames)
        if p.extrapolation.symmetry is not None:
            frames = p.extrapolation.symmetry.frames
        rough = rough if p.rough is None else p.rough
        change = np.abs(p.rho - rho) / np.maximum(p.rho, 1e-6)
        rho_change, rho = float(np.max(change)), p.rho
        logger.info(
            "outer pass %d: max relative reflectance change %.2e (polygon %r)",
            it,
            rho_change,
            names[int(np.argmax(np.max(change, 1)))],
        )
        if it == opts.outer_iterations or seen.all():
            break
        # Forward-fill the unseen patches with the current light and reflectances
        E = p.goniometric.intensity_world(geo.direction, p.luminaire_from_world)
        B_fill = _forward_fill(sc.F, B, seen, polygon, rho, E * geo.G[:, None])
    H_err, I_err, share = _errors(sc, p)
    status, uncertain, err = _statuses(sc, p, share, opts)
    return Reconstruction(
        rho=rho, rho_stderr=err, status=status, uncertain=uncertain,
        sample_patch=p.samples, sample_direction=geo.direction[p.samples],
        sample_intensity=p.I_s, sample_stderr=I_err,
        goniometric=p.goniometric, luminaire_from_world=p.luminaire_from_world,
        B_filled=B_fill, H=p.H, H_stderr=H_err,
        order=tuple(names[k] for k in p.order), propagation_rho=p.rho_p, direct_share=share,
        clamped=dict(p.counter), roughness=rough, iterations=it, rho_change=rho_change,
        unseen_rho=p.prior, extrapolation=p.extrapolation,
    )  # fmt: skip
