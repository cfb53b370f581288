"""A goniometric from scattered intensity samples, and the luminaire's orientation from them.

Inverse radiosity (Grosch, Mueller and Kresse 2003, section 2.3) gives the light's intensity
in the directions of the lit patches only: scattered samples, dense inside the beam and absent
elsewhere. :func:`fit_samples` turns them into a :class:`relight.core.goniometric.Goniometric`
table (a locally linear kernel regression at every node, a kernel average where that is
ill-conditioned or beyond the samples) that says where it is extrapolated
(``nearest_sample_deg``, ``coverage_deg``) and how well it reproduces the samples (``fit``);
:func:`beam_aligned_luminaire_from_world` orients the luminaire frame so that its nadir is
the samples' mean direction, the beam axis.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy.spatial import cKDTree

from relight.core.goniometric import (
    FitReport,
    Goniometric,
    GoniometricError,
    dir_from_angles,
    integrate_table,
    unit_directions,
)

log = logging.getLogger(__name__)

DEFAULT_STEP_DEG = 5.0
"""Grid step assumed for the kernel widths when the gamma grid has a single node."""
MAX_LOCAL_CONDITION = 1e4
"""A node's locally linear fit is used where its normal matrix's condition number is below."""


@dataclasses.dataclass(frozen=True)
class _Kernel:
    """The k nearest samples of every table node and their Gaussian kernel weights.

    idx : int (M, k), the samples; ang : float (M, k), their angles from the node, radians
    kern : float (M, k), weight x exp(-(ang² - nearest²) / 2 h²); hr : the bandwidth h, radians
    """

    idx: np.ndarray
    ang: np.ndarray
    kern: np.ndarray
    hr: float


def _grid(grid) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(grid, int | float):
        step = float(grid)
        if not 0 < step <= 45:
            raise GoniometricError(f"grid step must be in (0, 45] degrees, got {step}")
        ng = int(round(180.0 / step)) + 1
        npf = int(round(360.0 / step))
        return np.linspace(0, 180, ng), np.linspace(0, 360, npf, endpoint=False)
    g, p = grid
    return np.asarray(g, dtype=np.float64), np.asarray(p, dtype=np.float64)


def _checked_samples(dir_in_luminaire, rgb, weights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit directions (N, 3), intensities (N, 3) and weights (N,) of a sample set, or an error."""
    d = unit_directions(dir_in_luminaire, "dir_in_luminaire")
    y = np.asarray(rgb, dtype=np.float64)
    n = d.shape[0]
    if y.shape != (n, 3) or not np.all(np.isfinite(y)):
        raise GoniometricError(f"rgb must be finite with shape ({n}, 3), got {y.shape}")
    if n < 3:
        raise GoniometricError(f"fit_samples needs at least 3 samples, got {n}")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if w.shape != (n,) or not np.all(np.isfinite(w)) or w.min() <= 0:
        raise GoniometricError("weights must be finite and positive, one per sample")
    return d, y, w


