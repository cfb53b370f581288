"""Row sums of the form factor matrix: measured on the hemisphere, combined, imposed.

The exact row sum of the form factors of Grosch, Müller, Kresse 2003 (section 2.1),
sum_j F_ij, is the cosine-weighted fraction of patch i's hemisphere that lands on the front of
some patch (1 in a closed scene). :func:`hemisphere_hit_fraction` measures it directly
(``m`` x ``m`` cosine-weighted rays per patch, binomial error with a Laplace estimate, so a
closed scene reports about 1/N rather than 0); :func:`normalise_rows` combines it, by
inverse-variance weights, with the sum of the pair estimates of
:mod:`relight.transport.form_factor_sampling` (whose error comes from the per-sample row
totals) and scales each row to that combined sum, the far entries absorbing the correction
(they share the row's points x_k). A row whose two sums differ by more than
:data:`DISAGREEMENT_Z` standard errors is logged: leaky or overlapping geometry.
:func:`cap_rows` keeps every row <= 1.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from relight.core.sampling import (
    malley_directions,
    stratified_triangle_points,
    tangent_frames,
    unit_square_strata,
)
from relight.transport.ray_batches import RayQueries

logger = logging.getLogger(__name__)

MIN_ROW_STDERR = 1e-4
"""Floor on either row-sum standard error when the two are weighted against each other."""

DISAGREEMENT_Z = 4.0
"""Rows whose pair sum and hemisphere coverage differ by more standard errors are logged."""

SCALE_BY_FAR = (0.5, 2.0)
"""A row is corrected through its far entries only if they need a factor in this range
(else the whole row is scaled)."""


@dataclass(frozen=True)
class PairEstimates:
    """The pair estimates of F for P patches, before their rows are normalised.

    Attributes
    ----------
    F : float32 (P, P), the estimates (scaled in place by :func:`normalise_rows`)
    entry_stderr : float32 (P, P) or None, each entry's standard error, scaled like it
    part_sum : float64 (2, P), the far and the near part of each row's sum
    raw_row_sum, raw_row_stderr : float64 (P,), each row's sum and its standard error
    far_i, far_j : int64 arrays, the far pairs (i, j), grouped by row
    rays : int, shadow rays cast for them
    """

    F: np.ndarray
    entry_stderr: np.ndarray | None
    part_sum: np.ndarray
    raw_row_sum: np.ndarray
    raw_row_stderr: np.ndarray
    far_i: np.ndarray
    far_j: np.ndarray
    rays: int


def hemisphere_hit_fraction(
    tri: np.ndarray,
    unit: np.ndarray,
    degenerate: np.ndarray,
    caster: RayQueries,
    rng: np.random.Generator,
    m: int = 16,
    ray_offset_m: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of each patch's cosine-weighted hemisphere that lands on a patch's front.

    This is the exact row sum of F (sum_j F_ij = 1/A_i int int cos/pi V_front dw dA), measured
    with m x m stratified points on the patch, each paired (in shuffled order) with one of
    m x m stratified cosine-weighted directions (Malley's method), cast by ``intersect``.

    Parameters
    ----------
    tri : float64 (P, 3, 3) metres; unit : float64 (P, 3) unit normals
    degenerate : bool (P,), patches that get 0
    caster : a caster over exactly these triangles (``prim_id`` j is patch j)

    Returns
    -------
    H : float64 (P,) in [0, 1]; 0 for degenerate patches.
    stderr : float64 (P,), binomial standard error with the Laplace estimate
        (hits + 1) / (N + 2), so a closed scene reports about 1/N rather than 0.
    """
    p = tri.shape[0]
    n = m * m
    x = stratified_triangle_points(tri, m, rng)  # (P, n, 3)
    u1, u2 = unit_square_strata(n, p, rng)
    order = np.argsort(rng.random((p, n)), axis=1)
    u1, u2 = np.take_along_axis(u1, order, 1), np.take_along_axis(u2, order, 1)
    t1, t2 = tangent_frames(unit)
    d = malley_directions(u1, 2.0 * math.pi * u2, (t1[:, None], t2[:, None], unit[:, None]))
    live = np.flatnonzero(~degenerate)
    o = (x[live] + ray_offset_m * unit[live, None]).reshape(-1, 3)
    d = d[live].reshape(-1, 3)
    hits = caster.intersect(o, d)
    j = hits.prim_id
    front = j >= 0
    front[front] = (np.einsum("ij,ij->i", d[front], unit[j[front]]) < 0) & ~degenerate[j[front]]
    count = np.zeros(p)
    count[live] = front.reshape(live.size, n).sum(axis=1)
    H = count / n
    laplace = (count + 1.0) / (n + 2.0)
    stderr = np.sqrt(laplace * (1.0 - laplace) / n)
    H[degenerate] = 0.0
    stderr[degenerate] = 0.0
    return H, stderr


