"""Light goniometrics: RGB luminous intensity over the outgoing directions of one light.

The light description of Grosch, Mueller and Kresse (2003), section 2.1: a light goniometric
gives the luminous intensity ``I(omega)`` of a light source for every outgoing direction.
Here it is a table of RGB intensity on a (gamma, phi) grid in the *luminaire frame*, evaluated
by bilinear interpolation that is continuous across the poles and the phi seam.

Luminaire frame (the IES LM-63 type C convention, right-handed)
----------------------------------------------------------------
=================  ===============================================================
``-z``             photometric zero / nadir: gamma = 0 (the beam axis of a downlight)
``+z``             zenith: gamma = 180
``+x``             C-plane phi = 0 (IES horizontal angle 0, the luminaire's length)
``+y``             C-plane phi = 90 (LM-63: horizontal angles run counter-clockwise
                   seen from above, i.e. from +z)
=================  ===============================================================

so ``dir_in_luminaire = (sin g cos p, sin g sin p, -cos g)``. A frame is stored as a 3x3
rotation ``luminaire_from_world`` whose rows are the luminaire x, y, z axes in world
coordinates (``dir_in_luminaire = luminaire_from_world @ dir_in_world``);
:func:`frame_from_samples` picks one with the beam axis at nadir (z row = -beam axis).

Units: intensity per RGB channel in photo-radiance units x m^2 (the bundle's convention: a
diffuse patch of albedo rho at distance r, lit at angle theta, shows
``L = rho/pi * I cos(theta) / r^2``). Flux is intensity x steradian. Luminance ``Y`` of linear
RGB uses the Rec. 709 / sRGB weights ``LUMA_709``.

============================  ====================================================
``Goniometric``               the table: ``intensity``, ``intensity_world``,
                              ``flux`` (per channel), ``luminous_flux`` (Y)
``Goniometric.from_table``    from a gridded table
``Goniometric.from_samples``  (= ``fit_samples``) from scattered samples, as inverse
                              radiosity gives them: ``covered`` / ``nearest_sample_deg``
                              say where the table is extrapolated, ``fit`` the residual
``frame_from_samples``        a luminaire frame from sample directions
``PhotometricTable``          a scalar candela table as read from IES / EULUMDAT files
============================  ====================================================
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

log = logging.getLogger(__name__)

LUMA_709 = np.array([0.2126, 0.7152, 0.0722])
"""Weights of linear Rec. 709 RGB giving luminance Y."""

Symmetry = Literal["rotational", "quadrant", "bilateral_0_180", "bilateral_90_270", "full"]
ANGLE_TOL_DEG = 1e-6
POLE_PAD_DEG = 0.01
"""Width of the zero ramp added where a photometric table ends at gamma = 90 (LM-63: no light
beyond the last vertical angle)."""


class GoniometricError(ValueError):
    """A goniometric table or sample set is malformed (shapes, ranges, degenerate input)."""


@dataclasses.dataclass(frozen=True)
class FluxEstimate:
    """Total flux of a table: ``value`` and ``quadrature_error`` (difference between the exact
    integral of the bilinear interpolant and the zonal node rule), both in intensity x sr."""

    value: np.ndarray
    quadrature_error: np.ndarray


@dataclasses.dataclass(frozen=True)
class FitReport:
    """How well a table fitted from scattered samples reproduces them.

    ``rms`` (3,) residual per channel, intensity units; ``rms_relative`` = rms / rms(sample);
    ``max_relative`` = max |residual| / max(sample); ``n_samples``; ``bandwidth_deg`` of the
    kernel; ``coverage_deg`` = sample distance within which a node counts as covered;
    ``covered_solid_angle_sr`` = solid angle of covered nodes (of 4 pi).
    """

    rms: np.ndarray
    rms_relative: float
    max_relative: float
    n_samples: int
    bandwidth_deg: float
    coverage_deg: float
    covered_solid_angle_sr: float


# --- directions and angles -----------------------------------------------------------------


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise GoniometricError(f"{what} must have shape (N, 3), got {v.shape}")
    n = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
    bad = ~np.isfinite(n) | (n < 1e-12)
    if bad.any():
        raise GoniometricError(f"{what}: row {int(np.argmax(bad))} is zero or not finite")
    return v / n[:, None]


def angles_from_dir(dir_in_luminaire: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Type C angles of unit directions: ``gamma_deg`` in [0, 180], ``phi_deg`` in [0, 360)."""
    d = _unit(dir_in_luminaire, "dir_in_luminaire")
    return _gamma_of(d), _phi_of(d)


