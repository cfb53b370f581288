"""The light source's position from shadow lines and shadow planes.

Grosch, Müller, Kresse 2003, section 2.4: a shadow corner and the geometry vertex casting it
define a *shadow line* through the light; a shadow edge and the geometry edge casting it define
a *shadow plane* through the light; the light is the best-fit intersection, the point of least
sum of squared distances to all of them. This module is that fit, pure numerics on 3D
primitives (the stage wrapper turns annotated pixels into 3D points by ray casting).

1. Every constraint becomes an orthogonal projector ``P`` and a point ``p``, the distance of
   ``x`` being ``|P (x - p)|``: ``P = I - d dᵀ`` for a line of direction ``d``, ``P = n nᵀ``
   for a plane of normal ``n``. A plane is the plane through the occluding edge (the *hinge*,
   taken as exact) closest to the shadow points.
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

Residuals and weights. Without any ``sigma_m``, ``r_i`` is the distance times
sqrt(``weight``): the paper's weighted sum of squared distances, noise level from the
residuals. With ``sigma_m`` (1-sigma noise of a shadow point, metres; missing ones get the
median), ``r_i`` is the shadow point's error implied by ``x`` in units of sigma, the
distance over the lever arm: a line pivots about its vertex, ``r = sqrt(weight) dist
|vertex - shadow| / (sigma |x - vertex|)``; a plane about its hinge, ``r = sqrt(weight) dist
sqrt(Σ rho_j²) / (sigma rho(x))`` (``rho``: distance from the hinge line). That is the
maximum-likelihood fit for isotropic shadow-point noise, and not linear in ``x``.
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
``prior``          a Gaussian :class:`PositionPrior`, weighed against the data's scatter; with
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

logger = logging.getLogger(__name__)

DEFAULT_MIN_CONDITION = 1e-4
"""Default smallest λmin/λmax of Σ P_i: lines spread by less than ~0.6° are an error."""
DEGENERATE_REL = 1e-7
"""Coincident / collinear primitive points: closer than this × the scene extent (>= 1 m)."""
LEVER_FLOOR = 1e-2
"""Lever arms (distance at the light / distance at the shadow) are floored at this."""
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
class ShadowLine:
    """The light lies on the line through ``shadow_point`` and ``vertex``.

    shadow_point : float (3,), world metres: the 3D point of the shadow corner
    vertex : float (3,), world metres: the occluding geometry vertex
    weight : relative weight, > 0
    sigma_m : optional 1-sigma position noise of ``shadow_point``, metres (pixel noise × depth)
    """

    shadow_point: np.ndarray
    vertex: np.ndarray
    weight: float = 1.0
    sigma_m: float | None = None


@dataclass(frozen=True, eq=False)
class ShadowPlane:
    """The light lies in the plane through the occluding ``edge`` and the shadow edge.

    edge : float (2, 3), world metres: the occluding edge's endpoints (the hinge)
    shadow_points : float (k, 3), k >= 1 (usually 2), world metres: points of the shadow edge
    weight : relative weight, > 0
    sigma_m : optional 1-sigma position noise of each shadow point, metres
    """

    edge: np.ndarray
    shadow_points: np.ndarray
    weight: float = 1.0
    sigma_m: float | None = None


@dataclass(frozen=True, eq=False)
class PositionPrior:
    """A Gaussian prior on the light position: ``mean`` (3,) metres, ``covariance`` (3, 3) m²."""

    mean: np.ndarray
    covariance: np.ndarray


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


class LightFitError(ValueError):
    """The light position can't be fitted from these constraints (the message says why).

    direction : float (3,) or None: the world unit vector the fit leaves undetermined
    condition_number : float or None: λmax/λmin of Σ P_i (inf when singular)
    lines, planes : how many constraints of each kind were given
    constraint : ``("line" | "plane", index)`` of a degenerate or malformed constraint, or None
    """

    def __init__(
        self,
        message: str,
        *,
        direction: np.ndarray | None = None,
        condition_number: float | None = None,
        lines: int = 0,
        planes: int = 0,
        constraint: tuple[str, int] | None = None,
    ) -> None:
        super().__init__(message)
        self.direction, self.condition_number = direction, condition_number
        self.lines, self.planes, self.constraint = lines, planes, constraint


@dataclass(frozen=True)
class _Constraints:
    """All constraints as arrays (n = lines + planes, lines first)."""

    P: np.ndarray  # (n, 3, 3) projector: the distance of x is |P (x - p)|
    p: np.ndarray  # (n, 3) the vertex (lines) or a hinge point (planes), metres
    normal: np.ndarray  # (n, 3) plane unit normal (zeros for lines): sign of plane residuals
    is_line: np.ndarray  # (n,) bool
    Q: np.ndarray  # (n, 3, 3): the lever distance of x is |Q (x - p)|
    den: np.ndarray  # (n,): |vertex - shadow| (lines), sqrt(Σ rho_j²) (planes), metres
    k: np.ndarray  # (n,): r = k P (x - p) / lever; sqrt(weight) den / sigma, or sqrt(weight)
    side: np.ndarray  # (n, 3): a physical light has (x - p)·side > 0
    with_lever: bool  # sigma_m given: normalised residuals with lever arms
    sigma_ref: float  # median sigma_m, metres (1 without)
    n_lines: int
    n_planes: int

    def label(self, i: int) -> str:
        return f"shadow line {i}" if self.is_line[i] else f"shadow plane {i - self.n_lines}"


def _as_points(value: object, shape: tuple[int, ...], what: str, where: tuple) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (-1: any length), finite, or an error."""
    arr = np.asarray(value, dtype=np.float64)
    ok = arr.ndim == len(shape) and all(w in (-1, a) for w, a in zip(shape, arr.shape, strict=True))
    if not ok:
        want = str(tuple("k" if w < 0 else w for w in shape)).replace("'", "")
        raise LightFitError(
            f"shadow {where[0]} {where[1]}: {what} has shape {arr.shape}, expected {want}",
            constraint=where,
        )
    if not np.all(np.isfinite(arr)):
        raise LightFitError(
            f"shadow {where[0]} {where[1]}: {what} is not finite: {arr.tolist()}", constraint=where
        )
    return arr


