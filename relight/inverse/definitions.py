"""The inversion's vocabulary: its options, its result types, its error, the thresholds shared.

:class:`InverseOptions` (the parameters of :func:`relight.inverse.inversion.reconstruct`, tabled
in that module's docstring), :class:`LightGeometry` (the light's geometric term at every patch,
from :func:`relight.inverse.light_geometry.light_geometry`), :class:`InversionInputs` (the
measurements and the lit patches every step reads), :class:`Reconstruction` (what the
inversion recovers) and :class:`ClampCounter` (its count of non-physical intermediates). They
live apart from the steps so that the light geometry, the propagation, the joint refinement
and the outer loop share one definition of each without importing one another.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from relight.core.goniometric import Goniometric
from relight.core.goniometric_extrapolation import Extrapolation

MIN_G = 1e-12
"""Geometric terms (1/m^2) below this count as unlit."""
MAD_TO_SIGMA = 1.4826
"""Median absolute deviation -> standard deviation of a Gaussian."""


class InverseRadiosityError(ValueError):
    """The inversion cannot start (says which polygon or input and why)."""


@dataclasses.dataclass(frozen=True)
class InverseOptions:
    """Parameters of :func:`relight.inverse.inversion.reconstruct` (see that module's table)."""

    min_lit_fraction: float = 0.5
    full_lit_fraction: float = 0.9
    min_sample_share: float = 0.05
    min_direct_share: float = 0.1
    max_reflectance: float = 0.98
    joint: bool = True
    joint_neighbours: int = 8
    outer_iterations: int = 4
    unseen_reflectance: str | float = 0.7
    extrapolation: str = "taper"
    extrapolation_taper_deg: float = 20.0
    extrapolation_error_growth_deg: float = 30.0
    fill_uncertainty: float = 0.3


@dataclasses.dataclass(frozen=True)
class LightGeometry:
    """The light's geometric term at every patch.

    direction : float64 (P, 3), unit world direction from the light to the patch (G-weighted
        mean over its points; to the points' centroid where unlit)
    G : float64 (P,), mean over the points of ``V max(cos theta, 0) / r^2``, 1/m^2
    lit_fraction : float64 (P,), fraction of points facing and seeing the light
    distance_m : float64 (P,), light to the points' centroid
    """

    direction: np.ndarray
    G: np.ndarray
    lit_fraction: np.ndarray
    distance_m: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class InversionInputs:
    """The inversion's inputs, checked, as float64 arrays (K polygons, P patches): what every
    step of :func:`relight.inverse.inversion.reconstruct` reads.

    polygon : int (P,); names : K polygon names; area : (K,) m²; seen_poly : (K,) polygons
    some view shows; B, B_err : (P, 3); seen : (P,); F : (P, P); free : (P,) free fraction,
    floored; lit, full : (P,) patches the light shines on (fully); known : the polygon of
    known reflectance ``rho_known`` (3,)
    """

    polygon: np.ndarray
    names: list[str]
    area: np.ndarray
    seen_poly: np.ndarray
    B: np.ndarray
    B_err: np.ndarray
    seen: np.ndarray
    F: np.ndarray
    free: np.ndarray
    geo: LightGeometry
    lit: np.ndarray
    full: np.ndarray
    known: int
    rho_known: np.ndarray


@dataclasses.dataclass(frozen=True)
class Reconstruction:
    """What :func:`relight.inverse.inversion.reconstruct` recovers (K polygons, P patches, S
    samples).

    rho : float64 (K, 3), reflectance per polygon (the assumed value for unseen ones)
    rho_stderr : float64 (K, 3), standard error (0 for the known, inf where assumed)
    status : K of ``known``, ``direct``, ``indirect`` (seen, not lit directly), ``unseen``
    uncertain : {polygon name: reason}
    sample_patch : int64 (S,), the patches the intensity samples come from
    sample_direction : float64 (S, 3), unit world directions from the light
    sample_intensity, sample_stderr : float64 (S, 3), photo units x m^2
    goniometric : fitted to the samples, in the frame ``luminaire_from_world`` (rows =
        luminaire x, y, z axes in world; z = -beam axis)
    B_filled : float64 (P, 3), measured radiosities, the unseen ones forward-filled
    H : float64 (P, 3), indirect irradiance ``F B_filled``; ``H_stderr`` its error
    order : polygon names in the order the propagation recovered them
    propagation_rho : float64 (K, 3), reflectances of step 2 (before the joint refinement)
    direct_share : float64 (K,), median ``I G / (I G + H)`` over each polygon's samples
    clamped : {what: count} of non-physical intermediates clamped
    roughness : relative RMS of the joint fit's intensity prediction residuals
    iterations, rho_change : outer passes run, and the last one's max relative change
    unseen_rho : (3,) the reflectance assumed for unseen polygons
    extrapolation : how the goniometric was extended beyond the samples (the prior, the
        symmetry test), or None
    """

    rho: np.ndarray
    rho_stderr: np.ndarray
    status: tuple[str, ...]
    uncertain: dict[str, str]
    sample_patch: np.ndarray
    sample_direction: np.ndarray
    sample_intensity: np.ndarray
    sample_stderr: np.ndarray
    goniometric: Goniometric
    luminaire_from_world: np.ndarray
    B_filled: np.ndarray
    H: np.ndarray
    H_stderr: np.ndarray
    order: tuple[str, ...]
    propagation_rho: np.ndarray
    direct_share: np.ndarray
    clamped: dict[str, int]
    roughness: float
    iterations: int
    rho_change: float
    unseen_rho: np.ndarray
    extrapolation: Extrapolation | None = None


class ClampCounter(dict):
    """Counts of the non-physical intermediates clamped, by what (``Reconstruction.clamped``)."""

    def add(self, key: str, n: int) -> None:
        self[key] = self.get(key, 0) + int(n)
