"""Maximum-likelihood light position from the annotated shadow pixels, fitted in the image.

Grosch, Müller, Kresse 2003 (section 2.4) intersect 3D shadow lines and shadow planes
(:mod:`relight.light.shadow_fit`, which weighs each by one isotropic 3D noise: the annotation's
pixel
noise × depth / focal / cos(incidence), an upper bound that holds along the view only). The
annotation's noise lives in the image, ``noise_px`` per pixel coordinate; this module fits the
light position ``x`` to the annotated pixels themselves, each weighed by its true (direction-
dependent) sensitivity:

* shadow line (vertex ``v``, annotated pixel ``p``, the receiving surface's plane through
  ``s`` with normal ``n``): the ray from ``x`` through ``v`` meets that plane at ``c(x)``; the
  residual is ``project(c(x)) - p``, two values;
* shadow plane (occluding edge ``a``-``b``, annotated pixels ``p_j`` on receiving planes
  ``(s_j, n_j)``): the plane through ``a``, ``b`` and ``x`` meets receiving plane ``j`` in a 3D
  line; the residual is the signed distance of ``p_j`` from that line's image (its tangent
  where it passes the pixel's surface point, exact for a pinhole), one value per pixel.

``χ²(x) = Σ r² / noise_px²`` is minimised by Levenberg-Marquardt from a start (the 3D fit), the
Jacobian by central differences (``DIFF_STEP_M``). The covariance is ``s0² noise_px² (JᵀJ)⁻¹``,
``s0² = max(χ²/dof, 1)`` (dof = residuals - 3; 1 without redundancy): the Cramér-Rao bound of
the linearised model at the stated noise, inflated when the residuals show more. A receiving
surface is the plane of the polygon the annotated pixel's ray meets (beyond the occluder for a
shadow corner hidden behind it): exact for the bundle's planar polygons.

Measured (annotation-noise Monte Carlo, 200 × 0.5 px, ``bench/reconstruct.py --light``), RMS
position error of the 3D fit -> this fit: example room 12.6 -> 9.7 cm, demo-room 9.7 -> 8.1,
asym-room 4.1 -> 3.8, small-room 21.7 -> 19.1; mean squared Mahalanobis error 1.1-1.4 -> 2.2-2.6
(3 for an honest covariance, less by the floor s0² >= 1): the 3D fit's std is ~1.5× too large.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from relight.core.cameras import ViewCamera

DIFF_STEP_M = 1e-5
"""Central-difference step of the Jacobian, metres (residuals are smooth in x)."""
MAX_ITERATIONS = 100
STEP_TOL_M = 1e-8
CHI2_RTOL = 1e-10
"""Levenberg-Marquardt stops on a step below ``STEP_TOL_M`` metres or a relative decrease of χ²
below this."""
TANGENT_M = 1e-2
"""Half-length of the shadow line's piece projected to get its image tangent, metres."""
MIN_SINE = 1e-9
"""Planes and rays closer to parallel than this (sine of their angle) meet nowhere useful."""
OUTLIER_SIGMA = 3.5
"""A residual beyond this × ``noise_px`` is reported (probability 5e-4 per value)."""
MIN_RCOND = 1e-12
"""Smallest reciprocal condition number of JᵀJ: below it a direction is not determined."""


class ImageFitError(ValueError):
    """The image-space fit is undefined at the start or ill-conditioned (the message says why)."""


@dataclass(frozen=True, eq=False)
class ImageShadowLine:
    """A shadow corner: the light, ``vertex`` and the shadow at ``pixel`` are collinear.

    camera : the view of the annotation
    pixel : float (2,), the annotated pixel (continuous pixel coordinates)
    vertex : float (3,), world metres, the occluding vertex
    surface_point, surface_normal : float (3,), the receiving surface's plane (metres, unit)
    """

    camera: ViewCamera
    pixel: np.ndarray
    vertex: np.ndarray
    surface_point: np.ndarray
    surface_normal: np.ndarray


@dataclass(frozen=True, eq=False)
class ImageShadowPlane:
    """A shadow edge: the light lies in the plane of ``edge`` and the shadow at ``pixels``.

    camera : the view of the annotation
    pixels : float (k, 2), annotated pixels on the shadow edge
    edge : float (2, 3), world metres, the occluding edge's endpoints
    surface_points, surface_normals : float (k, 3), each pixel's receiving plane
    """

    camera: ViewCamera
    pixels: np.ndarray
    edge: np.ndarray
    surface_points: np.ndarray
    surface_normals: np.ndarray