def _check_weight_sigma(c: ShadowLine | ShadowPlane, where: tuple[str, int]) -> None:
    if not (math.isfinite(c.weight) and c.weight > 0):
        raise LightFitError(
            f"shadow {where[0]} {where[1]}: weight must be finite and > 0, got {c.weight}",
            constraint=where,
        )
    if c.sigma_m is not None and not (math.isfinite(c.sigma_m) and c.sigma_m > 0):
        raise LightFitError(
            f"shadow {where[0]} {where[1]}: sigma_m must be finite and > 0 m, got {c.sigma_m}",
            constraint=where,
        )


def _build(lines: list[ShadowLine], planes: list[ShadowPlane]) -> _Constraints:
    """Validate the primitives and turn them into projectors (step 1)."""
    raw_l = [
        (_as_points(c.shadow_point, (3,), "shadow_point", ("line", i)),
         _as_points(c.vertex, (3,), "vertex", ("line", i)))
        for i, c in enumerate(lines)
    ]  # fmt: skip
    raw_p = [
        (_as_points(c.edge, (2, 3), "edge", ("plane", i)),
         _as_points(c.shadow_points, (-1, 3), "shadow_points", ("plane", i)))
        for i, c in enumerate(planes)
    ]  # fmt: skip
    for i, c in enumerate(lines):
        _check_weight_sigma(c, ("line", i))
    for i, c in enumerate(planes):
        _check_weight_sigma(c, ("plane", i))
        if len(raw_p[i][1]) < 1:
            raise LightFitError(f"shadow plane {i}: no shadow_points", constraint=("plane", i))
    pts = [q for pair in raw_l for q in pair] + [q for e, s in raw_p for q in (*e, *s)]
    extent = max(1.0, float(np.ptp(np.asarray(pts), axis=0).max())) if pts else 1.0
    tol = DEGENERATE_REL * extent

    rows = []  # (P, p, normal, Q, den, side)
    eye = np.eye(3)
    for i, (s, v) in enumerate(raw_l):
        # Shadow line: from the shadow point through the vertex, towards the light
        length = float(np.linalg.norm(v - s))
        if length <= tol:
            raise LightFitError(
                f"shadow line {i}: shadow_point and vertex coincide (distance {length:.3g} m, "
                f"tolerance {tol:.3g} m); the line through them is undefined",
                constraint=("line", i),
            )
        d = (v - s) / length
        rows.append((eye - np.outer(d, d), v, np.zeros(3), eye, length, d))
    for i, (e, s) in enumerate(raw_p):
        # Shadow plane: the plane through the hinge closest to the shadow points
        length = float(np.linalg.norm(e[1] - e[0]))
        if length <= tol:
            raise LightFitError(
                f"shadow plane {i}: the edge's endpoints coincide (distance {length:.3g} m); "
                "the plane is undefined",
                constraint=("plane", i),
            )
        axis = (e[1] - e[0]) / length
        Q = eye - np.outer(axis, axis)
        q = (s - e[0]) @ Q  # the shadow points seen along the hinge, (k, 3)
        rho = np.linalg.norm(q, axis=1)
        if float(rho.max()) <= tol:
            raise LightFitError(
                f"shadow plane {i}: the edge and the shadow points are collinear (largest "
                f"distance from the edge line {rho.max():.3g} m); the plane is undefined",
                constraint=("plane", i),
            )
        # Across the hinge, the best line through the origin fits the q_j
        m = np.linalg.svd(q, full_matrices=False)[2][0]
        m = m - axis * float(m @ axis)
        m *= -np.sign(float(np.sum(q @ m))) / np.linalg.norm(m)  # away from the shadow
        n = np.cross(axis, m)
        rows.append((np.outer(n, n), e[0], n, Q, float(np.sqrt(np.sum(rho**2))), m))

    every = (*lines, *planes)
    given = [c.sigma_m for c in every if c.sigma_m is not None]
    fill = float(np.median(given)) if given else 1.0
    if given and len(given) < len(every):
        logger.warning(
            "%d constraint(s) without sigma_m get the others' median, %.3g m",
            len(every) - len(given),
            fill,
        )
    n = len(rows)
    P, p, normal, Q, den, side = (
        np.asarray([r[k] for r in rows], dtype=np.float64).reshape(n, *shape)
        for k, shape in enumerate([(3, 3), (3,), (3,), (3, 3), (), (3,)])
    )
    sqrt_w = np.sqrt(np.asarray([c.weight for c in every], dtype=np.float64))
    sigma = np.asarray([fill if c.sigma_m is None else c.sigma_m for c in every], np.float64)
    return _Constraints(
        P=P,
        p=p,
        normal=normal,
        is_line=np.arange(n) < len(lines),
        Q=Q,
        den=den,
        k=sqrt_w * den / sigma if given else sqrt_w,
        side=side,
        with_lever=bool(given),
        sigma_ref=fill,
        n_lines=len(lines),
        n_planes=len(planes),
    )


