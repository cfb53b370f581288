"""EQ1 and EQ2, and the paper's propagation of reflectances and intensity samples (steps 1-2).

``EQ1 I(w_i) = (B_i / rho_k - H_i) / G_i`` and ``EQ2 rho_k = B_i / (I(w_i) G_i + H_i)`` (see
:mod:`relight.inverse.inversion`), clamped where the intermediates are non-physical and the
clamps counted. :func:`propagate` starts from the known polygon's intensity samples (EQ1) and,
taking next the unknown polygon whose lit patches are seen from the light closest in angle to
a known sample, recovers its reflectance by EQ2 and adds its patches' intensities by EQ1,
until every polygon the light sees directly is done. The joint refinement
(:mod:`relight.inverse.joint`) starts from its reflectances and samples.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.spatial import cKDTree

from relight.inverse.definitions import (
    MAD_TO_SIGMA,
    MIN_G,
    ClampCounter,
    InverseOptions,
    InversionInputs,
)

logger = logging.getLogger(__name__)


def eq1_intensity(
    B: np.ndarray,
    rho: np.ndarray,
    H: np.ndarray,
    G: np.ndarray,
    counter: ClampCounter | None = None,
) -> np.ndarray:
    """EQ1: ``I = (B/rho - H) / G`` per channel, (N, 3); negative numerators clamped to 0."""
    num = np.asarray(B) / np.asarray(rho) - np.asarray(H)
    if counter is not None:
        counter.add("eq1_negative", int((num < 0).sum()))
    return np.maximum(num, 0.0) / np.maximum(np.asarray(G), MIN_G)[..., None]


def eq2_reflectance(
    B: np.ndarray,
    I: np.ndarray,
    G: np.ndarray,
    H: np.ndarray,
    max_rho: float,
    counter: ClampCounter | None = None,
) -> np.ndarray:
    """EQ2: ``rho = B / (I G + H)`` per channel, (N, 3), clamped to [0, max_rho] (counted)."""
    den = np.asarray(I) * np.asarray(G)[..., None] + np.asarray(H)
    rho = np.divide(B, den, out=np.full(np.shape(B), float(max_rho)), where=den > 0)
    if counter is not None:
        counter.add("reflectance_above_max", int((rho > max_rho).sum()))
        counter.add("reflectance_negative", int((rho < 0).sum()))
    return np.clip(rho, 0.0, max_rho)


def robust_mean(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def propagate(
    inputs: InversionInputs, H: np.ndarray, opts: InverseOptions, counter: ClampCounter
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int], np.ndarray]:
    """Steps 1-2 with the indirect irradiance H (P, 3). Lit patches (``inputs.lit``) give the
    samples, fully lit ones (``inputs.full``) preferred.

    Returns rho (K, 3), rho_stderr (K, 3), done (K,) bool, order (polygon indices) and the
    sample patches (int64).
    """
    lit, full, B, geo = inputs.lit, inputs.full, inputs.B, inputs.geo
    polygon, known, rho_known = inputs.polygon, inputs.known, inputs.rho_known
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
        rho[best], err[best] = robust_mean(rho_i)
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