@dataclass(frozen=True, eq=False)
class ImageFit:
    """The light position fitted to the annotated pixels.

    position : float (3,), world metres
    covariance : float (3, 3), m², ``s0² noise_px² (JᵀJ)⁻¹``
    chi2 : Σ r² / noise_px² at ``position``; dof : residuals - 3; s0_sq : max(chi2/dof, 1)
    line_residuals_px : float (lines, 2); plane_residuals_px : [float (k,)] per plane
    iterations : Levenberg-Marquardt steps taken; converged : it stopped on a small step
    """

    position: np.ndarray
    covariance: np.ndarray
    chi2: float
    dof: int
    s0_sq: float
    noise_px: float
    line_residuals_px: np.ndarray
    plane_residuals_px: list[np.ndarray]
    iterations: int
    converged: bool
    warnings: tuple[str, ...] = field(default=())

    @property
    def std_m(self) -> np.ndarray:
        """1-sigma uncertainty of each coordinate, metres, (3,)."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    @property
    def rms_px(self) -> float:
        """RMS residual over every residual value, pixels."""
        r = np.concatenate([self.line_residuals_px.ravel(), *self.plane_residuals_px])
        return float(np.sqrt(np.mean(r**2))) if len(r) else math.nan

    def to_json(self) -> dict:
        """The ``image_fit`` block of ``light_position.json`` (plain JSON types)."""
        return {
            "position": [float(c) for c in self.position],
            "std_m": [float(s) for s in self.std_m],
            "covariance_m2": [[float(c) for c in row] for row in self.covariance],
            "chi2": float(self.chi2),
            "dof": int(self.dof),
            "s0_sq": float(self.s0_sq),
            "noise_px": float(self.noise_px),
            "rms_px": float(self.rms_px),
            "residuals_px": {
                "lines": [[float(c) for c in r] for r in self.line_residuals_px],
                "planes": [[float(c) for c in r] for r in self.plane_residuals_px],
            },
            "iterations": int(self.iterations),
            "converged": bool(self.converged),
            "warnings": list(self.warnings),
        }


def _line_residual(c: ImageShadowLine, x: np.ndarray) -> np.ndarray:
    """Predicted minus annotated pixel (2,) of a shadow corner for light x (NaN: undefined)."""
    d = c.vertex - x
    den = float(c.surface_normal @ d)
    if abs(den) <= MIN_SINE * float(np.linalg.norm(d)):
        return np.full(2, np.nan)
    corner = x + (float(c.surface_normal @ (c.surface_point - x)) / den) * d
    px, depth = c.camera.project(corner[None])
    return px[0] - c.pixel if depth[0] > 0 else np.full(2, np.nan)


def _edge_images(c: ImageShadowPlane, x: np.ndarray) -> np.ndarray:
    """Per annotated pixel, the image of the shadow edge light x casts on its receiving plane
    near it: (k, 2, 2) a point and the unit normal of that image line, pixels (NaN: none)."""
    a, b = c.edge
    n = np.cross(b - a, x - a)
    size = float(np.linalg.norm(b - a) * np.linalg.norm(x - a))
    out = np.full((len(c.pixels), 2, 2), np.nan)
    if float(np.linalg.norm(n)) <= MIN_SINE * size:
        return out  # x on the edge's line: no plane
    n /= np.linalg.norm(n)
    for j, (s, m) in enumerate(zip(c.surface_points, c.surface_normals, strict=True)):
        d = np.cross(n, m)
        if float(np.linalg.norm(d)) <= MIN_SINE:
            continue  # shadow plane parallel to the receiving plane
        d /= np.linalg.norm(d)
        # The point of the shadow line nearest the pixel's surface point, and the line's image
        q = np.linalg.solve(np.array([n, m, d]), np.array([n @ a, m @ s, d @ s]))
        ends, depth = c.camera.project(np.array([q - TANGENT_M * d, q + TANGENT_M * d]))
        t = ends[1] - ends[0]
        if not (np.all(depth > 0) and float(np.linalg.norm(t)) > 0):
            continue
        t /= np.linalg.norm(t)
        out[j] = [0.5 * (ends[0] + ends[1]), [-t[1], t[0]]]
    return out


def _plane_residuals(c: ImageShadowPlane, x: np.ndarray) -> np.ndarray:
    """Signed pixel distances (k,) of the annotated pixels from the image of the shadow edge
    that light x casts on their receiving planes (NaN: undefined)."""
    line = _edge_images(c, x)
    return np.einsum("ki,ki->k", line[:, 1], c.pixels - line[:, 0])


def predicted_pixels(
    lines: list[ImageShadowLine], planes: list[ImageShadowPlane], x: np.ndarray
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The pixels light x predicts: each shadow corner's (lines, 2), and each shadow-edge
    pixel moved perpendicularly onto the edge's image ([(k, 2)] per plane). The annotations
    without noise, when x is the true light."""
    corners = np.array([c.pixel + _line_residual(c, x) for c in lines]).reshape(-1, 2)
    onto = []
    for c in planes:
        line = _edge_images(c, x)
        dist = np.einsum("ki,ki->k", line[:, 1], c.pixels - line[:, 0])
        onto.append(c.pixels - dist[:, None] * line[:, 1])
    return corners, onto


def residuals_px(
    lines: list[ImageShadowLine], planes: list[ImageShadowPlane], x: np.ndarray
) -> np.ndarray:
    """Every residual at light x, pixels: lines' (u, v) pairs, then planes' distances."""
    parts = [_line_residual(c, x) for c in lines] + [_plane_residuals(c, x) for c in planes]
    return np.concatenate(parts) if parts else np.zeros(0)


