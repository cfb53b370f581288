"""Shadow lines and shadow planes, and the distance of a light position from them.

Grosch, Müller, Kresse 2003, section 2.4: a shadow corner and the geometry vertex casting it
define a *shadow line* through the light; a shadow edge and the geometry edge casting it define
a *shadow plane* through the light. This module holds those primitives and turns them into
what the fit (:mod:`relight.light.shadow_fit`) minimises: every constraint becomes an
orthogonal projector ``P`` and a point ``p``, the distance of ``x`` being ``|P (x - p)|``:
``P = I - d dᵀ`` for a line of direction ``d``, ``P = n nᵀ`` for a plane of normal ``n``. A
plane is the plane through the occluding edge (the *hinge*, taken as exact) closest to the
shadow points.

Residuals and weights. Without any ``sigma_m``, ``r_i`` is the distance times
sqrt(``weight``): the paper's weighted sum of squared distances, noise level from the
residuals. With ``sigma_m`` (1-sigma noise of a shadow point, metres; missing ones get the
median), ``r_i`` is the shadow point's error implied by ``x`` in units of sigma, the
distance over the lever arm: a line pivots about its vertex, ``r = sqrt(weight) dist
|vertex - shadow| / (sigma |x - vertex|)``; a plane about its hinge, ``r = sqrt(weight) dist
sqrt(Σ rho_j²) / (sigma rho(x))`` (``rho``: distance from the hinge line). That is the
maximum-likelihood fit for isotropic shadow-point noise, and not linear in ``x``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

DEGENERATE_REL = 1e-7
"""Coincident / collinear primitive points: closer than this × the scene extent (>= 1 m)."""
LEVER_FLOOR = 1e-2
"""Lever arms (distance at the light / distance at the shadow) are floored at this."""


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
class Constraints:
    """All constraints as arrays (n = lines + planes, lines first), and their residuals."""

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

    def distances(self, x: np.ndarray) -> np.ndarray:
        """Unsigned distances of x (..., 3) to every constraint, metres, (..., n)."""
        return np.linalg.norm(
            np.einsum("nij,...nj->...ni", self.P, x[..., None, :] - self.p), axis=-1
        )

    def lever(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lever distance (..., n) metres, floored, and its Q (x - p) (..., n, 3)."""
        Qe = np.einsum("nij,...nj->...ni", self.Q, x[..., None, :] - self.p)
        return np.maximum(np.linalg.norm(Qe, axis=-1), LEVER_FLOOR * self.den), Qe

    def z(self, x: np.ndarray) -> np.ndarray:
        """|r_i| at x (..., 3): normalised distances (sigma units; metres without sigma_m)."""
        z = self.k * self.distances(x)
        return z / self.lever(x)[0] if self.with_lever else z

    def residuals(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residual vectors r (n, 3) at x (3,) and their Jacobians J (n, 3, 3).

        r_i = k_i P_i (x - p_i) / ell_i(x): the shadow point's error the light x implies (the
        distance at the light over the lever arm ell), in units of its sigma.
        """
        Pe = np.einsum("nij,nj->ni", self.P, x - self.p)
        if not self.with_lever:
            return self.k[:, None] * Pe, self.k[:, None, None] * self.P
        ell, Qe = self.lever(x)
        moving = np.linalg.norm(Qe, axis=-1) > LEVER_FLOOR * self.den
        grad = np.where(moving[:, None], Qe / ell[:, None], 0.0)
        f = self.k / ell
        J = f[:, None, None] * self.P - (f / ell)[:, None, None] * np.einsum("ni,nj->nij", Pe, grad)
        return f[:, None] * Pe, J

    def equations(self, used: np.ndarray) -> int:
        """Scalar equations of the used constraints: 2 per line, 1 per plane."""
        return int(np.sum(np.where(self.is_line, 2, 1)[used]))

    def determines(self, used: np.ndarray, min_condition: float) -> bool:
        """Whether the used constraints are enough and well conditioned."""
        rcond = float(eig_condition(self.P[used].sum(axis=0))[0])
        return self.equations(used) >= 3 and rcond >= min_condition


def eig_condition(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """λmin/λmax of symmetric PSD A (..., 3, 3) and the eigenvector of λmin (..., 3)."""
    lam, vec = np.linalg.eigh(A)
    return np.clip(lam[..., 0], 0.0, None) / np.maximum(lam[..., -1], 1e-300), vec[..., :, 0]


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


def _validated(lines: list[ShadowLine], planes: list[ShadowPlane]) -> tuple[list, list]:
    """The lines' (shadow point, vertex) and the planes' (edge, shadow points) as checked
    float64 arrays, or :class:`LightFitError` naming the first malformed constraint."""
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
    return raw_l, raw_p


def _line_row(i: int, s: np.ndarray, v: np.ndarray, tol: float) -> tuple:
    """(P, p, normal, Q, den, side) of the shadow line from the shadow point s through the
    vertex v, towards the light."""
    length = float(np.linalg.norm(v - s))
    if length <= tol:
        raise LightFitError(
            f"shadow line {i}: shadow_point and vertex coincide (distance {length:.3g} m, "
            f"tolerance {tol:.3g} m); the line through them is undefined",
            constraint=("line", i),
        )
    d = (v - s) / length
    eye = np.eye(3)
    return eye - np.outer(d, d), v, np.zeros(3), eye, length, d


def _plane_row(i: int, e: np.ndarray, s: np.ndarray, tol: float) -> tuple:
    """(P, p, normal, Q, den, side) of the plane through the hinge e closest to the shadow
    points s."""
    length = float(np.linalg.norm(e[1] - e[0]))
    if length <= tol:
        raise LightFitError(
            f"shadow plane {i}: the edge's endpoints coincide (distance {length:.3g} m); "
            "the plane is undefined",
            constraint=("plane", i),
        )
    axis = (e[1] - e[0]) / length
    Q = np.eye(3) - np.outer(axis, axis)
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
    return np.outer(n, n), e[0], n, Q, float(np.sqrt(np.sum(rho**2))), m


def build_constraints(lines: list[ShadowLine], planes: list[ShadowPlane]) -> Constraints:
    """Validate the primitives and turn them into projectors (lines first)."""
    raw_l, raw_p = _validated(lines, planes)
    pts = [q for pair in raw_l for q in pair] + [q for e, s in raw_p for q in (*e, *s)]
    extent = max(1.0, float(np.ptp(np.asarray(pts), axis=0).max())) if pts else 1.0
    tol = DEGENERATE_REL * extent
    rows = [_line_row(i, s, v, tol) for i, (s, v) in enumerate(raw_l)]
    rows += [_plane_row(i, e, s, tol) for i, (e, s) in enumerate(raw_p)]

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
    return Constraints(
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


def prior_information(prior: PositionPrior | None) -> tuple | None:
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
