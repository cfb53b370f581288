"""The light source's position from shadow lines and shadow planes.

Grosch, Müller, Kresse 2003, section 2.4: a shadow corner and the geometry vertex casting it
define a *shadow line* through the light; a shadow edge and the geometry edge casting it define
a *shadow plane* through the light; the light is the best-fit intersection, the point of least
sum of squared distances to all of them. This module is that fit, pure numerics on 3D
primitives (:mod:`relight.light.shadow_annotations` turns annotated pixels into them by ray
casting).

1. Every constraint becomes an orthogonal projector ``P`` and a point ``p``, the distance of
   ``x`` being ``|P (x - p)|`` (:mod:`relight.light.shadow_constraints`, which also says how
   the residuals are weighed).
2. At least two lines, one line and one plane, or three planes (2·lines + planes >= 3), and a
   well-conditioned ``Σ P_i``, or :class:`LightFitError` names the eigenvector of its smallest
   eigenvalue: the direction the constraints leave open (a far light is open along itself).
3. Start: the linear least-squares point ``(Σ W_i P_i)⁻¹ Σ W_i P_i p_i`` (the paper's fit);
   for a robust loss, the minimal subset (two lines, line + plane, three planes) of least
   median residual, physical candidates first.
4. Gauss-Newton with backtracking on ``Σ s² rho(|r_i| / s)``, ``rho`` Huber, Cauchy or the
   square, ``s`` the residuals' robust scale floored at the annotation noise; rounds of it and
   rejection of constraints beyond the 99.7 % chi-square quantile of their predicted residual
   (Huber alone yields to one wrong line that weighs like several right ones).

Covariance: ``s0² (Jᵀ J)⁻¹`` over the inliers (+ prior), ``s0²`` the reduced chi-square,
floored at 1 (a-priori sigmas) or at the noise floor (no sigmas).

=================  ==========================================================================
``loss``           ``"huber"`` (default), ``"cauchy"`` (redescending) or ``"linear"`` (no
                   robust loss, no rejection)
``scale_m``        fixed robust scale, metres (of shadow-point error with ``sigma_m``, else of
                   distance at the light); None: from the data, floored at the noise
``min_condition``  smallest accepted λmin/λmax of ``Σ P_i`` (reciprocal condition number)
``rng``            ``np.random.Generator`` to sample minimal subsets when there are too many
                   (None: a fixed seed, deterministic)
``prior``          a Gaussian ``PositionPrior``, weighed against the data's scatter; with
                   it, too few or ill-conditioned constraints are a warning, not an error
=================  ==========================================================================
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from relight.light.shadow_constraints import (
    LEVER_FLOOR,
    Constraints,
    LightFitError,
    PositionPrior,
    ShadowLine,
    ShadowPlane,
    build_constraints,
    eig_condition,
    prior_information,
)

logger = logging.getLogger(__name__)

DEFAULT_MIN_CONDITION = 1e-4
"""Default smallest λmin/λmax of Σ P_i: lines spread by less than ~0.6° are an error."""
NO_SIGMA_FLOOR_M = 1e-6
"""Noise floor (metres) of the robust scale and covariance when no ``sigma_m`` is given."""
HUBER_C, CAUCHY_C = 1.345, 2.385
"""Loss thresholds in units of the robust scale (95 % efficiency at the Gaussian)."""
OUTLIER_CHI2 = {1: 8.807468393511947, 2: 11.618650893109297}
"""99.7 % chi-square quantiles, 1 dof (plane) and 2 dof (line): squared outlier thresholds."""
MEDIAN_OF_UNIT = {1: 0.6744897501960817, 2: 1.1774100225154747}
"""Median of |N(0, 1)| (plane distance) and of Rayleigh(1) (line distance)."""
MAX_SUBSETS = 400
"""Minimal subsets tried for the least-median start; more are sampled with ``rng``."""
MAX_ROUNDS, MAX_GN_ITERATIONS = 20, 100
STEP_TOL = 1e-13
"""Gauss-Newton stops on a step below this × (1 + |x|) metres."""

Loss = Literal["huber", "cauchy", "linear"]


@dataclass(frozen=True, eq=False)
class LightFit:
    """A fitted light position and its errors.

    position : float (3,), world metres
    covariance : float (3, 3), m²: ``s0² (Jᵀ J)⁻¹`` over the inliers (+ prior)
    rms_distance_m : RMS distance of the position to the constraints used (the inliers)
    condition_number : λmax/λmin of the geometric normal matrix Σ P_i of all constraints
    residuals_m : float (n,), lines then planes: unsigned distance to each line, signed
        distance to each plane along its normal ``edge direction × (from the hinge away from
        the shadow)``, metres
    inlier : bool (n,), same order: False where the robust fit rejected the constraint
    lines, planes : how many constraints of each kind were given
    loss, scale_m : the loss, and its final robust scale in metres (see the module table)
    warnings : what a reader should know (non-physical geometry, no redundancy, prior used)
    """

    position: np.ndarray
    covariance: np.ndarray
    rms_distance_m: float
    condition_number: float
    residuals_m: np.ndarray
    inlier: np.ndarray
    lines: int
    planes: int
    loss: str = "huber"
    scale_m: float = 0.0
    warnings: tuple[str, ...] = field(default=())

    @property
    def std_m(self) -> np.ndarray:
        """1-sigma uncertainty of each coordinate, metres, (3,)."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def to_json(self) -> dict:
        """The ``fit`` block of ``light.json`` (plain JSON types)."""
        n_l, res, inl = self.lines, self.residuals_m, self.inlier
        return {
            "rms_distance_m": float(self.rms_distance_m),
            "condition_number": float(self.condition_number),
            "lines": int(self.lines),
            "planes": int(self.planes),
            "covariance_m2": [[float(c) for c in row] for row in self.covariance],
            "std_m": [float(s) for s in self.std_m],
            "residuals_m": {
                "lines": [float(r) for r in res[:n_l]],
                "planes": [float(r) for r in res[n_l:]],
            },
            "outliers": {
                "lines": [int(i) for i in np.flatnonzero(~inl[:n_l])],
                "planes": [int(i) for i in np.flatnonzero(~inl[n_l:])],
            },
            "loss": self.loss,
            "scale_m": float(self.scale_m),
            "warnings": list(self.warnings),
        }


