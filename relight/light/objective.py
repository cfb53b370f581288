"""χ² of a light position against the shadow pixels: the objective of the refinement.

Per group (:mod:`relight.light.pixels`) the observation model is ``L ≈ G (a0 + a1 u + a2 v) +
(b0 + b1 u + b2 v)``, ``G = A_lit cos⁺θ / r²`` (``A_lit`` from
:func:`relight.light.visibility.lit_fraction`, or binary visibility of the pixel centre for the
coarse search; r from a fixed point, see ``predicted``); the six
coefficients are fitted by least squares (variable projection) and ``χ²`` is the
noise-weighted residual sum of squares, the negative log-likelihood (up to a constant) of
Gaussian pixel noise with the nuisance coefficients profiled out.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from relight.core.cameras import ViewCamera
from relight.light.pixels import Grouping, ShadowPixels
from relight.light.visibility import RAY_EPS_M, cosine, lit_fraction, shading, visible
from relight.transport.raycast import RayCaster

PARAMS = 6
"""Coefficients of the per-group observation model (G·(1, u, v) and (1, u, v))."""
MIN_GROUP_PIXELS = 3 * PARAMS
"""Smallest group: three pixels per coefficient."""
MIN_SIDE_PIXELS = 3
"""An edge group has at least this many predicted-lit and predicted-shadowed pixels."""


@dataclass(frozen=True, eq=False)
class SearchSpace:
    """Where the objective looks for the light, and what casts its shadows.

    caster : the scene geometry (Embree); x0, A : the prior's mean (3,) metres and its
        square root (3, 3) (C0 = A Aᵀ); anchor : (3,) metres, candidate lights stay in its
        free space; cams : the views' cameras; vertices : (V, 3) the mesh's distinct
        vertices, where shadow corners come from
    """

    caster: RayCaster
    x0: np.ndarray
    A: np.ndarray
    anchor: np.ndarray
    cams: list[ViewCamera]
    vertices: np.ndarray


class ShadowObjective:
    """χ²(x) per group; ``fine``: lit fractions of the pixel squares (and the light box's
    samples ``offsets``), else binary visibility of the pixel centres from the point x.
    ``__call__`` is χ²/s0² of the active groups + the prior."""

    def __init__(
        self,
        pix: ShadowPixels,
        grouping: Grouping,
        fine: bool,
        offsets: np.ndarray,
        space: SearchSpace,
    ) -> None:
        caster, x0, A, anchor = space.caster, space.x0, space.A, space.anchor
        self.gr, self.fine, self.caster, self.x0, self.A = grouping, fine, caster, x0, A
        self.cams, self.vertices = space.cams, space.vertices  # where shadow corners come from
        self.width = max(c.width for c in self.cams)
        self.raster = max(c.width * c.height for c in self.cams)
        self.A_inv, self.anchor = np.linalg.inv(A), anchor  # lights stay in anchor's free space
        used = grouping.group >= 0
        self.centre, self.normal, self.corners = (
            pix.centre[used],
            pix.normal[used],
            pix.corners[used],
        )
        self.group, self.L, self.uv = grouping.group[used], grouping.L[used], grouping.uv[used]
        u, v = np.floor(pix.uv[used]).astype(np.int64).T
        self.key = pix.view[used] * self.raster + v * self.width + u  # (view, pixel)
        self.offsets = offsets if fine else np.zeros((1, 3))
        s0 = shading(self.centre, self.normal, x0)
        self.g_ref = float(np.median(s0[s0 > 0])) if (s0 > 0).any() else 1.0
        self.active = np.ones(grouping.n, dtype=bool)
        self.s0_sq = 1.0
        self.rays = self.evaluations = 0
        self.shade_at = anchor  # the shading's distances are from here (see ``predicted``)

    @property
    def pixels(self) -> int:
        return int(np.sum(self.active[self.group]))

    @property
    def dof(self) -> int:
        return max(self.pixels - PARAMS * int(self.active.sum()) - 3, 1)

    def predicted(self, xs: np.ndarray) -> np.ndarray:
        """G (K, N) at light positions xs (K, 3), in units of the median cos⁺θ/r² at the start
        (all K, and the light box's samples, in the same ray batches).

        ``G = A_lit(x) cos⁺θ(x) / r²``, the distance r from ``shade_at``, not from x. The
        luminaire's profile is unknown and smooth: what the per-group gain does not absorb of
        the inverse square's change with x, it can't tell from the profile's, so letting it
        into χ² reads profile structure as light position (the small-room preset from the
        image fit's prior: the data's information along its weakest direction 14 -> 54 × the
        prior's with r frozen, error 8 -> 1.5 cm; the example room's open direction 1.0 ->
        0.3). The cosine stays at x: it reaches zero at each face's terminator (an
        attached shadow, geometry like a cast one), and frozen there it would make χ² jump
        when a grazing face flips.
        """
        xs = np.atleast_2d(xs)
        self.evaluations += len(xs)
        d = self.shade_at - self.centre
        inv_r2 = 1.0 / np.einsum("ij,ij->i", d, d) / self.g_ref
        shade = np.stack([cosine(self.centre, self.normal, x) * inv_r2 for x in xs])
        k, i = np.nonzero(shade > 0)
        m = len(self.offsets)
        lights = (xs[k][:, None, :] + self.offsets[None]).reshape(-1, 3)
        if self.fine:
            near = np.repeat(self._near_vertex_shadows(xs, k, i), m)
            frac, n = lit_fraction(
                np.repeat(self.corners[i], m, axis=0), lights, self.caster, force=near
            )
        else:
            frac, n = (
                visible(np.repeat(self.centre[i], m, axis=0), lights, self.caster),
                len(lights),
            )
        lit = np.zeros(shade.shape)
        lit[k, i] = frac.reshape(-1, m).mean(axis=1)
        self.rays += n
        return lit * shade

    def _near_vertex_shadows(self, xs: np.ndarray, k: np.ndarray, i: np.ndarray) -> np.ndarray:
        """bool (len(k),): is pixel i within a pixel of where light xs[k] casts the shadow of
        a mesh vertex (a shadow corner)? Rays from the light past every vertex, projected."""
        n_v = len(self.vertices)
        origin = np.repeat(xs, n_v, axis=0)
        d = np.tile(self.vertices, (len(xs), 1)) - origin
        hits = self.caster.intersect(origin, d, np.linalg.norm(d, axis=1) + RAY_EPS_M)
        self.rays += len(d)
        points, which = hits.points(origin, d)[hits.hit], np.flatnonzero(hits.hit) // n_v
        keys = []
        for view, cam in enumerate(self.cams):
            px, depth = cam.project(points)
            inside = (depth > 0) & np.all(np.isfinite(px), axis=1)
            u, v = np.floor(px[inside]).astype(np.int64).T
            for du, dv in itertools.product((-1, 0, 1), repeat=2):
                ok = (u + du >= 0) & (u + du < cam.width) & (v + dv >= 0) & (v + dv < cam.height)
                pixel = view * self.raster + (v + dv) * self.width + (u + du)
                keys.append((which[inside] * len(self.cams) * self.raster + pixel)[ok])
        keys = np.concatenate(keys) if keys else np.zeros(0, np.int64)
        return np.isin(k * len(self.cams) * self.raster + self.key[i], keys)

    def per_group(self, xs: np.ndarray, details: bool = False) -> np.ndarray | tuple:
        """χ² per group (K, n) at light positions xs (K, 3) (or (n,) for one (3,)); with
        ``details`` (one position) also the smooth-only χ², the predicted-lit and -shadowed
        pixel counts and the observed lit-minus-shadowed contrast per group."""
        n, u, v = self.gr.n, self.uv[:, 0], self.uv[:, 1]
        out = []
        for G in self.predicted(xs):
            cols = np.stack([G, G * u, G * v, np.ones_like(G), u, v], axis=1)
            out.append(projection_residual(cols, self.L, self.group, n) / self.gr.sigma**2)
        chi = out[0] if np.ndim(xs) == 1 else np.array(out)
        if not details:
            return chi
        chi0 = projection_residual(cols[:, 3:], self.L, self.group, n) / self.gr.sigma**2
        lit = G > 0.02 * max(G.max(), 1e-300)
        n1, n0 = np.bincount(self.group, lit, n), np.bincount(self.group, ~lit, n)
        with np.errstate(invalid="ignore", divide="ignore"):
            contrast = (np.bincount(self.group, self.L * lit, n) / n1
                        - np.bincount(self.group, self.L * ~lit, n) / n0)  # fmt: skip
        return chi, chi0, n1, n0, contrast

    def fisher(self, x: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The Gauss-Newton (Fisher) information of χ² at x, per group: ``F`` (n, 3, 3) and
        ``b`` (n, 3), ½∇²χ² ≈ Σ F and ½∇χ² = Σ b, in m⁻² and m⁻¹; and χ² per group (n,).

        Variable projection (Golub-Pereyra, Kaufman's Jacobian): with the six coefficients
        fitted at x, the residuals' Jacobian is ``-P⊥ (∂G/∂x · gain)``, ``gain = a0 + a1 u +
        a2 v`` and ``P⊥`` the projection off the group's model columns. ``∂G/∂x`` by central
        differences of ``step_m`` along the world axes (the lit fractions are piecewise
        linear in an edge's position: a few hundredths of a pixel either side is local). A
        direction along which no shadow moves has ``F v = 0`` exactly.
        """
        n, u, v, g = self.gr.n, self.uv[:, 0], self.uv[:, 1], self.group
        xs = np.concatenate([x[None], x + step_m * np.eye(3), x - step_m * np.eye(3)])
        G = self.predicted(xs)
        cols = np.stack([G[0], G[0] * u, G[0] * v, np.ones_like(u), u, v], axis=1)
        coef, fitted = group_solve(cols, self.L[:, None], g, n)
        r = self.L - fitted[:, 0]
        gain = coef[g, 0, 0] + coef[g, 1, 0] * u + coef[g, 2, 0] * v
        dG = (G[1:4] - G[4:7]).T / (2 * step_m)  # (N, 3)
        D = dG * gain[:, None]
        J = -(D - group_solve(cols, D, g, n)[1])
        w = 1.0 / self.gr.sigma[g] ** 2
        F = np.stack([np.stack([np.bincount(g, w * J[:, i] * J[:, j], n) for j in range(3)], -1)
                      for i in range(3)], -2)  # fmt: skip
        b = np.stack([np.bincount(g, w * J[:, i] * r, n) for i in range(3)], -1)
        return F, b, np.bincount(g, w * r * r, n)

    def prior(self, x: np.ndarray) -> float:
        z = self.A_inv @ (x - self.x0)
        return float(z @ z)

    def __call__(self, x: np.ndarray) -> float:
        """χ²/s0² of the active groups + prior; inf where x is not in the anchor's free space."""
        d = x - self.anchor
        r = float(np.linalg.norm(d))
        if r > 2 * RAY_EPS_M and self.caster.occluded(self.anchor[None], d[None], 0.0, r)[0]:
            return math.inf
        return float(self.per_group(x)[self.active].sum()) / self.s0_sq + self.prior(x)


