"""The luminaire's symmetry from scattered intensity samples, and the directions it fills.

Inverse radiosity (Grosch, Mueller and Kresse 2003, section 2.3) samples the light only in the
directions of the lit patches the photographs show. Where a luminaire is symmetric, a sample
also tells the intensity in its mirror images; elsewhere nothing does, and the extension is a
stated assumption. This module tests the four symmetries of the IES LM-63 type C convention in
the luminaire frame (:mod:`relight.core.goniometric`) against each other:

=============  ================================================  =======================
symmetry       the intensity is invariant under                  IES horizontal angles
=============  ================================================  =======================
``rotational`` any rotation about the luminaire z axis            0
``quadrant``   the mirrors in the C0-C180 and the C90-C270 plane  0..90
``bilateral``  the mirror in the C0-C180 plane (phi -> -phi)      0..180
``none``       nothing                                           0..360
=============  ================================================  =======================

Each is a linear model (:func:`_design`): piecewise-linear hat functions of gamma on knots
``knot_deg`` apart, times the C-plane harmonics the symmetry allows (``cos m phi`` and
``sin m phi`` up to ``harmonics``, the ``m > 0`` ones times sin(gamma) so the model is single
valued at the poles), fitted by weighted least squares with the samples' stated errors. The
models are nested (``none`` contains them all), so each constrained one is compared with the
unconstrained fit by the F statistic ``((chi2_S - chi2_none) / (p_none - p_S)) / (chi2_none /
(n - p_none))``: it does not trust the stated errors' scale, only their relative sizes. The
most constrained symmetry whose F test passes (p-value >= ``alpha``), or whose excess residual
``sqrt(chi2_S/dof_S / (chi2_none/dof_none)) - 1`` is below ``max_excess`` (its residual per
degree of freedom at most that share above the unconstrained one's: an asymmetry too small to
matter next to the fit's own residual), is chosen.

The frame matters: each constrained model's chi2 is minimised over the luminaire orientation
(:func:`_refine_frame`, the axis for ``rotational``, the axis and the plane's spin for the
mirrors), so a tilted and spun luminaire is recovered with its ``luminaire_from_world``.

:func:`symmetric_images` gives the images of sample directions under the detected symmetry;
:func:`relight.core.goniometric_fit.fit_samples` of the samples and their images fills the
table nodes the samples miss but their images reach (labelled ``symmetry``).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy import optimize, stats
from scipy.spatial.transform import Rotation

from relight.core.goniometric import GoniometricError, angles_from_dir, unit_directions

log = logging.getLogger(__name__)

SYMMETRIES = ("rotational", "quadrant", "bilateral", "none")
"""From the most constrained to none: the first that passes its test is chosen."""
IES_HORIZONTAL_RANGE = {"rotational": 0.0, "quadrant": 90.0, "bilateral": 180.0, "none": 360.0}
"""The IES horizontal-angle range of a file of each symmetry (LM-63 type C)."""
RIDGE = 1e-6
"""Ridge on the normal matrix, relative to its mean diagonal: knots few samples reach stay
defined without changing well-sampled ones."""
ROTATIONAL_COPIES_MAX = 360
REFINE_SAMPLES = 400
"""The frame is refined on at most this many samples (an even subset), the tests use all."""
REFINE_EVALUATIONS = 150


@dataclasses.dataclass(frozen=True)
class SymmetryTest:
    """One symmetry's fit: ``chi2`` (sum of squared residuals in units of the stated errors),
    ``dof`` (samples - parameters), ``chi2_per_dof``, ``n_parameters``, ``f_statistic`` and
    ``p_value`` against the unconstrained fit (1 for ``none``), ``excess`` =
    sqrt(chi2_per_dof / chi2_per_dof_none) - 1, and ``rms_relative`` (weighted residual /
    signal)."""

    symmetry: str
    chi2: float
    dof: int
    chi2_per_dof: float
    n_parameters: int
    f_statistic: float
    p_value: float
    excess: float
    rms_relative: float


@dataclasses.dataclass(frozen=True)
class SymmetryReport:
    """The detected symmetry and the evidence.

    symmetry : one of :data:`SYMMETRIES`
    luminaire_from_world : float64 (3, 3), the frame refined for it (rows: luminaire x, y, z
        in world), z = -axis; for ``bilateral`` / ``quadrant`` x lies in the mirror plane
    tests : {symmetry: SymmetryTest}, each in its own refined frame
    frames : {symmetry: (3, 3) rotation}, the frame each test was refined in
    alpha, max_excess : the decision thresholds
    axis_change_deg : angle between the starting and the refined axis
    """

    symmetry: str
    luminaire_from_world: np.ndarray
    tests: dict[str, SymmetryTest]
    frames: dict[str, np.ndarray]
    alpha: float
    max_excess: float
    axis_change_deg: float

    def to_json(self) -> dict:
        """The report as ``light.json`` carries it."""
        return {
            "symmetry": self.symmetry,
            "ies_horizontal_range_deg": IES_HORIZONTAL_RANGE[self.symmetry],
            "alpha": self.alpha,
            "max_excess": self.max_excess,
            "axis_change_deg": self.axis_change_deg,
            "tests": {k: dataclasses.asdict(t) for k, t in self.tests.items()},
        }


# --- the linear models ---------------------------------------------------------------------


def _harmonics(symmetry: str, n: int) -> list[tuple[int, str]]:
    """The C-plane terms (m, 'cos' | 'sin') a symmetry allows, up to order ``n``."""
    if symmetry == "rotational":
        return [(0, "cos")]
    if symmetry == "quadrant":
        return [(m, "cos") for m in range(0, n + 1, 2)]
    if symmetry == "bilateral":
        return [(m, "cos") for m in range(n + 1)]
    if symmetry == "none":
        return [(0, "cos")] + [(m, t) for m in range(1, n + 1) for t in ("cos", "sin")]
    raise GoniometricError(f"unknown symmetry {symmetry!r}; expected one of {SYMMETRIES}")


def _hats(gamma_deg: np.ndarray, knot_deg: float) -> np.ndarray:
    """(N, K) piecewise-linear hat functions of gamma on knots ``knot_deg`` apart over [0, 180]."""
    knots = np.linspace(0.0, 180.0, int(round(180.0 / knot_deg)) + 1)
    step = knots[1] - knots[0]
    return np.clip(1.0 - np.abs(gamma_deg[:, None] - knots[None, :]) / step, 0.0, None)


def _design(dir_in_luminaire: np.ndarray, symmetry: str, knot_deg: float, harmonics: int):
    """The model matrix (N, p) of a symmetry at unit directions in the luminaire frame."""
    gamma, phi = angles_from_dir(dir_in_luminaire)
    hats = _hats(gamma, knot_deg)
    sin_g = np.sin(np.radians(gamma))
    cols = []
    for m, kind in _harmonics(symmetry, harmonics):
        arg = np.radians(m * phi)
        term = np.ones_like(phi) if m == 0 else (np.cos(arg) if kind == "cos" else np.sin(arg))
        cols.append(hats * (term * (sin_g if m else 1.0))[:, None])
    return np.hstack(cols)


def _chi2(design: np.ndarray, y: np.ndarray, inv_sigma: np.ndarray) -> tuple[float, int, float]:
    """Weighted least squares of y (N,) on the design: (chi2, parameters used, rms of the
    residual relative to the weighted rms of y)."""
    a = design * inv_sigma[:, None]
    used = np.abs(a).sum(axis=0) > 1e-9
    a = a[:, used]
    b = y * inv_sigma
    ata = a.T @ a
    ata[np.diag_indices_from(ata)] += RIDGE * max(float(np.trace(ata)) / max(a.shape[1], 1), 1e-30)
    coef = np.linalg.solve(ata, a.T @ b)
    r = b - a @ coef
    chi2 = float(r @ r)
    return chi2, int(used.sum()), float(np.sqrt(chi2 / max(float(b @ b), 1e-300)))


# --- the frame -----------------------------------------------------------------------------


def _spun(frame: np.ndarray, psi_deg: float) -> np.ndarray:
    """The frame turned by psi about its own z axis (its C planes rotate by psi)."""
    return Rotation.from_euler("z", -psi_deg, degrees=True).as_matrix() @ frame


def _perturbed(frame: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.radians(rotvec)).as_matrix() @ frame


def _refine_frame(
    d_world, y, inv_sigma, frame0, symmetry, knot_deg, harmonics, candidates=()
) -> np.ndarray:
    """The frame near ``frame0`` minimising the symmetry's chi2: the axis (2 angles) for
    ``rotational``; for the mirrors first the best start of the spins on a 5 degree grid and
    the ``candidates`` (e.g. the quadrant frame for the bilateral), then axis and spin
    together."""

    def chi2_of(frame):
        return _chi2(_design(d_world @ frame.T, symmetry, knot_deg, harmonics), y, inv_sigma)[0]

    if symmetry == "rotational":
        cost = lambda v: chi2_of(_perturbed(frame0, np.array([v[0], v[1], 0.0])))  # noqa: E731
        simplex = np.array([[0, 0], [3, 0], [0, 3]], float)
        res = optimize.minimize(cost, np.zeros(2), method="Nelder-Mead", options=_nm(simplex))
        return _perturbed(frame0, np.array([res.x[0], res.x[1], 0.0]))
    period = 90.0 if symmetry == "quadrant" else 180.0
    starts = [_spun(frame0, s) for s in np.arange(0.0, period, 5.0)] + list(candidates)
    start = min(starts, key=chi2_of)
    cost = lambda v: chi2_of(_perturbed(start, v))  # noqa: E731
    simplex = np.vstack([np.zeros(3), 3.0 * np.eye(3)])
    res = optimize.minimize(cost, np.zeros(3), method="Nelder-Mead", options=_nm(simplex))
    return _perturbed(start, res.x)


def _nm(simplex: np.ndarray) -> dict:
    """Nelder-Mead options: rotations in degrees, to 0.02 deg or the evaluation budget."""
    return {"xatol": 0.02, "fatol": 1e-9, "initial_simplex": simplex,
            "maxfev": REFINE_EVALUATIONS}  # fmt: skip


def _axis_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a[2], b[2]), -1.0, 1.0))))


# --- detection ------------------------------------------------------------------------------


def detect_symmetry(
    dir_in_world: np.ndarray,
    intensity: np.ndarray,
    stderr: np.ndarray,
    luminaire_from_world: np.ndarray,
    *,
    knot_deg: float = 5.0,
    harmonics: int = 8,
    alpha: float = 0.01,
    max_excess: float = 0.03,
    refine: bool = True,
    frames: dict[str, np.ndarray] | None = None,
) -> SymmetryReport:
    """Test the four symmetries on intensity samples and choose one (module docstring).

    Parameters
    ----------
    dir_in_world : float (N, 3), directions from the light
    intensity : float (N,) (e.g. luminance Y) or (N, 3) (reduced to its channel mean)
    stderr : same shape, > 0: the samples' stated standard errors
    luminaire_from_world : the starting frame (e.g. the beam-aligned one)
    knot_deg, harmonics : the models' resolution in gamma and their C-plane order
    alpha : an F test p-value at or above which a symmetry is accepted
    max_excess : a symmetry whose residual per degree of freedom exceeds the unconstrained
        one's by at most this share is accepted whatever the p-value
    refine : minimise each symmetry's chi2 over the frame (else keep the starting frame)
    frames : {symmetry: frame} of an earlier detection (``SymmetryReport.frames``), used as
        they are (no refinement): a second pass over similar samples costs four fits
    """
    d = unit_directions(dir_in_world, "dir_in_world")
    y = np.asarray(intensity, dtype=np.float64)
    s = np.asarray(stderr, dtype=np.float64)
    if y.ndim == 2:
        y, s = y.mean(axis=1), np.sqrt((s**2).mean(axis=1))
    if y.shape != (d.shape[0],) or s.shape != y.shape or not np.all(np.isfinite(y)):
        raise GoniometricError("intensity and stderr must be finite, one per direction")
    if not np.all(np.isfinite(s)) or s.min() <= 0:
        raise GoniometricError("stderr must be finite and positive")
    inv_sigma = 1.0 / s
    frame0 = np.asarray(luminaire_from_world, dtype=np.float64)
    if frames is not None:
        frames = {sym: np.asarray(frames[sym], dtype=np.float64) for sym in SYMMETRIES}
    else:
        frames = _refined_frames(d, y, inv_sigma, frame0, knot_deg, harmonics, refine)
    fits = {
        sym: _chi2(_design(d @ frames[sym].T, sym, knot_deg, harmonics), y, inv_sigma)
        for sym in SYMMETRIES
    }
    tests = _tests(fits, d.shape[0])
    chosen = next(
        sym
        for sym in SYMMETRIES
        if sym == "none" or tests[sym].p_value >= alpha or tests[sym].excess <= max_excess
    )
    report = SymmetryReport(
        chosen, frames[chosen], tests, frames, alpha, max_excess,
        _axis_angle_deg(frame0, frames[chosen]),
    )  # fmt: skip
    log.info(
        "luminaire symmetry %s (%s)", chosen,
        ", ".join(f"{k}: chi2/dof {t.chi2_per_dof:.3g}, p {t.p_value:.2g}, excess "
                  f"{t.excess:.3g}" for k, t in tests.items()),
    )  # fmt: skip
    return report


def _refined_frames(d, y, inv_sigma, frame0, knot_deg, harmonics, refine) -> dict:
    """Each symmetry's frame, refined on an even subset of the samples: the mirrors start
    from the rotational axis; ``none`` keeps the rotational frame (its axis is the beam's)."""
    sub = np.linspace(0, d.shape[0] - 1, min(d.shape[0], REFINE_SAMPLES)).astype(int)
    frames: dict[str, np.ndarray] = {}
    for sym in ("rotational", "quadrant", "bilateral"):
        start = frames.get("rotational", frame0)
        if not refine:
            frames[sym] = start
            continue
        more = [] if sym != "bilateral" else [frames["quadrant"], _spun(frames["quadrant"], 90.0)]
        frames[sym] = _refine_frame(
            d[sub], y[sub], inv_sigma[sub], start, sym, knot_deg, harmonics, more
        )
    frames["none"] = frames["rotational"]
    return frames


def _tests(fits: dict[str, tuple[float, int, float]], n: int) -> dict[str, SymmetryTest]:
    """Each symmetry's chi2 statistics and its F test against ``none``."""
    chi2_n, p_n, _ = fits["none"]
    dof_n = max(n - p_n, 1)
    out = {}
    for sym, (chi2, p, rms) in fits.items():
        extra = max(p_n - p, 1)
        if sym == "none":
            f, pv, excess = 1.0, 1.0, 0.0
        else:
            f = max(chi2 - chi2_n, 0.0) / extra / max(chi2_n / dof_n, 1e-300)
            pv = float(stats.f.sf(f, extra, dof_n))
            ratio = (chi2 / max(n - p, 1)) / max(chi2_n / dof_n, 1e-300)
            excess = float(np.sqrt(max(ratio, 1.0)) - 1.0)
        dof = max(n - p, 1)
        out[sym] = SymmetryTest(sym, chi2, dof, chi2 / dof, p, float(f), pv, excess, rms)
    return out


# --- images under a symmetry ----------------------------------------------------------------


def symmetric_images(
    dir_in_luminaire: np.ndarray, symmetry: str, rotation_step_deg: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """The images of unit directions (N, 3) under the symmetry's group, itself included:
    (directions (M, 3), index (M,) of the sample each image came from). Rotational symmetry is
    sampled by rotations that put a sample's images ``rotation_step_deg`` apart along its
    circle of constant gamma (fewer near the poles, at least 4)."""
    d = np.asarray(dir_in_luminaire, dtype=np.float64)
    if symmetry == "rotational":
        return _ring_images(d, rotation_step_deg)
    if symmetry == "none":
        mats = [np.eye(3)]
    elif symmetry == "bilateral":
        mats = [np.eye(3), np.diag([1.0, -1.0, 1.0])]
    elif symmetry == "quadrant":
        mats = [np.diag([sx, sy, 1.0]) for sx in (1.0, -1.0) for sy in (1.0, -1.0)]
    else:
        raise GoniometricError(f"unknown symmetry {symmetry!r}; expected one of {SYMMETRIES}")
    images = np.concatenate([d @ np.asarray(m).T for m in mats])
    return images, np.tile(np.arange(d.shape[0]), len(mats))


def _ring_images(d: np.ndarray, step_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Each direction rotated about z to ``n_i`` evenly spaced azimuths, ``n_i`` such that the
    images lie about ``step_deg`` apart on the direction's circle of constant gamma."""
    radius = np.hypot(d[:, 0], d[:, 1])
    n = np.clip(np.ceil(360.0 * radius / max(step_deg, 1e-3)), 4, ROTATIONAL_COPIES_MAX)
    n = n.astype(np.intp)
    idx = np.repeat(np.arange(d.shape[0]), n)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    k = np.arange(idx.size) - np.repeat(start, n)
    turn = 2.0 * np.pi * k / n[idx]
    c, s = np.cos(turn), np.sin(turn)
    x, y = d[idx, 0], d[idx, 1]
    return np.stack([c * x - s * y, s * x + c * y, d[idx, 2]], axis=1), idx