def _robust_scale(z: np.ndarray, cons: Constraints) -> float:
    """Robust scale of normalised distances z (n,): median of z / (median at unit noise),
    corrected for the 3 fitted unknowns."""
    unit = np.where(cons.is_line, MEDIAN_OF_UNIT[2], MEDIAN_OF_UNIT[1])
    m = cons.equations(np.ones(len(z), dtype=bool))
    return float(np.median(z / unit)) * (math.sqrt(m / (m - 3)) if m > 3 else 1.0)


def _rho(z: np.ndarray, loss: Loss) -> tuple[np.ndarray, np.ndarray]:
    """The loss rho(z) and the IRLS weight psi(z)/z of distances z in units of the scale."""
    if loss == "huber":
        big = z > HUBER_C
        return np.where(big, HUBER_C * z - HUBER_C**2 / 2, z**2 / 2), np.where(
            big, HUBER_C / np.maximum(z, 1e-300), 1.0
        )
    if loss == "cauchy":
        return CAUCHY_C**2 / 2 * np.log1p((z / CAUCHY_C) ** 2), 1.0 / (1.0 + (z / CAUCHY_C) ** 2)
    return z**2 / 2, np.ones_like(z)


def _gauss_newton(cons, x, used, s, loss, prior) -> tuple[np.ndarray, bool]:
    """Minimise Σ_used s² rho(|r_i| / s) / v (+ the prior's ½ (x - μ)ᵀ Λ (x - μ)) by
    IRLS Gauss-Newton with backtracking; ``prior`` = (Λ, μ, data variance factor v) or None.
    Returns the point and whether its last step fell below the tolerance."""
    info, mean, v = prior if prior is not None else (np.zeros((3, 3)), np.zeros(3), 1.0)

    def objective(x: np.ndarray) -> float:
        d = x - mean
        return float(np.sum(_rho(cons.z(x)[used] / s, loss)[0])) * s**2 / v + 0.5 * d @ info @ d

    f0 = objective(x)
    for _ in range(MAX_GN_ITERATIONS):
        r, J = cons.residuals(x)
        w = _rho(np.linalg.norm(r, axis=-1) / s, loss)[1] * used / v
        H = np.einsum("n,nki,nkj->ij", w, J, J) + info
        g = np.einsum("n,nki,nk->i", w, J, r) + info @ (x - mean)
        step = -np.linalg.solve(H + (1e-12 * np.trace(H) + 1e-300) * np.eye(3), g)
        # Backtrack until the objective does not grow
        for _ in range(40):
            f1 = objective(x + step)
            if f1 <= f0 * (1 + 1e-12) + 1e-300:
                break
            step = step / 2
        x, f0 = x + step, f1
        if float(np.linalg.norm(step)) <= STEP_TOL * (1.0 + float(np.linalg.norm(x))):
            return x, True
    return x, False


