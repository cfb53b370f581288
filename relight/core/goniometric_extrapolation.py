"""A goniometric over the whole sphere from samples that cover part of it, with a stated prior.

Inverse radiosity (Grosch, Mueller and Kresse 2003, section 2.3) measures the light only in the
directions of patches the photographs show. :func:`extrapolate` fits the table to the samples
(:func:`relight.core.goniometric_fit.fit_samples`) and labels every node
(``Goniometric.label``, :data:`relight.core.goniometric.COVERAGE_LABELS`):

``measured``  within ``coverage_deg`` of a sample: the samples' own fit
``symmetry``  not, but within ``coverage_deg`` of a sample's image under the luminaire's
              symmetry, which :func:`relight.core.goniometric_symmetry.detect_symmetry`
              found and tested: the fit of the samples and their images
``assumed``   neither: the prior's value

The priors (``prior``):

==================  ========================================================================
``symmetry``        fill by the detected symmetry; an assumed node holds the level of its
                    nearest samples and images (a bare bulb keeps shining where no patch was
                    seen)
``symmetry_taper``  fill by the detected symmetry; assumed nodes fade linearly to 0 over
                    ``taper_deg`` beyond the coverage (a downlight's dark ceiling)
``taper``           no symmetry test or fill; the fade alone (the inversion's old default)
==================  ========================================================================

Every node carries a standard error (``Goniometric.rgb_stderr``): the kernel fit of the
samples' stated errors, and for assumed nodes in quadrature the larger of the held level and
the brightest samples' (99th percentile) times ``min(1, beyond / error_growth_deg)``,
``beyond`` being the angle past the coverage: the uncertainty grows with the distance to the
nearest sample or image until the direction may be anything from dark to as bright as the
brightest direction seen (a roadway optic peaks just beyond where a room samples it).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from relight.core.goniometric import COVERAGE_LABELS, Goniometric, integrate_table
from relight.core.goniometric_fit import fit_samples
from relight.core.goniometric_symmetry import (
    SymmetryReport,
    detect_symmetry,
    symmetric_images,
)

Prior = Literal["symmetry", "symmetry_taper", "taper"]
PRIORS: tuple[str, ...] = ("symmetry", "symmetry_taper", "taper")


@dataclasses.dataclass(frozen=True)
class Extrapolation:
    """How a fitted table was extended: the ``prior``, the symmetry test (None for ``taper``),
    and the parameters ``taper_deg``, ``error_growth_deg``."""

    prior: str
    symmetry: SymmetryReport | None
    taper_deg: float
    error_growth_deg: float

    def to_json(self, gonio: Goniometric) -> dict:
        """The block ``light.json`` carries: the prior, the symmetry test, the solid angle of
        each label and the per-direction labels and relative errors of the table."""
        return {
            "prior": self.prior,
            "taper_deg": self.taper_deg,
            "error_growth_deg": self.error_growth_deg,
            "symmetry": None if self.symmetry is None else self.symmetry.to_json(),
            "solid_angle_sr": label_solid_angles(gonio),
            "directions": direction_labels(gonio),
        }


def label_solid_angles(gonio: Goniometric) -> dict[str, float]:
    """Solid angle (sr, of 4 pi) of the table's nodes of each label."""
    if gonio.label is None:
        return {"measured": 4.0 * np.pi}
    return {
        name: float(integrate_table(gonio.gamma_deg, gonio.phi_deg, (gonio.label == k) * 1.0).value)
        for k, name in enumerate(COVERAGE_LABELS)
    }


def label_rows(gonio: Goniometric) -> list[str]:
    """One string per C plane (phi), one letter per gamma node: M measured, S by symmetry,
    A assumed (all M for a measured table)."""
    lab = np.zeros(gonio.rgb.shape[:2], np.int8) if gonio.label is None else gonio.label
    letters = np.array([n[0].upper() for n in COVERAGE_LABELS])
    return ["".join(letters[lab[:, j]]) for j in range(lab.shape[1])]


