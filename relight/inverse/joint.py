"""Step 3 of the inversion: every unknown reflectance solved together (the joint refinement).

With ``s_k = 1/rho_k``, EQ1 makes every intensity sample linear in the s_k.
:func:`refine_jointly` asks each sample's intensity to be predicted by a local linear fit over
its neighbours in direction (a Gaussian-weighted local plane fit) and solves for the s_k of all
polygons at once (weighted least squares, Huber IRLS), so that the goniometric is locally
linear across every polygon border and the propagation chain's error
(:mod:`relight.inverse.propagation`) does not accumulate. The known polygon's s is fixed: it
sets the scale.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from relight.core.sampling import tangent_frames
from relight.inverse.definitions import (
    MAD_TO_SIGMA,
    ClampCounter,
    InverseOptions,
    InversionInputs,
)

REL_NOISE_FLOOR = 0.005
"""Relative error floor of a measured radiosity in the joint fit's weights (model error)."""
HUBER_C = 1.345
"""Huber threshold of the joint refinement, in robust standard deviations."""


def _local_linear_weights(d: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Weights predicting each unit direction's value from its k nearest others, exact for
    values linear in the tangent plane (Gaussian-weighted local plane fit; a weighted mean
    where the neighbours are collinear). Returns idx (N, k) and w (N, k)."""
    k = min(k, len(d) - 1)
    chord, idx = cKDTree(d).query(d, k=k + 1)
    chord, idx = chord[:, 1:], idx[:, 1:]
    h = max(float(np.median(chord)), 1e-9)
    omega = np.exp(-((chord / h) ** 2))
    e1, e2 = tangent_frames(d)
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


def refine_jointly(
    inputs: InversionInputs,
    samples: np.ndarray,
    H: np.ndarray,
    rho0: np.ndarray,
    opts: InverseOptions,
    counter: ClampCounter,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Step 3 (module docstring), per channel, on the intensity samples of patches
    ``samples`` with the indirect irradiance H (P, 3), from the reflectances ``rho0`` (K, 3).
    Returns rho (K, 3), rho_stderr (K, 3) (inf for polygons without samples, which keep
    ``rho0``) and the relative RMS roughness."""
    B, B_err, geo = inputs.B, inputs.B_err, inputs.geo
    polygon, known = inputs.polygon, inputs.known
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
                # s <= 0 or NaN: 1/rho crossed zero, rho beyond any bound (either sign)
                counter.add("reflectance_above_max" if s > 0 else "joint_inverse_not_positive", 1)
                s = 1.0 / opts.max_reflectance
            rho[k, c] = 1.0 / s
            err[k, c] = math.sqrt(max(cov[col_of[k], col_of[k]], 0.0)) * rho[k, c] ** 2
    return rho, err, float(np.sqrt(np.mean(np.square(rough))))