def _local_linear(nodes: np.ndarray, d: np.ndarray, y: np.ndarray, kn: _Kernel, cov: float):
    """Per node (M, 3): the locally linear kernel regression in the node's tangent plane,
    clamped to its neighbours' range, where it is well conditioned and the node covered;
    elsewhere the normalized kernel average."""
    kern, vals = kn.kern, y[kn.idx]  # (M, kk), (M, kk, 3)
    nw = np.einsum("mk,mkc->mc", kern, vals) / kern.sum(axis=1, keepdims=True)

    # Locally linear fit in the tangent plane of each node
    e1 = np.cross(nodes, np.array([0.0, 0.0, 1.0]))
    small = np.linalg.norm(e1, axis=1) < 1e-6
    e1[small] = np.array([1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(nodes, e1)
    nb = d[kn.idx]  # (M, kk, 3)
    u = np.einsum("mkc,mc->mk", nb, e1)
    v = np.einsum("mkc,mc->mk", nb, e2)
    basis = np.stack([np.ones_like(u), u / kn.hr, v / kn.hr], axis=-1)  # (M, kk, 3)
    ata = np.einsum("mk,mka,mkb->mab", kern, basis, basis)
    atb = np.einsum("mk,mka,mkc->mac", kern, basis, vals)
    cond = np.linalg.cond(ata)
    ok = np.isfinite(cond) & (cond < MAX_LOCAL_CONDITION) & (kn.ang[:, 0] <= np.radians(cov))
    ll = nw.copy()
    if ok.any():
        sol = np.linalg.solve(ata[ok], atb[ok])[:, 0, :]
        lo, hi = vals[ok].min(axis=1), vals[ok].max(axis=1)
        ll[ok] = np.clip(sol, lo, hi)
    return ll


def _fit_report(gonio: Goniometric, d, y, w, h: float, cov: float) -> FitReport:
    """The residual of the interpolated table at the samples, and its covered solid angle."""
    res = gonio.intensity(d) - y
    rms = np.sqrt(np.average(res**2, axis=0, weights=w))
    scale = float(np.sqrt(np.average(np.sum(y**2, axis=1), weights=w) / 3.0))
    covered_sr = float(
        integrate_table(
            gonio.gamma_deg, gonio.phi_deg, (gonio.nearest_sample_deg <= cov) * 1.0
        ).value
    )
    return FitReport(
        rms=rms,
        rms_relative=float(np.sqrt(np.mean(rms**2)) / max(scale, 1e-300)),
        max_relative=float(np.abs(res).max() / max(np.abs(y).max(), 1e-300)),
        n_samples=d.shape[0],
        bandwidth_deg=h,
        coverage_deg=cov,
        covered_solid_angle_sr=covered_sr,
    )


def fit_samples(
    dir_in_luminaire: np.ndarray,
    rgb: np.ndarray,
    weights: np.ndarray | None = None,
    grid: float | tuple[np.ndarray, np.ndarray] = 2.5,
    bandwidth_deg: float | None = None,
    coverage_deg: float | None = None,
    k: int = 32,
) -> Goniometric:
    """Fit a goniometric table to scattered intensity samples.

    Parameters
    ----------
    dir_in_luminaire : float (N, 3), directions from the light (normalized here), N >= 3
    rgb : float (N, 3), intensity samples, photo-radiance units x m^2
    weights : float (N,) > 0 or None, relative confidence of each sample
    grid : step in degrees, or (gamma_deg, phi_deg) arrays for ``Goniometric.from_table``
    bandwidth_deg : Gaussian kernel width; default 1.5 x the median sample spacing (at least
        half the grid step)
    coverage_deg : nodes farther than this from every sample are flagged uncovered; default
        3 x the median sample spacing (at least the grid step)
    k : number of nearest samples used per node

    Returns
    -------
    Goniometric with ``nearest_sample_deg``, ``coverage_deg`` and ``fit``. Covered nodes get a
    locally linear kernel regression (exact for intensities linear in direction, clamped to the
    neighbours' range); uncovered nodes, and nodes where the local fit is ill-conditioned, a
    normalized kernel average of their k nearest samples: bounded by the samples, never NaN.
    """
    d, y, w = _checked_samples(dir_in_luminaire, rgb, weights)
    gamma, phi = _grid(grid)
    step = float(np.max(np.diff(gamma))) if gamma.size > 1 else DEFAULT_STEP_DEG

    tree = cKDTree(d)
    if bandwidth_deg and coverage_deg:
        h, cov = float(bandwidth_deg), float(coverage_deg)
    else:  # Sample spacing: median angle to the nearest other sample
        dd, _ = tree.query(d, k=2)
        spacing = float(np.degrees(np.median(2 * np.arcsin(np.clip(dd[:, 1] / 2, 0, 1)))))
        h = float(bandwidth_deg) if bandwidth_deg else max(1.5 * spacing, 0.5 * step)
        cov = float(coverage_deg) if coverage_deg else max(3.0 * spacing, step)

    # Query the k nearest samples of every node (poles once)
    nodes = dir_from_angles(gamma[:, None], phi[None, :]).reshape(-1, 3)
    chord, idx = tree.query(nodes, k=min(k, d.shape[0]))
    ang = 2 * np.arcsin(np.clip(chord / 2, 0, 1))  # radians, (M, kk)
    hr = np.radians(h)
    kern = w[idx] * np.exp(-(ang**2 - ang[:, :1] ** 2) / (2 * hr**2))
    ll = _local_linear(nodes, d, y, _Kernel(idx, ang, kern, hr), cov)
    table = np.maximum(ll, 0.0).reshape(gamma.size, phi.size, 3)
    nearest = np.degrees(ang[:, 0]).reshape(gamma.size, phi.size)
    nearest[0, :] = nearest[0].min()
    nearest[-1, :] = nearest[-1].min()

    gonio = Goniometric.from_table(gamma, phi, table, nearest_sample_deg=nearest, coverage_deg=cov)
    report = _fit_report(gonio, d, y, w, h, cov)
    log.info(
        "fitted goniometric to %d samples: rms %.3g relative, covered %.2f sr",
        d.shape[0],
        report.rms_relative,
        report.covered_solid_angle_sr,
    )
    return dataclasses.replace(gonio, fit=report)


def beam_aligned_luminaire_from_world(
    dir_in_world: np.ndarray,
    weights: np.ndarray | None = None,
    x_hint: np.ndarray | None = None,
    min_resultant: float = 0.05,
) -> np.ndarray:
    """The rotation ``luminaire_from_world`` whose nadir (gamma = 0) is the samples' mean
    direction, the beam axis.

    Parameters
    ----------
    dir_in_world : float (N, 3), directions from the light
    weights : float (N,) >= 0, e.g. the samples' luminance, so the axis follows the beam
    x_hint : world vector to use as the luminaire x axis (phi = 0) after orthogonalization;
        default the world axis most orthogonal to the beam axis
    min_resultant : the weighted mean resultant length below which no axis is defined

    Returns
    -------
    float64 (3, 3) rotation ``luminaire_from_world``: rows are the luminaire x, y, z axes in
    world; z = -beam axis (LM-63: gamma is measured from nadir = -z).
    """
    d = unit_directions(dir_in_world, "dir_in_world")
    w = np.ones(d.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if w.shape != (d.shape[0],) or not np.all(np.isfinite(w)) or w.min() < 0 or w.sum() <= 0:
        raise GoniometricError("weights must be finite, non-negative, one per direction")
    m = (w[:, None] * d).sum(axis=0)
    rbar = float(np.linalg.norm(m) / w.sum())
    if rbar < min_resultant:
        raise GoniometricError(
            f"sample directions have no dominant axis (mean resultant length {rbar:.3g} < "
            f"{min_resultant}); give the luminaire_from_world explicitly"
        )
    axis = m / np.linalg.norm(m)
    z = -axis
    if x_hint is None:
        x_hint = np.eye(3)[int(np.argmin(np.abs(axis)))]
    x = np.asarray(x_hint, dtype=np.float64) - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-6:
        raise GoniometricError("x_hint is parallel to the beam axis")
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])