def _distances(cons: _Constraints, x: np.ndarray) -> np.ndarray:
    """Unsigned distances of x (..., 3) to every constraint, metres, (..., n)."""
    return np.linalg.norm(np.einsum("nij,...nj->...ni", cons.P, x[..., None, :] - cons.p), axis=-1)


def _lever(cons: _Constraints, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lever distance (..., n) metres, floored, and its Q (x - p) (..., n, 3)."""
    Qe = np.einsum("nij,...nj->...ni", cons.Q, x[..., None, :] - cons.p)
    return np.maximum(np.linalg.norm(Qe, axis=-1), LEVER_FLOOR * cons.den), Qe


def _z(cons: _Constraints, x: np.ndarray) -> np.ndarray:
    """|r_i| at x (..., 3): normalised distances (sigma units; metres without sigma_m)."""
    z = cons.k * _distances(cons, x)
    return z / _lever(cons, x)[0] if cons.with_lever else z


def _residuals(cons: _Constraints, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residual vectors r (n, 3) at x (3,) and their Jacobians J (n, 3, 3).

    r_i = k_i P_i (x - p_i) / ell_i(x): the shadow point's error the light x implies (the
    distance at the light over the lever arm ell), in units of its sigma.
    """
    Pe = np.einsum("nij,nj->ni", cons.P, x - cons.p)
    if not cons.with_lever:
        return cons.k[:, None] * Pe, cons.k[:, None, None] * cons.P
    ell, Qe = _lever(cons, x)
    moving = np.linalg.norm(Qe, axis=-1) > LEVER_FLOOR * cons.den
    grad = np.where(moving[:, None], Qe / ell[:, None], 0.0)
    f = cons.k / ell
    J = f[:, None, None] * cons.P - (f / ell)[:, None, None] * np.einsum("ni,nj->nij", Pe, grad)
    return f[:, None] * Pe, J


def _equations(cons: _Constraints, used: np.ndarray) -> int:
    """Scalar equations of the used constraints: 2 per line, 1 per plane."""
    return int(np.sum(np.where(cons.is_line, 2, 1)[used]))


def _eig_condition(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """λmin/λmax of symmetric PSD A (..., 3, 3) and the eigenvector of λmin (..., 3)."""
    lam, vec = np.linalg.eigh(A)
    return np.clip(lam[..., 0], 0.0, None) / np.maximum(lam[..., -1], 1e-300), vec[..., :, 0]


def _determines(cons: _Constraints, used: np.ndarray, min_condition: float) -> bool:
    """Whether the used constraints are enough and well conditioned."""
    rcond = float(_eig_condition(cons.P[used].sum(axis=0))[0])
    return _equations(cons, used) >= 3 and rcond >= min_condition


def _robust_scale(z: np.ndarray, cons: _Constraints) -> float:
    """Robust scale of normalised distances z (n,): median of z / (median at unit noise),
    corrected for the 3 fitted unknowns."""
    unit = np.where(cons.is_line, MEDIAN_OF_UNIT[2], MEDIAN_OF_UNIT[1])
    m = _equations(cons, np.ones(len(z), dtype=bool))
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
        return float(np.sum(_rho(_z(cons, x)[used] / s, loss)[0])) * s**2 / v + 0.5 * d @ info @ d

    f0 = objective(x)
    for _ in range(MAX_GN_ITERATIONS):
        r, J = _residuals(cons, x)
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


def _agree(cons: _Constraints, x: np.ndarray, s: float, used: np.ndarray | None) -> np.ndarray:
    """Constraints within the 99.7 % quantile of their predicted residual (n,) bool: noise s
    plus, given the fitting set ``used``, the fit's own uncertainty projected on them."""
    r, J = _residuals(cons, x)
    var = np.full(len(r), s**2)
    if used is not None:
        H = np.einsum("n,nki,nkj->ij", used.astype(float), J, J)
        if float(_eig_condition(H)[0]) > 1e-12:
            JC = J @ (s**2 * np.linalg.inv(H))
            var = var + np.einsum("nki,nki->n", JC, J) / np.where(cons.is_line, 2, 1)
    thr = np.where(cons.is_line, OUTLIER_CHI2[2], OUTLIER_CHI2[1])
    return np.sum(r**2, axis=-1) <= thr * var


def _minimal_subsets(cons: _Constraints, rng: np.random.Generator | None) -> np.ndarray:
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
    good = _eig_condition(A)[0] >= min_condition
    if not np.any(good):
        return None
    x = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    unit = np.where(cons.is_line, MEDIAN_OF_UNIT[2], MEDIAN_OF_UNIT[1])
    crit = np.median(_z(cons, x) / unit, axis=1)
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


def _prior_information(prior: PositionPrior | None) -> tuple | None:
    """(information (3, 3) 1/m², mean (3,) m) of the prior, validated, or None."""
    if prior is None:
        return None
    mean = np.asarray(prior.mean, dtype=np.float64).reshape(3)
    cov = np.asarray(prior.covariance, dtype=np.float64).reshape(3, 3)
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise LightFitError("prior mean and covariance must be finite")
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError as exc:
        raise LightFitError(f"prior covariance is not positive definite: {cov.tolist()}") from exc
    return np.linalg.inv(cov), mean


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
    lines, planes = list(lines), list(planes)
    prior_info = _prior_information(prior)
    cons = _build(lines, planes)
    n_l, n_p, n = cons.n_lines, cons.n_planes, len(cons.k)
    warnings: list[str] = []

    # Check the number of constraints and the conditioning of Σ P_i
    rcond, weak = _eig_condition(cons.P.sum(axis=0))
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

    with_lever = cons.with_lever
    floor = 1.0 if with_lever else (scale_m or NO_SIGMA_FLOOR_M)  # the noise, in units of r

    def scale_at(x: np.ndarray) -> float:
        if scale_m is not None:
            return scale_m / cons.sigma_ref
        return max(_robust_scale(_z(cons, x), cons), floor)

    # Start from the linear least-squares point (lever arms 1; weights k²)
    A = np.einsum("n,nij->ij", cons.k**2, cons.P)
    x = np.linalg.lstsq(A, np.einsum("n,nij,nj->i", cons.k**2, cons.P, cons.p), rcond=None)[0]
    prior_term = None
    if prior_info is not None:  # weigh the prior against the data's own scatter
        prior_term = (*prior_info, scale_at(x) ** 2)
        x = np.linalg.solve(
            A / prior_term[2] + prior_info[0], A @ x / prior_term[2] + prior_info[0] @ prior_info[1]
        )
    robust = loss != "linear" and n >= 3 and problem is None
    start = _least_median_start(cons, min_condition, rng) if robust else None
    x = x if start is None else start

    # Drop what the start disagrees with; then rounds of Gauss-Newton and rejection
    used = np.ones(n, dtype=bool)
    if robust:
        agree = _agree(cons, x, scale_at(x), None)
        used = agree if _determines(cons, agree, min_condition) else used
    converged = True
    for _ in range(MAX_ROUNDS):
        x, converged = _gauss_newton(cons, x, used, scale_at(x), loss, prior_term)
        s = scale_at(x)
        inlier = _agree(cons, x, s, used)
        if not robust or np.array_equal(inlier, used):
            break
        if prior_term is None and not _determines(cons, inlier, min_condition):
            warnings.append("rejecting the outliers would leave the light undetermined: all used")
            used = np.ones(n, dtype=bool)
            x, converged = _gauss_newton(cons, x, used, s, loss, prior_term)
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

    # Covariance: variance factor × inverse information of the constraints used (+ prior)
    r, J = _residuals(cons, x)
    dof = _equations(cons, used) - 3
    if dof > 0:
        s0_sq = max(float(np.sum(r[used] ** 2)) / dof, floor**2)
    else:
        s0_sq = floor**2
        if not with_lever:
            warnings.append(f"no redundancy and no sigma_m: covariance of the floor {floor:.3g} m")
    H = np.einsum("n,nki,nkj->ij", used.astype(float), J, J) / s0_sq
    H = H if prior_info is None else H + prior_info[0]
    rcond_h, weak_h = _eig_condition(H)
    if float(rcond_h) < 1e-14:
        raise LightFitError(
            f"the fit ended where its constraints no longer determine the light (at "
            f"{np.round(x, 4).tolist()} m, undetermined along {np.round(weak_h, 4).tolist()}); "
            f"{n_l} shadow line(s), {n_p} shadow plane(s): check the correspondences",
            direction=weak_h,
            condition_number=condition_number,
            lines=n_l,
            planes=n_p,
        )
    covariance = np.linalg.inv(H)
    covariance = 0.5 * (covariance + covariance.T)

    # Signed plane residuals; say where the light is on the wrong side of its occluder
    dist = _distances(cons, x)
    residuals = np.where(cons.is_line, dist, np.einsum("ni,ni->n", cons.normal, x - cons.p))
    side = np.einsum("ni,ni->n", cons.side, x - cons.p)
    for i in np.flatnonzero(used & (side <= 0)):
        where = "before its vertex" if cons.is_line[i] else "on its shadow's side of the edge"
        warnings.append(f"{cons.label(i)}: the fitted light lies {where} (not physical)")
    for w in warnings:  # the result carries them; a caller choosing among fits reports its own
        logger.info("%s", w)

    return LightFit(
        position=x,
        covariance=covariance,
        rms_distance_m=float(np.sqrt(np.mean(dist[used] ** 2))),
        condition_number=condition_number,
        residuals_m=residuals,
        inlier=inlier,
        lines=n_l,
        planes=n_p,
        loss=loss,
        scale_m=float(s * cons.sigma_ref),
        warnings=tuple(warnings),
    )