def _combined_sums(
    est: PairEstimates, H: np.ndarray, H_stderr: np.ndarray, degenerate: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-variance mean T (P,) of the pair sum and the coverage H, and its stderr."""
    var_raw = np.maximum(est.raw_row_stderr**2, MIN_ROW_STDERR**2)
    var_H = np.maximum(H_stderr**2, MIN_ROW_STDERR**2)
    T = (est.raw_row_sum / var_raw + H / var_H) / (1.0 / var_raw + 1.0 / var_H)
    T = np.where(degenerate, 0.0, T)
    stderr = np.where(degenerate, 0.0, np.sqrt(1.0 / (1.0 / var_raw + 1.0 / var_H)))
    return T, stderr


def _scale_rows(est: PairEstimates, T: np.ndarray) -> None:
    """Scale each row of F (and its errors) in place to sum to T."""
    p = T.shape[0]
    far_sum, near_sum = est.part_sum
    # The far entries share their points x_k, so they absorb the error of the row
    # (where the far part can: else the whole row is scaled)
    s_far = np.divide(T - near_sum, far_sum, out=np.zeros(p), where=far_sum > 0)
    lo, hi = SCALE_BY_FAR
    by_far = (far_sum > 0) & (s_far >= lo) & (s_far <= hi)
    s_all = np.divide(T, est.raw_row_sum, out=np.zeros(p), where=est.raw_row_sum > 0)
    sel = by_far[est.far_i]
    fi, fj = est.far_i[sel], est.far_j[sel]
    for M in (est.F, est.entry_stderr):
        if M is not None:
            M[fi, fj] *= s_far[fi].astype(np.float32)
            M[~by_far] *= s_all[~by_far, None].astype(np.float32)


def _warn_disagreement(est: PairEstimates, H: np.ndarray, H_stderr: np.ndarray) -> None:
    """Log the rows whose pair sum and measured coverage disagree."""
    raw = est.raw_row_sum
    z = np.abs(raw - H) / np.maximum(np.hypot(est.raw_row_stderr, H_stderr), 1e-12)
    if (z > DISAGREEMENT_Z).any():
        worst = int(np.argmax(z))
        logger.warning(
            "%d rows: pair sum and hemisphere coverage differ by > %g standard errors; "
            "worst patch %d: %.4f vs %.4f (leaky or overlapping geometry?)",
            int((z > DISAGREEMENT_Z).sum()),
            DISAGREEMENT_Z,
            worst,
            raw[worst],
            H[worst],
        )


def normalise_rows(
    est: PairEstimates, H: np.ndarray, H_stderr: np.ndarray, degenerate: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Scale the rows of ``est.F`` (in place) to the combined row sums; return them.

    Parameters
    ----------
    est : the pair estimates
    H, H_stderr : float64 (P,), the measured coverage (:func:`hemisphere_hit_fraction`)
    degenerate : bool (P,), patches whose rows are 0

    Returns
    -------
    row_sum, row_stderr : float64 (P,), the combined sums and their standard errors.
    """
    T, stderr = _combined_sums(est, H, H_stderr, degenerate)
    _scale_rows(est, T)
    _warn_disagreement(est, H, H_stderr)
    return T, stderr


def cap_rows(F: np.ndarray, row_sum: np.ndarray) -> np.ndarray:
    """Scale the rows of F over 1 (noise in visibility) to 1 in place; the capped sums."""
    over = F.sum(axis=1, dtype=np.float64) > 1.0
    if over.any():
        F[over] /= F[over].sum(axis=1, dtype=np.float64, keepdims=True).astype(np.float32)
        row_sum = np.minimum(row_sum, 1.0)
    return row_sum
