"""Local search, the posterior, and the bootstrap of the light refinement.

On the objective of :mod:`relight.light.objective` (``χ²/s0² + zᵀz``, ``x = x0 + A z`` the
prior's whitened frame): Nelder-Mead; then the shadows' Fisher information at its minimum
(the Gauss-Newton Hessian of χ², the Jacobian of the pixels' residuals with the nuisance
coefficients profiled out), which gives the covariance ``(F/s0² + C0⁻¹)⁻¹``: the Cramér-Rao
bound of the photographs with the prior. ``F`` is zero along a direction in which no shadow
moves, exactly, where a quadratic fitted to χ² samples read the objective's kinks and noise
as curvature (the example room, over 8 annotation-noise draws: -5 to 23 × the prior's
information along its open direction from such a fit, 0.01-0.07 from ``F``). Along
directions where the data carry less than ``WEAK_RATIO`` × the prior's information, a line
search takes the position to the posterior's minimum, and the result reports them. A
bootstrap over the groups checks the covariance.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.light.objective import ShadowObjective

if TYPE_CHECKING:
    from relight.light.refine import RefineOptions

logger = logging.getLogger("relight.light.refine")

NM_FATOL = 0.2
"""Nelder-Mead stops when its simplex spans less than this of the objective (σ² units)."""
WEAK_RATIO = 25.0
"""A direction is determined by the shadows when they carry at least this × the prior's
information along it (σ at most a fifth of the prior's); along weaker ones the answer leans
on the prior, and the result says so."""
LINE_TOL = 0.01
"""Line search along a weak direction: to this × its range (``search_sigma`` posterior σ)."""
BLOCKED = 1e300
"""The line search's value where the light would not be in the free space (the objective's
inf)."""
TRIM, TRIM_FACTOR = 0.95, 0.8771091946780277
"""Bootstrap: the fraction of replicates kept (by Mahalanobis distance), and the variance
factor of a 3D Gaussian so truncated (E[χ²₃ | χ²₃ < q₀.₉₅] / 3)."""


def nelder_mead(
    f: ShadowObjective, x: np.ndarray, scale: float, opt: RefineOptions, budget: int | None = None
) -> tuple[np.ndarray, float, bool]:
    """Nelder-Mead on ``f`` from x in the prior's whitened frame (initial simplex ``scale`` σ
    along its axes); the minimum, its value and whether it converged within the budget."""
    from scipy.optimize import minimize

    z0 = f.A_inv @ (x - f.x0)
    xatol = 0.05 * opt.diff_step_m / float(np.linalg.norm(f.A, axis=0).max())
    res = minimize(
        lambda z: f(f.x0 + f.A @ z), z0, method="Nelder-Mead",
        options=dict(initial_simplex=z0 + scale * np.vstack([np.zeros(3), np.eye(3)]),
                     xatol=xatol, fatol=NM_FATOL, maxfev=budget or opt.max_evaluations),
    )  # fmt: skip
    return f.x0 + f.A @ res.x, float(res.fun), bool(res.success)


@dataclass
class Posterior:
    """The linearised posterior at a point: a Gaussian."""

    x: np.ndarray  # where it is taken, metres
    information: np.ndarray  # Σ F / s0² + C0⁻¹: data (Fisher) + prior, m⁻²
    ratio: np.ndarray  # (3,) data / prior information along ``axes``, ascending
    axes: np.ndarray  # (3, 3) columns: world unit vectors of those directions


def gaussian(F: np.ndarray, x: np.ndarray, s0_sq: float, A: np.ndarray) -> Posterior:
    """The posterior's information ``F/s0² + C0⁻¹`` from the data's Fisher information ``F``
    (3, 3) (:meth:`ShadowObjective.fisher`, summed over the groups). In the prior's whitened
    frame (x = x0 + A z) the data's information along its eigen-directions is a ratio to the
    prior's: 0 where no shadow moves."""
    A_inv = np.linalg.inv(A)
    information = F / s0_sq + A_inv.T @ A_inv
    lam, V = np.linalg.eigh(A.T @ F @ A / s0_sq)
    axes = A @ V
    axes /= np.linalg.norm(axes, axis=0)
    return Posterior(x, 0.5 * (information + information.T), lam, axes)