def _gamma_of(unit: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(-unit[:, 2], -1.0, 1.0)))


def _phi_of(unit: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(unit[:, 1], unit[:, 0])) % 360.0


def _cell(grid: np.ndarray, uniform: bool, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interval ``i`` (N,) of an ascending grid holding each x, in [0, len - 2], and the
    fraction (N, 1) of x across it, clipped to [0, 1]. A ``uniform`` grid is indexed by
    division (round-off can pick the neighbouring interval at a node, where the clipped
    fraction then gives the node's own value), any other by binary search."""
    if uniform:
        i = ((x - grid[0]) * (1.0 / (grid[1] - grid[0]))).astype(np.intp)
    else:
        i = np.searchsorted(grid, x, side="right") - 1
    np.clip(i, 0, grid.size - 2, out=i)
    lo = np.take(grid, i)
    t = (x - lo) / (np.take(grid, i + 1) - lo)
    np.clip(t, 0.0, 1.0, out=t)
    return i, t[:, None]


def _is_uniform(grid: np.ndarray) -> bool:
    step = np.diff(grid)
    return bool(step.size and np.all(np.abs(step - step[0]) <= 1e-9 * step[0]))


def dir_from_angles(gamma_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
    """Unit directions (..., 3) in the luminaire frame for type C angles in degrees."""
    g, p = np.broadcast_arrays(np.radians(gamma_deg), np.radians(phi_deg))
    return np.stack([np.sin(g) * np.cos(p), np.sin(g) * np.sin(p), -np.cos(g)], axis=-1)


def gamma_weights(gamma_deg: np.ndarray) -> np.ndarray:
    """Exact integrals of the linear hat functions on ``gamma_deg`` times sin(gamma) d gamma."""
    g = np.radians(np.asarray(gamma_deg, dtype=np.float64))
    w = np.zeros_like(g)
    a, b = g[:-1], g[1:]
    h = b - a
    w[:-1] += (h * np.cos(a) - np.sin(b) + np.sin(a)) / h
    w[1:] += (np.sin(b) - np.sin(a) - h * np.cos(b)) / h
    return w


def phi_weights(phi_deg: np.ndarray) -> np.ndarray:
    """Periodic trapezoid weights (radians) for a phi grid in [0, 360); 2 pi for one plane."""
    p = np.radians(np.asarray(phi_deg, dtype=np.float64))
    if p.size == 1:
        return np.array([2.0 * np.pi])
    gaps = np.diff(np.concatenate([p, [p[0] + 2.0 * np.pi]]))
    return 0.5 * (gaps + np.roll(gaps, 1))


def _zonal_gamma_weights(gamma_deg: np.ndarray) -> np.ndarray:
    """The IES zonal rule: each node owns the band between the midpoints to its neighbours."""
    g = np.radians(np.asarray(gamma_deg, dtype=np.float64))
    edges = np.concatenate([[g[0]], 0.5 * (g[1:] + g[:-1]), [g[-1]]])
    return np.cos(edges[:-1]) - np.cos(edges[1:])


def integrate_table(gamma_deg, phi_deg, values) -> FluxEstimate:
    """Integral over the sphere of a (Ngamma, Nphi, ...) table, zero outside its gamma range."""
    v = np.asarray(values, dtype=np.float64)
    wp = phi_weights(phi_deg)
    exact = np.einsum("i,j,ij...->...", gamma_weights(gamma_deg), wp, v)
    zonal = np.einsum("i,j,ij...->...", _zonal_gamma_weights(gamma_deg), wp, v)
    return FluxEstimate(value=np.asarray(exact), quadrature_error=np.abs(exact - zonal))


# --- the goniometric -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Goniometric:
    """RGB luminous intensity on a type C grid in the luminaire frame.

    Attributes
    ----------
    gamma_deg : float64 (Ng,), ascending, gamma_deg[0] = 0 and gamma_deg[-1] = 180
    phi_deg : float64 (Np,), ascending in [0, 360); a single plane means rotational symmetry
    rgb : float64 (Ng, Np, 3), >= 0, photo-radiance units x m^2 per channel
    nearest_sample_deg : float64 (Ng, Np) or None: angle from each node to the nearest
        sample it was fitted from (None for tables that were measured, not fitted)
    coverage_deg : nodes with ``nearest_sample_deg <= coverage_deg`` are ``covered``
    fit : FitReport or None
    pole_spread : max relative spread of the input rows at gamma = 0 and 180 over phi, which
        were replaced by their mean to keep the interpolant continuous at the poles
    """

    gamma_deg: np.ndarray
    phi_deg: np.ndarray
    rgb: np.ndarray
    nearest_sample_deg: np.ndarray | None = None
    coverage_deg: float | None = None
    fit: FitReport | None = None
    pole_spread: float = 0.0

    @classmethod
    def from_table(cls, gamma_deg, phi_deg, rgb_table, **extra) -> Goniometric:
        """Validate a table: ``rgb_table`` (Ng, Np, 3) or (Ng, Np) for grey; ``phi_deg`` may end
        with a 360 plane equal to the 0 plane, which is dropped."""
        g = np.asarray(gamma_deg, dtype=np.float64).ravel()
        p = np.asarray(phi_deg, dtype=np.float64).ravel()
        t = np.asarray(rgb_table, dtype=np.float64)
        if t.ndim == 2:
            t = np.repeat(t[:, :, None], 3, axis=2)
        if t.shape != (g.size, p.size, 3):
            raise GoniometricError(
                f"rgb_table shape {t.shape} does not match (len(gamma)={g.size}, "
                f"len(phi)={p.size}, 3)"
            )
        if g.size < 2 or abs(g[0]) > ANGLE_TOL_DEG or abs(g[-1] - 180.0) > ANGLE_TOL_DEG:
            raise GoniometricError(
                f"gamma_deg must run from 0 to 180 (got {g[:1]}..{g[-1:]}); pad a partial "
                "table explicitly (PhotometricTable.to_goniometric does)"
            )
        if np.any(np.diff(g) <= 0) or np.any(np.diff(p) <= 0):
            raise GoniometricError("gamma_deg and phi_deg must be strictly ascending")
        if p.size > 1 and abs(p[-1] - p[0] - 360.0) < ANGLE_TOL_DEG:
            p, t = p[:-1], t[:, :-1]
        if p[0] < -ANGLE_TOL_DEG or p[-1] >= 360.0 - ANGLE_TOL_DEG:
            raise GoniometricError(f"phi_deg must lie in [0, 360), got {p[0]}..{p[-1]}")
        if not np.all(np.isfinite(t)) or t.min() < 0:
            raise GoniometricError("rgb_table must be finite and non-negative")
        # Make the poles single-valued: average the gamma = 0 and 180 rows over phi
        t = t.copy()
        spread = 0.0
        for row in (0, -1):
            mean = t[row].mean(axis=0)
            dev = np.abs(t[row] - mean).max()
            spread = max(spread, float(dev / max(np.abs(mean).max(), 1e-300)))
            t[row] = mean
        if spread > 1e-6:
            log.warning(
                "pole rows vary over phi by %.3g (relative); replaced by their mean", spread
            )
        return cls(g, p, t, pole_spread=spread, **extra)

    @classmethod
    def from_samples(cls, dir_in_luminaire, rgb, weights=None, grid=2.5, **kw) -> Goniometric:
        """Fit to scattered samples; see :func:`fit_samples`."""
        return fit_samples(dir_in_luminaire, rgb, weights=weights, grid=grid, **kw)

    # Evaluate by bilinear interpolation, periodic in phi
    def intensity(self, dir_in_luminaire: np.ndarray) -> np.ndarray:
        """RGB intensity (N, 3) for directions (N, 3) in the luminaire frame (normalized here)."""
        return self._interp(self.rgb, dir_in_luminaire)

    def nearest_sample_deg_at(self, dir_in_luminaire: np.ndarray) -> np.ndarray | None:
        """Angle (N,) to the nearest fitted sample, interpolated from the nodes (None if the
        table was measured): where it exceeds ``coverage_deg`` the intensity is extrapolated."""
        if self.nearest_sample_deg is None:
            return None
        return self._interp(self.nearest_sample_deg[:, :, None], dir_in_luminaire)[:, 0]

    def _interp(self, table: np.ndarray, dir_in_luminaire: np.ndarray) -> np.ndarray:
        """Bilinear in (gamma, phi), periodic in phi; table (Ng, Np, C) -> (N, C)."""
        d = _unit(dir_in_luminaire, "dir_in_luminaire")
        i, t = _cell(self.gamma_deg, self._uniform[0], _gamma_of(d))
        n_phi = self.phi_deg.size
        flat = table.reshape(-1, table.shape[2])
        if n_phi == 1:
            return (1 - t) * np.take(flat, i, axis=0) + t * np.take(flat, i + 1, axis=0)
        p = self.phi_deg
        pe = self._phi_closed
        phi = _phi_of(d)
        phi = np.where(phi < p[0], phi + 360.0, phi)
        j, s = _cell(pe, self._uniform[1], phi)  # j <= n_phi - 1: pe has n_phi + 1 nodes
        j1 = j + 1
        j1[j1 == n_phi] = 0
        row0, row1 = i * n_phi, (i + 1) * n_phi
        v00, v01 = np.take(flat, row0 + j, axis=0), np.take(flat, row0 + j1, axis=0)
        v10, v11 = np.take(flat, row1 + j, axis=0), np.take(flat, row1 + j1, axis=0)
        return (1 - t) * ((1 - s) * v00 + s * v01) + t * ((1 - s) * v10 + s * v11)

    @functools.cached_property
    def _phi_closed(self) -> np.ndarray:
        """The phi grid with its first plane again at +360 degrees (the periodic seam)."""
        return np.concatenate([self.phi_deg, [self.phi_deg[0] + 360.0]])

    @functools.cached_property
    def _uniform(self) -> tuple[bool, bool]:
        """Whether the gamma grid and the closed phi grid are evenly spaced."""
        return _is_uniform(self.gamma_deg), _is_uniform(self._phi_closed)

    def intensity_world(self, dir_in_world: np.ndarray, luminaire_from_world) -> np.ndarray:
        """RGB intensity (N, 3) for world directions, given the 3x3 rotation whose rows are the
        luminaire axes in world."""
        r = check_rotation(luminaire_from_world)
        return self.intensity(np.asarray(dir_in_world, dtype=np.float64) @ r.T)

    def flux(self) -> FluxEstimate:
        """Total flux per channel (3,), intensity units x sr, with its quadrature error."""
        return integrate_table(self.gamma_deg, self.phi_deg, self.rgb)

    def luminous_flux(self) -> FluxEstimate:
        """Flux of the luminance Y (``LUMA_709``): lumens when the table is in candela."""
        f = self.flux()
        return FluxEstimate(float(f.value @ LUMA_709), float(f.quadrature_error @ LUMA_709))

    def luminance(self) -> np.ndarray:
        """Y table (Ng, Np) from the RGB table with ``LUMA_709``."""
        return self.rgb @ LUMA_709

    @property
    def covered(self) -> np.ndarray | None:
        """Boolean (Ng, Np): node lies within ``coverage_deg`` of a sample (None if measured)."""
        if self.nearest_sample_deg is None or self.coverage_deg is None:
            return None
        return self.nearest_sample_deg <= self.coverage_deg


def check_rotation(m) -> np.ndarray:
    """A 3x3 proper rotation, else GoniometricError."""
    r = np.asarray(m, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise GoniometricError(f"luminaire_from_world must be a finite 3x3 matrix, got {r.shape}")
    err = np.abs(r @ r.T - np.eye(3)).max()
    if err > 1e-6 or np.linalg.det(r) < 0:
        raise GoniometricError(
            f"luminaire_from_world is not a proper rotation (|R R^T - I| = {err:.2g}, "
            f"det = {np.linalg.det(r):.3f})"
        )
    return r


# --- fitting from scattered samples ----------------------------------------------------------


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
    d = _unit(dir_in_luminaire, "dir_in_luminaire")
    y = np.asarray(rgb, dtype=np.float64)
    n = d.shape[0]
    if y.shape != (n, 3) or not np.all(np.isfinite(y)):
        raise GoniometricError(f"rgb must be finite with shape ({n}, 3), got {y.shape}")
    if n < 3:
        raise GoniometricError(f"fit_samples needs at least 3 samples, got {n}")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if w.shape != (n,) or not np.all(np.isfinite(w)) or w.min() <= 0:
        raise GoniometricError("weights must be finite and positive, one per sample")
    gamma, phi = _grid(grid)
    step = float(np.max(np.diff(gamma))) if gamma.size > 1 else 5.0

    tree = cKDTree(d)
    # Sample spacing: median angle to the nearest other sample
    dd, _ = tree.query(d, k=2)
    spacing = float(np.degrees(np.median(2 * np.arcsin(np.clip(dd[:, 1] / 2, 0, 1)))))
    h = float(bandwidth_deg) if bandwidth_deg else max(1.5 * spacing, 0.5 * step)
    cov = float(coverage_deg) if coverage_deg else max(3.0 * spacing, step)

    # Query the k nearest samples of every node (poles once)
    nodes = dir_from_angles(gamma[:, None], phi[None, :]).reshape(-1, 3)
    kk = min(k, n)
    chord, idx = tree.query(nodes, k=kk)
    ang = 2 * np.arcsin(np.clip(chord / 2, 0, 1))  # radians, (M, kk)
    hr = np.radians(h)
    kern = w[idx] * np.exp(-(ang**2 - ang[:, :1] ** 2) / (2 * hr**2))
    vals = y[idx]  # (M, kk, 3)
    nw = np.einsum("mk,mkc->mc", kern, vals) / kern.sum(axis=1, keepdims=True)

    # Locally linear fit in the tangent plane of each node
    e1 = np.cross(nodes, np.array([0.0, 0.0, 1.0]))
    small = np.linalg.norm(e1, axis=1) < 1e-6
    e1[small] = np.array([1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(nodes, e1)
    nb = d[idx]  # (M, kk, 3)
    u = np.einsum("mkc,mc->mk", nb, e1)
    v = np.einsum("mkc,mc->mk", nb, e2)
    basis = np.stack([np.ones_like(u), u / hr, v / hr], axis=-1)  # (M, kk, 3)
    ata = np.einsum("mk,mka,mkb->mab", kern, basis, basis)
    atb = np.einsum("mk,mka,mkc->mac", kern, basis, vals)
    cond = np.linalg.cond(ata)
    ok = np.isfinite(cond) & (cond < 1e4) & (ang[:, 0] <= np.radians(cov))
    ll = nw.copy()
    if ok.any():
        sol = np.linalg.solve(ata[ok], atb[ok])[:, 0, :]
        lo, hi = vals[ok].min(axis=1), vals[ok].max(axis=1)
        ll[ok] = np.clip(sol, lo, hi)
    table = np.maximum(ll, 0.0).reshape(gamma.size, phi.size, 3)
    nearest = np.degrees(ang[:, 0]).reshape(gamma.size, phi.size)
    nearest[0, :] = nearest[0].min()
    nearest[-1, :] = nearest[-1].min()

    gonio = Goniometric.from_table(gamma, phi, table, nearest_sample_deg=nearest, coverage_deg=cov)
    # Residual of the interpolated table at the samples
    res = gonio.intensity(d) - y
    rms = np.sqrt(np.average(res**2, axis=0, weights=w))
    scale = float(np.sqrt(np.average(np.sum(y**2, axis=1), weights=w) / 3.0))
    covered_sr = float(
        integrate_table(gamma, gonio.phi_deg, (gonio.nearest_sample_deg <= cov) * 1.0).value
    )
    report = FitReport(
        rms=rms,
        rms_relative=float(np.sqrt(np.mean(rms**2)) / max(scale, 1e-300)),
        max_relative=float(np.abs(res).max() / max(np.abs(y).max(), 1e-300)),
        n_samples=n,
        bandwidth_deg=h,
        coverage_deg=cov,
        covered_solid_angle_sr=covered_sr,
    )
    log.info(
        "fitted goniometric to %d samples: rms %.3g relative, covered %.2f sr",
        n,
        report.rms_relative,
        covered_sr,
    )
    return dataclasses.replace(gonio, fit=report)


def frame_from_samples(
    dir_in_world: np.ndarray,
    weights: np.ndarray | None = None,
    x_hint: np.ndarray | None = None,
    min_resultant: float = 0.05,
) -> np.ndarray:
    """A luminaire frame whose nadir (gamma = 0) is the samples' mean direction (beam axis).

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
    d = _unit(dir_in_world, "dir_in_world")
    w = np.ones(d.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if w.shape != (d.shape[0],) or not np.all(np.isfinite(w)) or w.min() < 0 or w.sum() <= 0:
        raise GoniometricError("weights must be finite, non-negative, one per direction")
    m = (w[:, None] * d).sum(axis=0)
    rbar = float(np.linalg.norm(m) / w.sum())
    if rbar < min_resultant:
        raise GoniometricError(
            f"sample directions have no dominant axis (mean resultant length {rbar:.3g} < "
            f"{min_resultant}); pass an explicit frame"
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


# --- scalar photometric tables (IES / EULUMDAT) --------------------------------------------


@dataclasses.dataclass(eq=False)
class PhotometricTable:
    """A scalar candela table as stored in a photometric file, symmetry not yet expanded.

    Attributes
    ----------
    gamma_deg : float64 (Ng,), type C vertical angles from nadir, ascending
    phi_deg : float64 (Np,), C-plane angles, ascending, covering the range of ``symmetry``
    candela : float64 (Ng, Np), cd, all multipliers applied
    symmetry : "rotational" (one plane), "quadrant" (0..90), "bilateral_0_180" (0..180),
        "bilateral_90_270" (90..270) or "full" (0..<360, a trailing 360 plane allowed)
    declared_lumens : lamp lumens the file declares (None for absolute photometry)
    keywords : file keywords / header fields, in file order
    metadata : format details (version, units, dimensions, factors, lamp sets, tilt, ...)
    """

    gamma_deg: np.ndarray
    phi_deg: np.ndarray
    candela: np.ndarray
    symmetry: Symmetry
    declared_lumens: float | None = None
    keywords: dict[str, str] = dataclasses.field(default_factory=dict)
    metadata: dict = dataclasses.field(default_factory=dict)

    def expanded(self) -> tuple[np.ndarray, np.ndarray]:
        """(phi_deg in [0, 360), candela (Ng, Np_full)) with the symmetry unfolded."""
        p, c = self.phi_deg, self.candela
        if self.symmetry == "rotational":
            return np.array([0.0]), c[:, :1]
        if self.symmetry == "full":
            keep = p < 360.0 - ANGLE_TOL_DEG
            return p[keep], c[:, keep]
        # Mirror the stored half: quadrant 0..90 -> 0..180 -> 0..360; bilateral 0..180 at the
        # 0-180 plane (phi -> 360 - phi); bilateral 90..270 at the 90-270 plane (180 - phi)
        if self.symmetry == "quadrant":
            p, c = np.concatenate([p, 180.0 - p[-2::-1]]), np.hstack([c, c[:, -2::-1]])
        p, c = _mirror(p, c, 180.0 if self.symmetry == "bilateral_90_270" else 360.0)
        order = np.argsort(p % 360.0)
        return (p % 360.0)[order], c[:, order]

    def luminous_flux(self) -> FluxEstimate:
        """Total lumens of the candela table (zero outside its gamma range) and the error."""
        p, c = self.expanded()
        est = integrate_table(self.gamma_deg, p, c)
        return FluxEstimate(float(est.value), float(est.quadrature_error))

    def to_goniometric(self, rgb_ratio=None, units_per_candela: float | None = None) -> Goniometric:
        """The table as a Goniometric: gamma padded with zeros to [0, 180], symmetry unfolded,
        candela x ``units_per_candela`` x ``rgb_ratio`` per channel. Defaults come from the
        ``_RELIGHT_RGB`` / ``_RELIGHT_UNITS`` keywords ``write_ies`` stores, else 1 and (1,1,1).
        """
        if rgb_ratio is None:
            rgb_ratio = _floats(self.keywords.get("_RELIGHT_RGB"), 3) or (1.0, 1.0, 1.0)
        if units_per_candela is None:
            units_per_candela = (_floats(self.keywords.get("_RELIGHT_UNITS"), 1) or (1.0,))[0]
        p, c = self.expanded()
        g = self.gamma_deg.copy()
        if g[0] > ANGLE_TOL_DEG:
            g = np.concatenate([[0.0, max(g[0] - POLE_PAD_DEG, g[0] / 2)], g])
            c = np.vstack([np.zeros((2, c.shape[1])), c])
        if g[-1] < 180.0 - ANGLE_TOL_DEG:
            g = np.concatenate([g, [min(g[-1] + POLE_PAD_DEG, (g[-1] + 180) / 2), 180.0]])
            c = np.vstack([c, np.zeros((2, c.shape[1]))])
        rgb = c[:, :, None] * float(units_per_candela) * np.asarray(rgb_ratio, dtype=np.float64)
        return Goniometric.from_table(g, p, rgb)


def _mirror(p, c, axis2):
    """Append the planes ``axis2 - phi`` of the interior planes of a half table (the end planes
    lie on the mirror axis and are not duplicated)."""
    return np.concatenate([p, axis2 - p[1:-1]]), np.hstack([c, c[:, 1:-1]])


def _floats(text: str | None, n: int) -> tuple[float, ...] | None:
    if not text:
        return None
    try:
        vals = tuple(float(t) for t in text.replace(",", " ").split()[:n])
    except ValueError:
        return None
    return vals if len(vals) == n else None