def _agree(cons: Constraints, x: np.ndarray, s: float, used: np.ndarray | None) -> np.ndarray:
    """Constraints within the 99.7 % quantile of their predicted residual (n,) bool: noise s
    plus, given the fitting set ``used``, the fit's own uncertainty projected on them."""
    r, J = cons.residuals(x)
    var = np.full(len(r), s**2)
    if used is not None:
        H = np.einsum("n,nki,nkj->ij", used.astype(float), J, J)
        if float(eig_condition(H)[0]) > 1e-12:
            JC = J @ (s**2 * np.linalg.inv(H))
            var = var + np.einsum("nki,nki->n", JC, J) / np.where(cons.is_line, 2, 1)
    thr = np.where(cons.is_line, OUTLIER_CHI2[2], OUTLIER_CHI2[1])
    return np.sum(r**2, axis=-1) <= thr * var


def _minimal_subsets(cons: Constraints, rng: np.random.Generator | None) -> np.ndarray:
    """Index sets (S, 3) of minimal subsets (two lines, line + plane, three planes); -1 unused."""
    L = range(cons.n_lines)
    Pl = range(cons.n_lines, cons.n_lines + cons.n_planes)
    counts = np.array([math.comb(len(L), 2), len(L) * len(Pl), math.comb(len(Pl), 3)])
    if counts.sum() <= MAX_SUBSETS:
        sets = [(a, b, -1) for a, b in itertools.combinations(L, 2)]
        sets += [(a, b, -1) for a, b in itertools.product(L, Pl)]
        sets += list(itertools.combinations(Pl, 3))
        return np.asarray(sets, dtype=np.int64).reshape(-1, 3)
    # Too many: draw the kind of subset in proportion to how many there are, then its members
    rng = rng if rng is not None else np.random.default_rng(0)
    sets = []
    for kind in rng.choice(3, size=MAX_SUBSETS, p=counts / counts.sum()):
        if kind == 0:
            sets.append((*rng.choice(L, 2, replace=False), -1))
        elif kind == 1:
            sets.append((rng.choice(L), rng.choice(Pl), -1))
        else:
            sets.append(tuple(rng.choice(Pl, 3, replace=False)))
    return np.asarray(sets, dtype=np.int64)


def _least_median_start(cons, min_condition, rng) -> np.ndarray | None:
    """The minimal-subset solution of least median normalised distance, or None."""
    sets = _minimal_subsets(cons, rng)
    mask = np.zeros((len(sets), len(cons.k)))
    for col in range(3):
        ok = sets[:, col] >= 0
        mask[np.flatnonzero(ok), sets[ok, col]] = 1.0
    A = np.einsum("sn,nij->sij", mask, cons.P)
    b = np.einsum("sn,nij,nj->si", mask, cons.P, cons.p)
    good = eig_condition(A)[0] >= min_condition
    if not np.any(good):
        return None
    x = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    unit = np.where(cons.is_line, MEDIAN_OF_UNIT[2], MEDIAN_OF_UNIT[1])
    crit = np.median(cons.z(x) / unit, axis=1)
    # Prefer physical candidates: beyond the occluders of their own subset (constraints that
    # share a vertex also meet at that vertex)
    side = np.einsum("ni,sni->sn", cons.side, x[:, None, :] - cons.p) / cons.den
    physical = np.all((side > LEVER_FLOOR) | (mask[good] == 0), axis=1)
    if physical.any():
        crit = np.where(physical, crit, np.inf)
    return x[int(np.argmin(crit))]


def _check_options(loss: str, scale_m: float | None, min_condition: float) -> None:
    if loss not in ("huber", "cauchy", "linear"):
        raise LightFitError(f"loss must be 'huber', 'cauchy' or 'linear', got {loss!r}")
    if scale_m is not None and not (math.isfinite(scale_m) and scale_m > 0):
        raise LightFitError(f"scale_m must be finite and > 0 metres, got {scale_m}")
    if not 0 < min_condition < 1:
        raise LightFitError(f"min_condition (λmin/λmax) must be in (0, 1), got {min_condition}")