def projection_residual(
    cols: np.ndarray, L: np.ndarray, group: np.ndarray, n_groups: int
) -> np.ndarray:
    """min_c |L - cols c|² per group (n_groups,), normal equations with a pseudo-inverse."""
    p = cols.shape[1]
    M = np.zeros((n_groups, p, p))
    for i, j in itertools.combinations_with_replacement(range(p), 2):
        M[:, i, j] = M[:, j, i] = np.bincount(group, cols[:, i] * cols[:, j], n_groups)
    c = np.stack([np.bincount(group, cols[:, i] * L, n_groups) for i in range(p)], axis=1)
    lam, V = np.linalg.eigh(M)
    ok = lam > 1e-9 * np.maximum(lam[:, -1:], 1e-300)
    proj = np.einsum("gij,gi->gj", V, c)
    explained = np.sum(np.where(ok, proj**2 / np.where(ok, lam, 1.0), 0.0), axis=1)
    return np.maximum(np.bincount(group, L * L, n_groups) - explained, 0.0)


def group_solve(
    cols: np.ndarray, Y: np.ndarray, group: np.ndarray, n_groups: int
) -> tuple[np.ndarray, np.ndarray]:
    """Least squares per group of each column of Y (N, m) on ``cols`` (N, p): coefficients
    (n_groups, p, m) and fitted values (N, m), normal equations with a pseudo-inverse."""
    p = cols.shape[1]
    M = np.zeros((n_groups, p, p))
    for i, j in itertools.combinations_with_replacement(range(p), 2):
        M[:, i, j] = M[:, j, i] = np.bincount(group, cols[:, i] * cols[:, j], n_groups)
    rhs = np.stack([np.stack([np.bincount(group, cols[:, i] * Y[:, k], n_groups)
                              for k in range(Y.shape[1])], -1) for i in range(p)], 1)  # fmt: skip
    lam, V = np.linalg.eigh(M)
    ok = lam > 1e-9 * np.maximum(lam[:, -1:], 1e-300)
    inv = np.where(ok, 1.0 / np.where(ok, lam, 1.0), 0.0)
    coef = np.einsum("gij,gj,gkj,gkm->gim", V, inv, V, rhs)
    return coef, np.einsum("ip,ipm->im", cols, coef[group])