def newton_minimum(
    F: np.ndarray, b: np.ndarray, x: np.ndarray, s0_sq: float, A: np.ndarray, x0: np.ndarray
) -> np.ndarray:
    """One Gauss-Newton step from x on ``χ²/s0² + |A⁻¹(x - x0)|²``, from the data's Fisher
    information ``F`` (3, 3) and half-gradient ``b`` (3,) at x."""
    A_inv = np.linalg.inv(A)
    prior = A_inv.T @ A_inv
    return x - np.linalg.solve(F / s0_sq + prior, b / s0_sq + prior @ (x - x0))


def posterior_at(
    f: ShadowObjective, x: np.ndarray, opt: RefineOptions
) -> tuple[Posterior, np.ndarray, np.ndarray]:
    """The posterior at the search's minimum x. Along the directions the shadows determine x
    stays (the objective's minimum, which its small kinks, where a square's subdivision
    changes or a grazing face turns, keep a linearised step from improving); along the others
    (data information below ``WEAK_RATIO`` × the prior's) a line search on the objective moves
    it to where data and prior put it: to the prior's conditional mean where no shadow moves
    (the search's own stop there is arbitrary). Returns the posterior there and the per-group
    Fisher ``F`` (n, 3, 3) and half-gradients ``b`` (n, 3)."""
    from scipy.optimize import minimize_scalar

    F, b, _ = f.fisher(x, opt.diff_step_m)
    q = gaussian(F[f.active].sum(0), x, f.s0_sq, f.A)
    weak = np.flatnonzero(q.ratio < WEAK_RATIO)
    for k in weak:
        d = q.axes[:, k]
        reach = opt.search_sigma / float(np.sqrt(d @ q.information @ d))

        def along(t, d=d, x=x):
            value = f(x + t * d)
            return value if math.isfinite(value) else BLOCKED

        best = minimize_scalar(along, bounds=(-reach, reach), method="bounded",
                               options=dict(xatol=LINE_TOL * reach))  # fmt: skip
        if best.fun < along(0.0):
            x = x + best.x * d
    if len(weak):
        F, b, _ = f.fisher(x, opt.diff_step_m)
        q = gaussian(F[f.active].sum(0), x, f.s0_sq, f.A)
    logger.debug("posterior: x %s, ratios %s", np.round(x, 4).tolist(), np.round(q.ratio, 2))
    return q, F, b


def bootstrap(
    f: ShadowObjective,
    F: np.ndarray,
    b: np.ndarray,
    x: np.ndarray,
    n: int,
    rng: np.random.Generator,
) -> np.ndarray | None:
    """Covariance of the posterior minimum (one Gauss-Newton step) over resamples of the
    active groups (None if n < 10 or fewer than 3 groups), trimmed to the central ``TRIM`` by
    Mahalanobis distance."""
    F, b = F[f.active], b[f.active]
    m = len(F)
    if n < 10 or m < 3:
        return None
    mins = []
    for _ in range(n):
        w = np.bincount(rng.integers(0, m, m), minlength=m).astype(np.float64)
        mins.append(newton_minimum(np.einsum("g,gij->ij", w, F), w @ b, x, f.s0_sq, f.A, f.x0))
    mins = np.array(mins)
    dev = mins - np.median(mins, axis=0)
    r2 = np.einsum("ni,ij,nj->n", dev, np.linalg.pinv(np.cov(mins.T)), dev)
    c = np.cov(mins[r2 <= np.quantile(r2, TRIM)].T) / TRIM_FACTOR
    return 0.5 * (c + c.T)


def at_least_both(C1: np.ndarray, C2: np.ndarray | None) -> np.ndarray:
    """A covariance at least as large as C1 and C2 in every direction (C2 whitened by C1,
    its eigenvalues floored at 1, un-whitened); C1 if C2 is None."""
    if C2 is None:
        return C1
    lam1, V1 = np.linalg.eigh(C1)
    W = V1 * np.sqrt(np.maximum(lam1, 1e-300))
    W_inv = np.linalg.inv(W)
    lam, V = np.linalg.eigh(W_inv @ C2 @ W_inv.T)
    C = W @ (V * np.maximum(lam, 1.0)) @ V.T @ W.T
    return 0.5 * (C + C.T)