def direction_labels(gonio: Goniometric) -> dict:
    """The table's grid, its labels (:func:`label_rows`) and each node's relative standard
    error of the luminance Y (rounded to 4 digits; None where the node is dark)."""
    rel = None
    if gonio.rgb_stderr is not None:
        y = gonio.luminance()
        sy = np.sqrt((gonio.rgb_stderr**2) @ np.array([0.2126, 0.7152, 0.0722]) ** 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(y > 1e-12 * max(float(y.max()), 1e-300), sy / y, np.nan)
        rel = [[None if not np.isfinite(v) else round(float(v), 4) for v in col] for col in r.T]
    return {
        "gamma_deg": [float(v) for v in gonio.gamma_deg],
        "phi_deg": [float(v) for v in gonio.phi_deg],
        "labels_per_phi": label_rows(gonio),
        "legend": {n[0].upper(): n for n in COVERAGE_LABELS},
        "relative_stderr_Y_per_phi": rel,
    }


def extrapolate(
    dir_in_world: np.ndarray,
    rgb: np.ndarray,
    stderr: np.ndarray,
    luminaire_from_world: np.ndarray,
    prior: str = "symmetry",
    *,
    taper_deg: float = 20.0,
    error_growth_deg: float = 30.0,
    grid: float = 2.5,
    frames: dict[str, np.ndarray] | None = None,
) -> tuple[Goniometric, np.ndarray, Extrapolation]:
    """The labelled table of intensity samples under a prior (module docstring).

    Parameters
    ----------
    dir_in_world, rgb, stderr : float (N, 3): sample directions from the light, intensities
        and their standard errors (> 0), photo units x m^2
    luminaire_from_world : the starting frame (rows the luminaire axes in world), e.g.
        :func:`relight.core.goniometric_fit.beam_aligned_luminaire_from_world`
    prior : one of :data:`PRIORS`
    taper_deg : fade length of the ``*taper`` priors, degrees beyond the coverage (> 0)
    error_growth_deg : an assumed node's error reaches its held value this far beyond, deg
    grid : the table's step, degrees
    frames : an earlier symmetry detection's frames, reused without refinement

    Returns
    -------
    (goniometric with ``label`` and ``rgb_stderr``, its ``luminaire_from_world`` (the
    symmetry's refined frame), :class:`Extrapolation`)
    """
    if prior not in PRIORS:
        raise ValueError(f"extrapolation prior must be one of {PRIORS}, got {prior!r}")
    y = np.asarray(rgb, dtype=np.float64)
    s = np.asarray(stderr, dtype=np.float64)
    frame = np.asarray(luminaire_from_world, dtype=np.float64)
    report = None
    if prior != "taper":
        report = detect_symmetry(dir_in_world, y @ _LUMA, _luma_err(s), frame, frames=frames)
        frame = report.luminaire_from_world
    d = np.asarray(dir_in_world, dtype=np.float64) @ frame.T
    gonio = _filled(d, y, s, "none" if report is None else report.symmetry, prior, taper_deg,
                    error_growth_deg, grid)  # fmt: skip
    return gonio, frame, Extrapolation(prior, report, float(taper_deg), float(error_growth_deg))


_LUMA = np.array([0.2126, 0.7152, 0.0722])


def _luma_err(s: np.ndarray) -> np.ndarray:
    return np.maximum(np.sqrt((s**2) @ _LUMA**2), 1e-30)


def _filled(d, y, s, symmetry, prior, taper_deg, growth_deg, grid) -> Goniometric:
    """Steps of :func:`extrapolate` in the luminaire frame: the samples' fit, their images'
    fit, the labels, the prior's values and every node's error."""
    plain = fit_samples(d, y, grid=grid)
    h, cov = plain.fit.bandwidth_deg, plain.coverage_deg
    s_floor = np.maximum(s, 1e-30)
    if symmetry == "none":
        images = plain
        sig = fit_samples(d, s_floor, grid=grid, bandwidth_deg=h, coverage_deg=cov)
    else:
        di, idx = symmetric_images(d, symmetry, rotation_step_deg=max(h, 1.0))
        images = fit_samples(di, y[idx], grid=grid, bandwidth_deg=h, coverage_deg=cov)
        sig = fit_samples(di, s_floor[idx], grid=grid, bandwidth_deg=h, coverage_deg=cov)
    measured = plain.nearest_sample_deg <= cov
    by_symmetry = ~measured & (images.nearest_sample_deg <= cov)
    label = np.where(measured, 0, np.where(by_symmetry, 1, 2)).astype(np.int8)
    held = np.where(measured[:, :, None], plain.rgb, images.rgb)
    beyond = np.maximum(images.nearest_sample_deg - cov, 0.0)
    value = held
    if prior in ("taper", "symmetry_taper"):
        value = held * np.clip(1.0 - beyond / max(taper_deg, 1e-9), 0.0, 1.0)[:, :, None]
    growth = np.clip(beyond / max(growth_deg, 1e-9), 0.0, 1.0)[:, :, None]
    level = np.maximum(held, np.percentile(y, 99, axis=0))  # as bright as the brightest seen
    stderr = np.sqrt(sig.rgb**2 + (level * growth) ** 2)
    table = Goniometric.from_table(
        plain.gamma_deg, plain.phi_deg, value, nearest_sample_deg=plain.nearest_sample_deg,
        coverage_deg=cov, fit=plain.fit, label=label, rgb_stderr=stderr,
    )  # fmt: skip
    return table
