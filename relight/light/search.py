"""The search of the photometric refinement: a coarse grid, then Nelder-Mead (step 4).

On the objectives of :mod:`relight.light.objective` (the coarse one: binary visibility of the
pixel centres, big tiles; the fine one: lit fractions of the pixel squares): a grid of spacing
``GRID_STEP`` σ in the ``search_sigma`` ellipsoid of the prior, kept in the anchor's free
space; short Nelder-Mead runs on the fine objective from its ``STARTS`` best points at least
``START_DISTANCE`` σ apart; the best goes on, and once more with the noise scale ``s0²`` set
there; groups inconsistent with a shadow (lit side darker, or misfit far beyond the rest) are
dropped and it runs again. :func:`edge_groups` says whether the photographs show the predicted
shadow edges at all.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.light.objective import MIN_SIDE_PIXELS, PARAMS, ShadowObjective
from relight.light.pixels import Grouping
from relight.light.posterior import nelder_mead
from relight.light.visibility import reachable
from relight.transport.raycast import RayCaster

if TYPE_CHECKING:
    from relight.light.refine import RefineOptions

OUTLIER_FACTOR = 8.0
"""A group whose reduced chi-square exceeds this × the median is dropped as unmodelled."""
GRID_STEP = 2 / 3
"""Spacing of the coarse grid, in initial σ (~900 points in the 4σ ball)."""
STARTS, START_DISTANCE, START_EVALUATIONS = 3, 1.5, 40
"""Nelder-Mead starts from the best grid points at least ``START_DISTANCE`` σ apart, each for
``START_EVALUATIONS``; the best one goes on."""
SETTLE_SIMPLEX = 0.1
"""Initial simplex (σ) of the last Nelder-Mead runs, once the noise scale is set."""


@dataclass(frozen=True, eq=False)
class CoarseGrid:
    """The coarse grid: whitened offsets z (K, 3), positions (K, 3) metres, and the coarse
    objective (χ² + prior) at each; ``spread`` is its range over the search region."""

    z: np.ndarray
    positions: np.ndarray
    values: np.ndarray

    @property
    def spread(self) -> float:
        return float(self.values.max() - self.values.min())


def edge_groups(f: ShadowObjective, x: np.ndarray, edge_chi2: float) -> tuple[int, np.ndarray]:
    """Active groups at x with a predicted shadow edge that the photograph shows (χ² drop of
    more than ``edge_chi2`` over the smooth-only model, lit side brighter); and χ² per group."""
    chi, chi0, n1, n0, contrast = f.per_group(x, details=True)
    edge = f.active & (n1 >= MIN_SIDE_PIXELS) & (n0 >= MIN_SIDE_PIXELS)
    return int(np.sum(edge & (chi0 - chi > edge_chi2) & (contrast > 0))), chi


def no_edges(f: ShadowObjective, x: np.ndarray, edge_chi2: float) -> str:
    """Why there is nothing to refine on: no group's predicted edge is in the photograph."""
    _, _, n1, n0, _ = f.per_group(x, details=True)
    predicted = int(np.sum(f.active & (n1 >= MIN_SIDE_PIXELS) & (n0 >= MIN_SIDE_PIXELS)))
    return (
        f"no significant shadow edge in the photographs ({predicted} groups with a predicted "
        f"edge, none explaining more than χ² {edge_chi2:g} over a smooth model with a "
        "lit-brighter-than-shadowed contrast)"
    )


def coarse_grid(
    coarse: ShadowObjective, anchor: np.ndarray, caster: RayCaster, search_sigma: float
) -> CoarseGrid:
    """Coarse grid in the ellipsoid, at pixel centres, with big tiles."""
    r = search_sigma
    ticks = np.arange(-r, r + 1e-9, GRID_STEP)
    z = np.array([p for p in itertools.product(ticks, repeat=3) if np.linalg.norm(p) <= r])
    grid = reachable(anchor, coarse.x0 + z @ coarse.A.T, caster)
    values = coarse.per_group(grid).sum(axis=1) + np.array([coarse.prior(p) for p in grid])
    return CoarseGrid(z, grid, values)


def best_start(fine: ShadowObjective, grid: CoarseGrid, opt: RefineOptions) -> np.ndarray:
    """Short Nelder-Mead runs on the fine objective from the best distinct grid points; the
    best run's end."""
    starts: list[int] = []
    for i in np.argsort(grid.values):
        if all(np.linalg.norm(grid.z[i] - grid.z[j]) >= START_DISTANCE for j in starts):
            starts.append(int(i))
        if len(starts) == STARTS:
            break
    runs = [nelder_mead(fine, grid.positions[i], GRID_STEP, opt, START_EVALUATIONS) for i in starts]
    return min(runs, key=lambda run: run[1])[0]


def settle(
    fine: ShadowObjective, x: np.ndarray, groups: Grouping, opt: RefineOptions, warnings: list[str]
) -> tuple[np.ndarray, bool]:
    """From the best start: on, with the shading's distances and the noise scale set there,
    and again without the groups inconsistent with a shadow. The minimum and whether the last
    run settled within its budget."""
    x, _, _ = nelder_mead(fine, x, 0.5 * GRID_STEP, opt)
    fine.shade_at = x  # the shading's distances, from near the answer
    fine.s0_sq = max(float(fine.per_group(x).sum()) / fine.dof, 1.0)
    x, _, settled = nelder_mead(fine, x, SETTLE_SIMPLEX, opt)
    chi, _, n1, n0, contrast = fine.per_group(x, details=True)
    red = chi / np.maximum(groups.size - PARAMS, 1)
    edge = (n1 >= MIN_SIDE_PIXELS) & (n0 >= MIN_SIDE_PIXELS)
    bad = (edge & ~(contrast > 0)) | (red > OUTLIER_FACTOR * np.median(red))
    if bad.any() and not bad.all():
        warnings.append(f"{int(bad.sum())} of {groups.n} groups dropped (no shadow or misfit)")
        fine.active = ~bad
        fine.s0_sq = max(float(chi[fine.active].sum()) / fine.dof, 1.0)
        x, _, settled = nelder_mead(fine, x, SETTLE_SIMPLEX, opt)
    return x, settled
