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

so ``dir_in_luminaire = (sin g cos p, sin g sin p, -cos g)``. The luminaire's orientation is
a 3x3 rotation ``luminaire_from_world`` whose rows are the luminaire x, y, z axes in world
coordinates (``dir_in_luminaire = luminaire_from_world @ dir_in_world``);
:func:`relight.core.goniometric_fit.beam_aligned_luminaire_from_world` picks one with the
beam axis at nadir (z row = -beam axis).

Units: intensity per RGB channel in photo-radiance units x m^2 (the bundle's convention: a
diffuse patch of albedo rho at distance r, lit at angle theta, shows
``L = rho/pi * I cos(theta) / r^2``). Flux is intensity x steradian. Luminance ``Y`` of linear
RGB uses the Rec. 709 / sRGB weights ``LUMA_709``.

=============================================  ==================================================
``Goniometric``                                the table: ``intensity``, ``intensity_world``,
                                               ``flux`` (per channel), ``luminous_flux`` (Y)
``Goniometric.from_table``                     from a gridded table
:mod:`relight.core.goniometric_fit`            from scattered samples, as inverse radiosity
                                               gives them (``fit_samples``), and a luminaire
                                               orientation from sample directions
:mod:`relight.core.photometry`                 a scalar candela table as read from IES /
                                               EULUMDAT files (``PhotometricTable``)
=============================================  ==================================================
"""

from __future__ import annotations

import dataclasses
import functools
import logging

import numpy as np

log = logging.getLogger(__name__)

LUMA_709 = np.array([0.2126, 0.7152, 0.0722])
"""Weights of linear Rec. 709 RGB giving luminance Y."""

ANGLE_TOL_DEG = 1e-6
COVERAGE_LABELS = ("measured", "symmetry", "assumed")
"""How a fitted table's node is known: near a sample, near a sample's image under the
luminaire's detected symmetry, or by the stated extrapolation prior alone."""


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


def unit_directions(v: np.ndarray, what: str) -> np.ndarray:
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
    d = unit_directions(dir_in_luminaire, "dir_in_luminaire")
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


def integrate_table(gamma_deg: np.ndarray, phi_deg: np.ndarray, values: np.ndarray) -> FluxEstimate:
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
    label : int8 (Ng, Np) or None: how each node's value is known, an index into
        ``COVERAGE_LABELS`` (measured, by symmetry, assumed); None for measured tables
    rgb_stderr : float64 (Ng, Np, 3) or None: each node's standard error, intensity units
    """

    gamma_deg: np.ndarray
    phi_deg: np.ndarray
    rgb: np.ndarray
    nearest_sample_deg: np.ndarray | None = None
    coverage_deg: float | None = None
    fit: FitReport | None = None
    pole_spread: float = 0.0
    label: np.ndarray | None = None
    rgb_stderr: np.ndarray | None = None

    @classmethod
    def from_table(
        cls, gamma_deg: np.ndarray, phi_deg: np.ndarray, rgb_table: np.ndarray, **extra: object
    ) -> Goniometric:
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
        d = unit_directions(dir_in_luminaire, "dir_in_luminaire")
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

    def intensity_world(
        self, dir_in_world: np.ndarray, luminaire_from_world: np.ndarray
    ) -> np.ndarray:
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


def check_rotation(m: np.ndarray) -> np.ndarray:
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