def _jacobian(lines, planes, x: np.ndarray) -> np.ndarray:
    """d residuals / d x (m, 3), pixels per metre, central differences."""
    cols = []
    for e in np.eye(3) * DIFF_STEP_M:
        cols.append(residuals_px(lines, planes, x + e) - residuals_px(lines, planes, x - e))
    return np.stack(cols, axis=1) / (2 * DIFF_STEP_M)


def _check(lines, planes, noise_px: float, start) -> np.ndarray:
    if not (math.isfinite(noise_px) and noise_px > 0):
        raise ImageFitError(f"noise_px must be finite and > 0 pixels, got {noise_px}")
    x = np.asarray(start, dtype=np.float64).reshape(-1)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise ImageFitError(f"start must be 3 finite metres, got {x.tolist()}")
    m = 2 * len(lines) + sum(len(c.pixels) for c in planes)
    if m < 3:
        raise ImageFitError(f"{m} annotated pixel residual(s): at least 3 are needed")
    r = residuals_px(lines, planes, x)
    if not np.all(np.isfinite(r)):
        bad = np.flatnonzero(~np.isfinite(r)).tolist()
        raise ImageFitError(
            f"residuals {bad} are undefined at the start {np.round(x, 4).tolist()} m (a ray "
            "parallel to its receiving surface, or a shadow behind the camera)"
        )
    return x


def fit_in_image(
    lines: list[ImageShadowLine],
    planes: list[ImageShadowPlane],
    noise_px: float,
    start: np.ndarray,
) -> ImageFit:
    """The light position of least ``χ²`` over the annotated pixels (module docstring).

    Raises
    ------
    ImageFitError
        Fewer than 3 residuals, residuals undefined at the start, bad ``noise_px``, or a
        ``JᵀJ`` so ill-conditioned at the minimum that a direction is not determined.
    """
    x = _check(lines, planes, noise_px, start)
    r = residuals_px(lines, planes, x)
    chi, lam, converged, steps = float(r @ r), 1e-3, False, 0
    J = _jacobian(lines, planes, x)
    for steps in range(1, MAX_ITERATIONS + 1):  # noqa: B007 (reported)
        H, g = J.T @ J, J.T @ r
        step = -np.linalg.solve(H + lam * np.diag(np.diag(H)) + 1e-300 * np.eye(3), g)
        r_new = residuals_px(lines, planes, x + step)
        chi_new = float(r_new @ r_new) if np.all(np.isfinite(r_new)) else math.inf
        if chi_new <= chi:
            settled = chi - chi_new <= CHI2_RTOL * chi or np.linalg.norm(step) <= STEP_TOL_M
            x, r, chi, lam = x + step, r_new, chi_new, max(lam / 10, 1e-9)
            J = _jacobian(lines, planes, x)
            if settled:
                converged = True
                break
        else:
            lam *= 10
            if lam > 1e12:  # no step downhill: at the minimum to numerical precision
                converged = True
                break
    H = J.T @ J
    w = np.linalg.eigvalsh(H)
    if w[0] <= MIN_RCOND * max(w[-1], 1e-300):
        weak = np.linalg.eigh(H)[1][:, 0]
        raise ImageFitError(
            f"the annotated pixels do not determine the light along "
            f"{np.round(weak, 4).tolist()} at {np.round(x, 4).tolist()} m"
        )
    m = len(r)
    dof = m - 3
    chi2 = chi / noise_px**2
    s0_sq = max(chi2 / dof, 1.0) if dof > 0 else 1.0
    covariance = s0_sq * noise_px**2 * np.linalg.inv(H)
    warnings = []
    if dof <= 0:
        warnings.append("no redundancy: the covariance assumes the stated annotation noise")
    if not converged:
        warnings.append(f"Levenberg-Marquardt did not settle in {MAX_ITERATIONS} iterations")
    n_l = 2 * len(lines)
    far = np.flatnonzero(np.abs(r) > OUTLIER_SIGMA * noise_px)
    if len(far):
        which = ", ".join(
            f"line {k // 2}" if k < n_l else f"plane pixel {k - n_l}" for k in np.unique(far)
        )
        warnings.append(
            f"residuals beyond {OUTLIER_SIGMA:g} × {noise_px:g} px ({which}, up to "
            f"{np.abs(r).max():.2f} px): the annotation noise is larger than stated, or a "
            "correspondence is wrong"
        )
    splits = np.cumsum([len(c.pixels) for c in planes])[:-1] if planes else []
    return ImageFit(
        position=x,
        covariance=0.5 * (covariance + covariance.T),
        chi2=chi2,
        dof=dof,
        s0_sq=s0_sq,
        noise_px=noise_px,
        line_residuals_px=r[:n_l].reshape(-1, 2),
        plane_residuals_px=[np.asarray(p) for p in np.split(r[n_l:], splits)] if planes else [],
        iterations=steps,
        converged=converged,
        warnings=tuple(warnings),
    )
