"""The inverse camera response ``f^-1`` of an exposure stack, its fit residual and its plot.

Debevec and Malik (1997) or Robertson et al. (2003), both through OpenCV
(``CalibrateDebevec`` / ``CalibrateRobertson``). :func:`calibrate_response` chooses pixel
locations spread over the brightness range in smooth regions, packs them into the small images
OpenCV reads in full (so that it fits exactly them), fills code values the fit never saw,
normalises the curve to ``curve[128] = 1`` and measures the fit's log residual on the same
pixels; :class:`CameraResponse` holds the result, :func:`plot_response` draws it. Apart from
the merge (:mod:`relight.capture.radiance_map`) because a response is fitted once per camera (the
``hdr_merge`` stage fits it on one view's stack) and every merge takes it as given.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from relight.capture.hdr_brackets import (
    BLACK_LEVEL,
    LDR_LEVELS,
    SATURATION_LEVEL,
    BlackLevel,
    HdrMergeError,
    Method,
    check_stack,
    hat_weights,
)

log = logging.getLogger(__name__)

MIN_CALIBRATION_PIXELS = 16
"""Fewest usable pixel locations a response calibration accepts."""
DEBEVEC_LAMBDA = 50.0
"""Default smoothness weight of the Debevec fit. OpenCV's default, 10, leaves wiggles in the
curve of a scene with few distinct radiances: on the example room (5 brackets) the merge is
within 4.9 % (median) of the truth with 10, 0.9 % with 50; the memorial stack is within
1.9 % and 1.8 % of memorial.hdr."""


@dataclasses.dataclass(frozen=True)
class CameraResponse:
    """An inverse camera response, per channel.

    Attributes
    ----------
    curve : float32 array (256, 3)
        ``curve[Z, c]`` = relative exposure (radiance x seconds) that produces code value
        ``Z`` in channel ``c``; positive, ``curve[128] = 1``.
    residual_log_rms : float
        Fit residual: weighted RMS over the calibration pixels of ``ln(curve[Z_ij] / t_j) -
        ln E_i`` (each frame's log radiance estimate minus their weighted mean), natural-log
        units (0.069 = 7 % disagreement between frames).
    method : "debevec" or "robertson"
    samples : int
        Number of pixel locations the fit used.
    lambda_ : float or None
        Debevec's smoothness weight (None for Robertson).
    black_level : int array (3,)
        Per-channel black level of the residual's weights (and of :meth:`monotonic`).
    saturation_level : int
    """

    curve: np.ndarray
    residual_log_rms: float
    method: str
    samples: int
    lambda_: float | None = None
    black_level: np.ndarray = dataclasses.field(
        default_factory=lambda: np.full(3, BLACK_LEVEL, dtype=np.int64)
    )
    saturation_level: int = SATURATION_LEVEL

    def __post_init__(self) -> None:
        curve = np.asarray(self.curve, dtype=np.float32)
        if curve.shape != (LDR_LEVELS, 3):
            raise HdrMergeError(f"camera response must be (256, 3), got {curve.shape}")
        if not np.isfinite(curve).all() or (curve <= 0).any():
            raise HdrMergeError("camera response has non-positive or non-finite entries")
        object.__setattr__(self, "curve", curve)

    @property
    def log_curve(self) -> np.ndarray:
        """``ln curve``, float32 (256, 3): Debevec's ``g(Z)``."""
        return np.log(self.curve)

    def monotonic(self) -> bool:
        """Whether every channel's curve strictly increases over its weighted code values
        ``black_level[c] .. saturation_level`` (where it matters for the merge)."""
        steps = np.diff(self.curve, axis=0)  # steps[z] = curve[z + 1] - curve[z]
        return all(
            bool((steps[int(self.black_level[c]) : self.saturation_level, c] > 0).all())
            for c in range(3)
        )


# --------------------------------------------------------------------------------------------
# Calibration


def _select_pixels(
    images: Sequence[np.ndarray],
    times: np.ndarray,
    ignore: np.ndarray,
    count: int,
    smooth_only: bool,
) -> np.ndarray:
    """Flat indices of ``count`` pixel locations for calibration, spread evenly over the
    brightness range (Debevec & Malik sec. 2.1: samples should span the radiances and sit in
    smooth regions so small misregistration doesn't matter). Deterministic, and independent
    of the order of the brackets (integer sums, the middle frame by exposure time)."""
    grey = [im.astype(np.int32).sum(axis=2) for im in images]
    usable = ~ignore.any(axis=0)
    if smooth_only:
        middle = grey[int(np.argsort(times, kind="stable")[len(grey) // 2])].astype(np.float32)
        gradient = np.hypot(*np.gradient(middle))
        threshold = np.median(gradient[usable]) if usable.any() else 0.0
        usable &= gradient <= threshold
    candidates = np.flatnonzero(usable)
    if candidates.size < MIN_CALIBRATION_PIXELS:
        raise HdrMergeError(
            f"only {candidates.size} pixel locations are unmasked in every bracket; "
            f"calibration needs at least {MIN_CALIBRATION_PIXELS}"
        )
    # Brightness proxy, monotone in radiance even where single frames clip.
    proxy = np.sum([g.ravel()[candidates] for g in grey], axis=0)
    order = candidates[np.argsort(proxy, kind="stable")]
    sorted_proxy = np.sort(proxy, kind="stable")
    if count >= order.size:
        return order
    # Half the samples evenly in brightness (bright windows are rare but matter),
    # half evenly in rank (where most of the image is).
    n_value = count // 2
    targets = np.linspace(sorted_proxy[0], sorted_proxy[-1], n_value)
    by_value = np.searchsorted(sorted_proxy, targets).clip(0, order.size - 1)
    by_rank = np.linspace(0, order.size - 1, count - n_value).round().astype(np.int64)
    chosen = np.unique(np.concatenate([by_value, by_rank]))
    if chosen.size < count:  # fill up duplicates with the ranks in between
        rest = np.setdiff1d(np.arange(order.size), chosen)
        extra = rest[np.linspace(0, rest.size - 1, count - chosen.size).round().astype(np.int64)]
        chosen = np.union1d(chosen, extra)
    return order[chosen]


def _sample_images(images: Sequence[np.ndarray], flat_index: np.ndarray) -> list[np.ndarray]:
    """Pack the chosen pixels into small (n+1, n+1, 3) images whose sampling grid is what
    ``CalibrateDebevec(samples=n*n, random=False)`` reads, so that it fits exactly them.

    OpenCV 5.1 reads rows and columns 0..n-1 of such an image (measured by perturbing one
    pixel at a time); OpenCV 4 started its rows one step lower (rows 1..n). Row n and column
    n repeat their neighbours, so any of these grids sees only chosen pixels (OpenCV 4 would
    miss row 0 and read row n-1 twice).
    """
    n = math.isqrt(flat_index.size)
    take = flat_index[: n * n]
    packed = []
    for image in images:
        block = image.reshape(-1, 3)[take].reshape(n, n, 3)
        full = np.empty((n + 1, n + 1, 3), dtype=np.uint8)
        full[:n, :n] = block
        full[n, :n] = block[n - 1]
        full[:, n] = full[:, n - 1]
        packed.append(full)
    return packed


def _log_residual(
    images: Sequence[np.ndarray], times: np.ndarray, curve: np.ndarray, weights: np.ndarray
) -> float:
    """Weighted RMS disagreement between frames of ln radiance (see CameraResponse)."""
    z = np.stack([im.reshape(-1, 3) for im in images])  # (P, N, 3)
    x = np.log(curve)[z, np.arange(3)] - np.log(times)[:, None, None]
    w = weights[z, np.arange(3)]
    w_sum = w.sum(axis=0)
    mean = np.divide((w * x).sum(axis=0), w_sum, out=np.zeros_like(w_sum), where=w_sum > 0)
    w_sq = (w * np.square(x - mean)).sum()
    return float(math.sqrt(w_sq / w.sum())) if w.sum() > 0 else float("nan")


def _fill_missing_levels(curve: np.ndarray) -> tuple[np.ndarray, int]:
    """Replace non-finite / non-positive curve entries (code values never seen by a
    Robertson fit) by log-linear interpolation from their neighbours; returns the count."""
    curve = curve.astype(np.float64)
    bad = ~np.isfinite(curve) | (curve <= 0)
    z = np.arange(LDR_LEVELS)
    for c in range(3):
        good = ~bad[:, c]
        if good.sum() < 2:
            raise HdrMergeError(f"camera response channel {c}: fewer than two fitted levels")
        curve[bad[:, c], c] = np.exp(np.interp(z[bad[:, c]], z[good], np.log(curve[good, c])))
    return curve.astype(np.float32), int(bad.sum())


def _sample_count(method: Method, samples: int | None, n_frames: int) -> int:
    """Pixel locations to fit: ``samples``, or the default of ``method``; checked against
    the least the fit accepts (Debevec needs ``N (P - 1) > 255``)."""
    if samples is None:
        samples = max(256, math.ceil(2 * 256 / (n_frames - 1))) if method == "debevec" else 4096
    if samples < MIN_CALIBRATION_PIXELS:
        raise HdrMergeError(f"samples={samples}: need at least {MIN_CALIBRATION_PIXELS}")
    if method == "debevec" and samples * (n_frames - 1) <= 255:
        raise HdrMergeError(
            f"Debevec calibration with {n_frames} brackets needs more than "
            f"{255 // (n_frames - 1)} samples (N (P - 1) > 255), got {samples}"
        )
    return samples


def _calibration_images(
    images: Sequence[np.ndarray],
    times: np.ndarray,
    mask: np.ndarray,
    samples: int,
    method: Method,
    smooth_only: bool,
) -> tuple[list[np.ndarray], int]:
    """The chosen pixel locations packed into small images OpenCV reads in full
    (:func:`_sample_images`), and the side of their square grid."""
    side = math.isqrt(samples - 1) + 1  # ceil(sqrt(samples)): a side x side grid
    chosen = _select_pixels(images, times, mask, side * side, smooth_only)
    if chosen.size < side * side:
        side = math.isqrt(chosen.size)
        if method == "debevec" and side * side * (len(images) - 1) <= 255:
            raise HdrMergeError(
                f"only {chosen.size} usable pixel locations (unmasked, smooth): too few for a "
                f"Debevec calibration of {len(images)} brackets (N (P - 1) > 255)"
            )
    return _sample_images(images, chosen[: side * side]), side


def _fit_curve(
    packed: list[np.ndarray],
    times: np.ndarray,
    method: Method,
    n_samples: int,
    lambda_: float,
    max_iter: int,
    threshold: float,
) -> tuple[np.ndarray, float | None]:
    """OpenCV's response fit of the packed images, missing levels filled, normalised to
    ``curve[128] = 1``; with the smoothness weight used (None for Robertson)."""
    if method == "debevec":
        fitter = cv2.createCalibrateDebevec(samples=n_samples, lambda_=lambda_, random=False)
        used_lambda: float | None = float(lambda_)
    else:
        fitter = cv2.createCalibrateRobertson(max_iter=max_iter, threshold=threshold)
        used_lambda = None
    with np.errstate(all="ignore"):
        raw = np.asarray(fitter.process(packed, times.astype(np.float32)), dtype=np.float64)
    curve, filled = _fill_missing_levels(raw.reshape(LDR_LEVELS, 3))
    if filled:
        log.info("%s response: %d curve entries had no data and were interpolated", method, filled)
    return curve / curve[LDR_LEVELS // 2], used_lambda


def calibrate_response(
    images_u8: Sequence[np.ndarray],
    times: Sequence[float],
    method: Method = "debevec",
    samples: int | None = None,
    lambda_: float = DEBEVEC_LAMBDA,
    *,
    ignore: np.ndarray | None = None,
    black_level: BlackLevel = "auto",
    saturation_level: int = SATURATION_LEVEL,
    smooth_only: bool = True,
    max_iter: int = 30,
    threshold: float = 0.01,
) -> CameraResponse:
    """Recover the inverse camera response from an exposure stack.

    Parameters
    ----------
    images_u8 : P uint8 arrays (H, W, 3), the brackets (any order)
    times : P exposure times, seconds, positive and distinct
    method : "debevec" (least squares with smoothness, Debevec & Malik 1997) or "robertson"
        (iterative, Robertson et al. 2003); both through OpenCV
    samples : pixel locations to fit; None = ``max(256, 2 * 256 / (P - 1))`` for Debevec
        (it needs ``N (P - 1) > 255``), 4096 for Robertson
    lambda_ : Debevec's smoothness weight (:data:`DEBEVEC_LAMBDA`)
    ignore : bool (H, W) or (P, H, W): pixels to leave out (e.g. a registration border)
    black_level, saturation_level : as in :func:`relight.capture.radiance_map.merge_hdr`;
        they set the residual's weights (OpenCV's fit itself uses its own triangle weights)
    smooth_only : take samples only where the middle exposure's gradient is below its median
    max_iter, threshold : Robertson's iteration limit and convergence threshold

    Returns
    -------
    CameraResponse
        With the fit residual measured on the same pixels.
    """
    if method not in ("debevec", "robertson"):
        raise HdrMergeError(f"unknown calibration method {method!r} (debevec or robertson)")
    stack = check_stack(images_u8, times, ignore, black_level, saturation_level)
    t, black = stack.times, stack.black_level
    images = [np.ascontiguousarray(im) for im in images_u8]
    samples = _sample_count(method, samples, len(images))

    # Choose the pixel locations, fit the response with OpenCV
    packed, side = _calibration_images(images, t, stack.ignore, samples, method, smooth_only)
    curve, used_lambda = _fit_curve(packed, t, method, side * side, lambda_, max_iter, threshold)

    # Measure the fit residual on the calibration pixels
    sampled = [p[:side, :side] for p in packed]
    residual = _log_residual(sampled, t, curve, hat_weights(black, saturation_level))
    if not math.isfinite(residual):
        raise HdrMergeError(
            "no calibration pixel is well exposed in any bracket: cannot measure the fit"
        )
    log.info(
        "%s response from %d brackets, %d pixels: log residual %.4f",
        method,
        len(images),
        side * side,
        residual,
    )
    return CameraResponse(
        curve, residual, method, side * side, used_lambda, black, saturation_level
    )


def plot_response(response: CameraResponse, path_png: str | os.PathLike[str]) -> None:
    """Plot ``ln curve`` against code value per channel to a PNG (matplotlib, Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    z = np.arange(LDR_LEVELS)
    for c, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
        ax.plot(z, response.log_curve[:, c], color=colour, label="RGB"[c])
    ax.axvspan(0, int(response.black_level.max()), color="0.85", label="no weight")
    ax.axvspan(response.saturation_level, 255, color="0.85")
    ax.set_xlabel("code value Z")
    ax.set_ylabel("ln exposure (relative)")
    ax.set_xlim(0, 255)
    ax.set_title(f"{response.method} response, log residual {response.residual_log_rms:.3f}")
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