@dataclass(frozen=True)
class _Setting:
    """One fit's constraints, loss and noise: what every step of it shares.

    floor : the noise in units of r (1 with a-priori sigmas, else ``scale_m`` or the
        ``NO_SIGMA_FLOOR_M``), below which the robust scale and the covariance don't go
    """

    cons: Constraints
    loss: Loss
    scale_m: float | None
    floor: float
    min_condition: float

    def scale_at(self, x: np.ndarray) -> float:
        """The robust scale of the residuals at x (``scale_m`` when given), units of r."""
        if self.scale_m is not None:
            return self.scale_m / self.cons.sigma_ref
        return max(_robust_scale(self.cons.z(x), self.cons), self.floor)


def _check_determined(
    cons: Constraints, min_condition: float, prior_info: tuple | None, warnings: list[str]
) -> tuple[float, str | None]:
    """The condition number of Σ P_i and what leaves the light undetermined (None when it is
    determined): too few constraints or a bad conditioning is an error, or with a prior a
    warning."""
    n_l, n_p = cons.n_lines, cons.n_planes
    rcond, weak = eig_condition(cons.P.sum(axis=0))
    rcond = float(rcond)
    condition_number = 1.0 / rcond if rcond > 0 else math.inf
    problem = None
    if 2 * n_l + n_p < 3:
        problem = "too few constraints (need two lines, one line and one plane, or three planes)"
    elif rcond < min_condition:
        problem = "the constraints are nearly parallel (ill-conditioned)"
    if problem is not None:
        d = ", ".join(f"{c:+.4f}" for c in weak)
        message = (
            f"light position undetermined along the world direction ({d}): {problem}; the "
            f"condition number of Σ P_i is {condition_number:.3g} (limit "
            f"{1.0 / min_condition:.3g}) with {n_l} shadow line(s) and {n_p} shadow plane(s); "
            "add lines or planes that cross this direction"
        )
        if prior_info is None:
            raise LightFitError(
                message, direction=weak, condition_number=condition_number, lines=n_l, planes=n_p
            )
        warnings.append(f"{message} (the prior fills the gap)")
    return condition_number, problem


def _start(
    fit: _Setting, prior_info: tuple | None, robust: bool, rng: np.random.Generator | None
) -> tuple[np.ndarray, tuple | None]:
    """The starting point (the linear least-squares point, lever arms 1 and weights k², or
    the least-median minimal subset for a robust fit) and the prior term of the objective
    (information, mean, data variance factor), None without a prior."""
    cons = fit.cons
    A = np.einsum("n,nij->ij", cons.k**2, cons.P)
    x = np.linalg.lstsq(A, np.einsum("n,nij,nj->i", cons.k**2, cons.P, cons.p), rcond=None)[0]
    prior_term = None
    if prior_info is not None:  # weigh the prior against the data's own scatter
        prior_term = (*prior_info, fit.scale_at(x) ** 2)
        x = np.linalg.solve(
            A / prior_term[2] + prior_info[0], A @ x / prior_term[2] + prior_info[0] @ prior_info[1]
        )
    start = _least_median_start(cons, fit.min_condition, rng) if robust else None
    return (x if start is None else start), prior_term


def _iterate(
    fit: _Setting, x: np.ndarray, robust: bool, prior_term: tuple | None, warnings: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Drop what the start disagrees with; then rounds of Gauss-Newton and rejection. Returns
    the point, the constraints used, the inliers there and the final robust scale."""
    cons, n = fit.cons, len(fit.cons.k)
    used = np.ones(n, dtype=bool)
    if robust:
        agree = _agree(cons, x, fit.scale_at(x), None)
        used = agree if cons.determines(agree, fit.min_condition) else used
    converged = True
    for _ in range(MAX_ROUNDS):
        x, converged = _gauss_newton(cons, x, used, fit.scale_at(x), fit.loss, prior_term)
        s = fit.scale_at(x)
        inlier = _agree(cons, x, s, used)
        if not robust or np.array_equal(inlier, used):
            break
        if prior_term is None and not cons.determines(inlier, fit.min_condition):
            warnings.append("rejecting the outliers would leave the light undetermined: all used")
            used = np.ones(n, dtype=bool)
            x, converged = _gauss_newton(cons, x, used, s, fit.loss, prior_term)
            break
        used = inlier
    else:
        warnings.append(f"the inlier set did not settle in {MAX_ROUNDS} rounds")
    if not converged:
        warnings.append(
            f"Gauss-Newton did not converge in {MAX_GN_ITERATIONS} iterations: the position "
            "is the last iterate"
        )
    if not np.all(inlier):
        bad = ", ".join(cons.label(i) for i in np.flatnonzero(~inlier))
        logger.info("outliers beyond the 99.7 %% quantile: %s", bad)
    return x, used, inlier, s


def _covariance(
    fit: _Setting,
    x: np.ndarray,
    used: np.ndarray,
    prior_info: tuple | None,
    condition_number: float,
    warnings: list[str],
) -> np.ndarray:
    """Variance factor × inverse information of the constraints used (+ prior), m²."""
    cons, floor = fit.cons, fit.floor
    r, J = cons.residuals(x)
    dof = cons.equations(used) - 3
    if dof > 0:
        s0_sq = max(float(np.sum(r[used] ** 2)) / dof, floor**2)
    else:
        s0_sq = floor**2
        if not cons.with_lever:
            warnings.append(f"no redundancy and no sigma_m: covariance of the floor {floor:.3g} m")
    H = np.einsum("n,nki,nkj->ij", used.astype(float), J, J) / s0_sq
    H = H if prior_info is None else H + prior_info[0]
    rcond_h, weak_h = eig_condition(H)
    if float(rcond_h) < 1e-14:
        raise LightFitError(
            f"the fit ended where its constraints no longer determine the light (at "
            f"{np.round(x, 4).tolist()} m, undetermined along {np.round(weak_h, 4).tolist()}); "
            f"{cons.n_lines} shadow line(s), {cons.n_planes} shadow plane(s): check the "
            "correspondences",
            direction=weak_h,
            condition_number=condition_number,
            lines=cons.n_lines,
            planes=cons.n_planes,
        )
    covariance = np.linalg.inv(H)
    return 0.5 * (covariance + covariance.T)


def _signed_residuals(
    cons: Constraints, x: np.ndarray, used: np.ndarray, warnings: list[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (unsigned for lines, signed for planes) and distances at x, metres; warns
    where the light is on the wrong side of its occluder."""
    dist = cons.distances(x)
    residuals = np.where(cons.is_line, dist, np.einsum("ni,ni->n", cons.normal, x - cons.p))
    side = np.einsum("ni,ni->n", cons.side, x - cons.p)
    for i in np.flatnonzero(used & (side <= 0)):
        where = "before its vertex" if cons.is_line[i] else "on its shadow's side of the edge"
        warnings.append(f"{cons.label(i)}: the fitted light lies {where} (not physical)")
    return residuals, dist


def fit_light_position(
    lines: list[ShadowLine] | tuple[ShadowLine, ...],
    planes: list[ShadowPlane] | tuple[ShadowPlane, ...] = (),
    *,
    loss: Loss = "huber",
    scale_m: float | None = None,
    min_condition: float = DEFAULT_MIN_CONDITION,
    rng: np.random.Generator | None = None,
    prior: PositionPrior | None = None,
) -> LightFit:
    """Fit the light position to shadow lines and planes (see the module docstring).

    Raises
    ------
    LightFitError
        Too few constraints or an ill-conditioned configuration (``.direction`` is the
        undetermined world direction, ``.condition_number`` λmax/λmin of Σ P_i), or a
        degenerate / malformed constraint (``.constraint`` names it), or bad options.
    """
    _check_options(loss, scale_m, min_condition)
    prior_info = prior_information(prior)
    cons = build_constraints(list(lines), list(planes))
    warnings: list[str] = []
    condition_number, problem = _check_determined(cons, min_condition, prior_info, warnings)
    floor = 1.0 if cons.with_lever else (scale_m or NO_SIGMA_FLOOR_M)
    fit = _Setting(cons, loss, scale_m, floor, min_condition)
    robust = loss != "linear" and len(cons.k) >= 3 and problem is None
    x, prior_term = _start(fit, prior_info, robust, rng)
    x, used, inlier, s = _iterate(fit, x, robust, prior_term, warnings)
    covariance = _covariance(fit, x, used, prior_info, condition_number, warnings)
    residuals, dist = _signed_residuals(cons, x, used, warnings)
    for w in warnings:  # the result carries them; a caller choosing among fits reports its own
        logger.info("%s", w)
    return LightFit(
        position=x,
        covariance=covariance,
        rms_distance_m=float(np.sqrt(np.mean(dist[used] ** 2))),
        condition_number=condition_number,
        residuals_m=residuals,
        inlier=inlier,
        lines=cons.n_lines,
        planes=cons.n_planes,
        loss=loss,
        scale_m=float(s * cons.sigma_ref),
        warnings=tuple(warnings),
    )
