"""HDR radiance maps from LDR exposure brackets: camera response, merge, alignment.

Grosch, Müller and Kresse (2003) reconstruct light and reflectance from a *linear* HDR photo
of the room; when a view is given as exposure brackets (``views[].exposures`` in the scene
bundle), this module makes that photo, after Debevec and Malik (1997, "Recovering high
dynamic range radiance maps from photographs") or Robertson et al. (2003).

Pure functions, arrays in and out (files are :mod:`stages.imageio`'s job):

=====================================  =====================================================
:func:`calibrate_response`             inverse camera response ``f^-1`` (256, 3) from a
                                       stack (OpenCV ``CalibrateDebevec`` / ``Robertson``)
                                       with the fit's log residual
:func:`merge_hdr`                      radiance map (H, W, 3) + weights, per-pixel log
                                       spread and masks of clipped pixels
:func:`align_mtb`                      align hand-held brackets (Ward's median threshold
                                       bitmaps, ``cv2.AlignMTB``); reports the shifts
:func:`estimate_black_level`           per-channel black level above a film / sensor floor
:func:`merge_hdr_opencv`               OpenCV's merge, the reference :func:`merge_hdr` is
                                       tested against
:func:`detect_registration_border`     pure-blue (0, 0, 255) fill of registered brackets
:func:`resolve_exposure_times`         manifest times, else EXIF ``ExposureTime``
:func:`plot_response`                  PNG plot of a response curve (matplotlib, Agg)
=====================================  =====================================================

Conventions. Images are uint8 (H, W, 3) RGB code values ``Z`` (OpenCV's functions are
per-channel, so RGB order is fine). ``times`` are exposure times in seconds. The response
``X = curve[Z]`` is the relative exposure (radiance x time) producing code value ``Z``,
normalised so that ``curve[128] = 1``; radiance is therefore in *relative units*: the
radiance that gives code value 128 in a 1 s exposure. Code values ``Z <= black_level`` (5,
or per channel above the stack's floor with ``"auto"``, see :func:`estimate_black_level`) or
``Z >= saturation_level`` (250) carry no weight (hat weights that fall to zero there). A
pixel channel with zero weight in every frame gets a *flagged, bounded* value: the estimate
from its least-clipped frame (for a channel saturated everywhere, the shortest exposure's
``curve[Z] / t``, a lower bound), and is marked in ``HdrResult.saturated`` /
``HdrResult.black``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from stages import imageio

log = logging.getLogger(__name__)

Method = Literal["debevec", "robertson"]
BlackLevel = int | Sequence[int] | Literal["auto"]

LDR_LEVELS = 256
BLACK_LEVEL = 5
"""Code values at or below this are treated as black (no information) and get zero weight."""
FLOOR_MARGIN = 5
"""``black_level="auto"``: code values up to this far above the stack's floor are black."""
FLOOR_PERCENTILE = 0.1
"""``black_level="auto"``: a frame's low end is this percentile (%) of its code values."""
FLOOR_MAX = 64
"""``black_level="auto"``: a floor is never above this code value."""
SATURATION_LEVEL = 250
"""Code values at or above this are treated as saturated and get zero weight."""
DUPLICATE_TIME_RTOL = 1e-3
"""Two exposure times closer than this (relative) are duplicates."""
MIN_CALIBRATION_PIXELS = 16
"""Fewest usable pixel locations a response calibration accepts."""
MTB_MIN_LEVEL_PX = 8
"""Smallest side of the coarsest MTB pyramid level."""
DEBEVEC_LAMBDA = 50.0
"""Default smoothness weight of the Debevec fit. OpenCV's default, 10, leaves wiggles in the
curve of a scene with few distinct radiances: on the example room (5 brackets) the merge is
within 4.9 % (median) of the truth with 10, 0.9 % with 50; the memorial stack is within
1.9 % and 1.8 % of memorial.hdr."""


class HdrMergeError(ValueError):
    """A bracket stack cannot be calibrated or merged; the message says what and where."""


# --------------------------------------------------------------------------------------------
# Results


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


@dataclasses.dataclass(frozen=True)
class HdrResult:
    """A merged radiance map and how much to trust each pixel.

    Attributes
    ----------
    radiance : float32 array (H, W, 3)
        Linear radiance, relative units (see the module docstring); finite and >= 0.
    weight : float32 array (H, W, 3)
        Sum over frames of the hat weights (0 = no well-exposed frame for that channel).
    log_std : float32 array (H, W, 3)
        Weighted standard deviation across frames of the per-frame estimates ``ln(curve[Z] /
        t)``: how much the frames disagree (0 where one frame contributes).
    valid : bool array (H, W)
        Every channel had a well-exposed frame.
    saturated : bool array (H, W)
        Some channel is saturated in every usable frame (value is a lower bound).
    black : bool array (H, W)
        Some channel is black in every usable frame (value is an upper bound).
    no_data : bool array (H, W)
        Ignored (masked) in every frame; radiance set to 0.
    method : "debevec" or "robertson"
    black_level : int array (3,), the per-channel black level used
    """

    radiance: np.ndarray
    weight: np.ndarray
    log_std: np.ndarray
    valid: np.ndarray
    saturated: np.ndarray
    black: np.ndarray
    no_data: np.ndarray
    method: str
    black_level: np.ndarray

    @property
    def n_saturated(self) -> int:
        """Pixels with a channel saturated in every frame."""
        return int(self.saturated.sum())

    @property
    def n_black(self) -> int:
        """Pixels with a channel black in every frame."""
        return int(self.black.sum())

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())

    @property
    def rms_log_std(self) -> float:
        """RMS over valid pixels and channels of :attr:`log_std` (natural-log units)."""
        if not self.valid.any():
            return float("nan")
        return float(np.sqrt(np.mean(np.square(self.log_std[self.valid]), dtype=np.float64)))


@dataclasses.dataclass(frozen=True)
class Alignment:
    """Brackets shifted onto a reference frame.

    Attributes
    ----------
    images : list of uint8 arrays (H, W, 3), aligned
    shifts : int array (P, 2)
        ``(dx, dy)`` pixels each frame was moved by (0 for the reference).
    ignore : bool array (P, H, W)
        Pixels each aligned frame has no data for (moved in from outside the image).
    reference : int
        Index of the frame the others were aligned to.
    """

    images: list[np.ndarray]
    shifts: np.ndarray
    ignore: np.ndarray
    reference: int


# --------------------------------------------------------------------------------------------
# Validation


def _validate_stack(images: Sequence[np.ndarray], times: Sequence[float]) -> np.ndarray:
    """Check a bracket stack; return the times as float64 (P,). Raises HdrMergeError."""
    n = len(images)
    if n != len(times):
        raise HdrMergeError(f"{n} images but {len(times)} exposure times")
    if n < 2:
        raise HdrMergeError(f"{n} exposure(s): an HDR merge needs at least two brackets")
    for j, image in enumerate(images):
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise HdrMergeError(
                f"bracket {j}: must be uint8 (H, W, 3), got {image.dtype} {image.shape}"
            )
        if image.shape != np.shape(images[0]):
            raise HdrMergeError(
                f"bracket {j} is {image.shape[1]} x {image.shape[0]} but bracket 0 is "
                f"{np.shape(images[0])[1]} x {np.shape(images[0])[0]}: brackets must be the "
                "same size"
            )
    t = np.asarray(times, dtype=np.float64)
    if t.shape != (n,):
        raise HdrMergeError(f"exposure times must be a flat list, got shape {t.shape}")
    bad = np.flatnonzero(~np.isfinite(t) | (t <= 0))
    if bad.size:
        raise HdrMergeError(
            f"exposure time of bracket {int(bad[0])} is {t[bad[0]]} s: times must be > 0"
        )
    order = np.argsort(t)
    close = np.isclose(t[order][1:], t[order][:-1], rtol=DUPLICATE_TIME_RTOL, atol=0.0)
    if close.any():
        k = int(np.flatnonzero(close)[0])
        a, b = sorted((int(order[k]), int(order[k + 1])))
        raise HdrMergeError(
            f"brackets {a} and {b} have the same exposure time ({t[a]} s and {t[b]} s): "
            "duplicate exposures add no range; drop one"
        )
    return t


def _ignore_stack(ignore: np.ndarray | None, n: int, shape: tuple[int, int]) -> np.ndarray:
    """Broadcast an ignore mask (H, W) or (P, H, W) to bool (P, H, W)."""
    if ignore is None:
        return np.zeros((n, *shape), dtype=bool)
    mask = np.asarray(ignore, dtype=bool)
    if mask.shape == shape:
        return np.broadcast_to(mask, (n, *shape))
    if mask.shape == (n, *shape):
        return mask
    raise HdrMergeError(f"ignore mask must be {shape} or {(n, *shape)}, got {mask.shape}")


def _check_exposed(images: Sequence[np.ndarray], black: int, saturation: int) -> None:
    """Raise when no pixel of any frame is well exposed (``black`` < Z < ``saturation``)."""
    if any(((im > black) & (im < saturation)).any() for im in images):
        return
    if all((im >= saturation).all() for im in images):
        what = f"all {len(images)} frames are saturated (every code value >= {saturation})"
    elif all((im <= black).all() for im in images):
        what = f"all {len(images)} frames are black (every code value <= {black})"
    else:
        what = f"no frame has a code value between {black} and {saturation}"
    raise HdrMergeError(f"nothing to merge: {what}")


def hat_weights(
    black_level: int | Sequence[int] = BLACK_LEVEL, saturation_level: int = SATURATION_LEVEL
) -> np.ndarray:
    """Hat weights over code values, per channel: ``min(Z - black_level[c], saturation_level
    - Z)`` clipped at 0, so black and saturated values get none. float32 (256, 3)."""
    black = np.broadcast_to(np.asarray(black_level, dtype=np.float32), (3,))
    z = np.arange(LDR_LEVELS, dtype=np.float32)[:, None]
    return np.maximum(np.minimum(z - black, saturation_level - z), 0.0).astype(np.float32)


def estimate_black_level(
    images: Sequence[np.ndarray], times: Sequence[float], ignore: np.ndarray | None = None
) -> np.ndarray:
    """Per-channel black level: :data:`BLACK_LEVEL`, or above the stack's floor if it has one.

    A floor is a code value that dark pixels never go below however short the exposure: the
    base fog of scanned film (Debevec's memorial scans read 12-16 in every short exposure), or
    a camera's black pedestal. It shows as a *plateau*: the low end (the
    :data:`FLOOR_PERCENTILE` percentile) of the two shortest exposures is the same to within
    one code value, though their times differ; real signal would scale with the time. With a
    floor the black level is ``floor + FLOOR_MARGIN`` (memorial: 17, 21, 20), else 5.

    Returns
    -------
    int array (3,)
    """
    t = _validate_stack(images, times)
    height, width = np.shape(images[0])[:2]
    masks = _ignore_stack(ignore, len(images), (height, width))
    low_ends = []
    for j in np.argsort(t)[:2]:
        values = np.asarray(images[j])[~masks[j]]
        if values.size == 0:
            raise HdrMergeError(f"bracket {int(j)} is masked everywhere")
        low_ends.append(np.percentile(values, FLOOR_PERCENTILE, axis=0))
    q0, q1 = low_ends
    has_floor = (q0 < FLOOR_MAX) & (np.abs(q1 - q0) <= 1.0)
    floor = np.where(has_floor, np.round(q0), 0.0).astype(np.int64)
    black = np.maximum(BLACK_LEVEL, np.where(has_floor, floor + FLOOR_MARGIN, BLACK_LEVEL))
    if has_floor.any():
        log.info("stack floor %s: black level %s", floor.tolist(), black.tolist())
    return black


def _black_levels(
    black_level: BlackLevel,
    saturation_level: int,
    images: Sequence[np.ndarray],
    times: Sequence[float],
    ignore: np.ndarray | None,
) -> np.ndarray:
    """Resolve ``black_level`` to int (3,) and check it against ``saturation_level``."""
    if isinstance(black_level, str):
        if black_level != "auto":
            raise HdrMergeError(f"black_level {black_level!r}: an int, three ints or 'auto'")
        black = estimate_black_level(images, times, ignore)
    else:
        black = np.broadcast_to(np.asarray(black_level, dtype=np.int64), (3,)).copy()
    if not (0 <= black.min() and black.max() < saturation_level <= LDR_LEVELS - 1):
        raise HdrMergeError(
            f"need 0 <= black_level < saturation_level <= 255, got {black.tolist()}, "
            f"{saturation_level}"
        )
    return black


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
    black_level, saturation_level : as in :func:`merge_hdr`; they set the residual's weights
        (OpenCV's fit itself uses its own triangle weights)
    smooth_only : take samples only where the middle exposure's gradient is below its median
    max_iter, threshold : Robertson's iteration limit and convergence threshold

    Returns
    -------
    CameraResponse
        With the fit residual measured on the same pixels.
    """
    if method not in ("debevec", "robertson"):
        raise HdrMergeError(f"unknown calibration method {method!r} (debevec or robertson)")
    t = _validate_stack(images_u8, times)
    images = [np.ascontiguousarray(im) for im in images_u8]
    height, width = images[0].shape[:2]
    mask = _ignore_stack(ignore, len(images), (height, width))
    black = _black_levels(black_level, saturation_level, images, t, ignore)
    _check_exposed(images, int(black.min()), saturation_level)
    n_frames = len(images)
    if samples is None:
        samples = max(256, math.ceil(2 * 256 / (n_frames - 1))) if method == "debevec" else 4096
    if samples < MIN_CALIBRATION_PIXELS:
        raise HdrMergeError(f"samples={samples}: need at least {MIN_CALIBRATION_PIXELS}")
    if method == "debevec" and samples * (n_frames - 1) <= 255:
        raise HdrMergeError(
            f"Debevec calibration with {n_frames} brackets needs more than "
            f"{255 // (n_frames - 1)} samples (N (P - 1) > 255), got {samples}"
        )

    # Choose the pixel locations and pack them into small images OpenCV reads in full
    side = math.isqrt(samples - 1) + 1  # ceil(sqrt(samples)): a side x side grid
    chosen = _select_pixels(images, t, mask, side * side, smooth_only)
    if chosen.size < side * side:
        side = math.isqrt(chosen.size)
        if method == "debevec" and side * side * (n_frames - 1) <= 255:
            raise HdrMergeError(
                f"only {chosen.size} usable pixel locations (unmasked, smooth): too few for a "
                f"Debevec calibration of {n_frames} brackets (N (P - 1) > 255)"
            )
    packed = _sample_images(images, chosen[: side * side])
    times32 = t.astype(np.float32)

    # Fit the response with OpenCV
    if method == "debevec":
        fitter = cv2.createCalibrateDebevec(samples=side * side, lambda_=lambda_, random=False)
        used_lambda: float | None = float(lambda_)
    else:
        fitter = cv2.createCalibrateRobertson(max_iter=max_iter, threshold=threshold)
        used_lambda = None
    with np.errstate(all="ignore"):
        raw = np.asarray(fitter.process(packed, times32), dtype=np.float64).reshape(LDR_LEVELS, 3)
    curve, filled = _fill_missing_levels(raw)
    if filled:
        log.info("%s response: %d curve entries had no data and were interpolated", method, filled)
    curve = curve / curve[LDR_LEVELS // 2]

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
        n_frames,
        side * side,
        residual,
    )
    return CameraResponse(
        curve, residual, method, side * side, used_lambda, black, saturation_level
    )


# --------------------------------------------------------------------------------------------
# Merge


def merge_hdr(
    images: Sequence[np.ndarray],
    times: Sequence[float],
    response: CameraResponse,
    method: Method = "debevec",
    *,
    ignore: np.ndarray | None = None,
    black_level: BlackLevel = "auto",
    saturation_level: int = SATURATION_LEVEL,
) -> HdrResult:
    """Merge brackets into a radiance map.

    Parameters
    ----------
    images : P uint8 arrays (H, W, 3)
    times : P exposure times, seconds
    response : the camera's inverse response (:func:`calibrate_response`)
    method : "debevec": ``ln E = sum w (ln curve[Z] - ln t) / sum w``; "robertson":
        ``E = sum w t curve[Z] / sum w t^2`` (the least-squares estimate in linear units)
    ignore : bool (H, W) or (P, H, W): pixels to give zero weight (registration border,
        alignment fill)
    black_level : code value(s) at or below which a frame is unused: an int, one per channel,
        or "auto" (:func:`estimate_black_level`: 5 unless the stack has a raised floor)
    saturation_level : code value at or above which a frame is unused. With ``black_level=0,
        saturation_level=255`` the weights are Debevec & Malik's hat ``min(Z, 255 - Z)``, as
        in OpenCV 5's ``MergeDebevec``

    Returns
    -------
    HdrResult
        Radiance in relative units with weights, per-pixel log spread and clipping masks.
    """
    t = _validate_stack(images, times)
    if method not in ("debevec", "robertson"):
        raise HdrMergeError(f"unknown merge method {method!r} (debevec or robertson)")
    height, width = np.shape(images[0])[:2]
    mask = _ignore_stack(ignore, len(images), (height, width))
    black_levels = _black_levels(black_level, saturation_level, images, t, ignore)
    _check_exposed(images, int(black_levels.min()), saturation_level)
    weights = hat_weights(black_levels, saturation_level)
    closeness = np.minimum(np.arange(LDR_LEVELS), 255 - np.arange(LDR_LEVELS)).astype(np.int16)
    log_curve = response.log_curve
    channel = np.arange(3)
    shape = (height, width, 3)

    # Accumulate each frame's estimate: weighted mean and variance of ln E (Welford, float32)
    w_sum = np.zeros(shape, np.float32)
    mean = np.zeros(shape, np.float32)
    m2 = np.zeros(shape, np.float32)
    num = np.zeros(shape, np.float32)  # Robertson: sum w t curve[Z]
    den = np.zeros(shape, np.float32)  # Robertson: sum w t^2
    best = np.full(shape, -1, np.int16)  # closeness of the least-clipped usable frame
    best_x = np.zeros(shape, np.float32)
    best_z = np.zeros(shape, np.uint8)
    best_t = np.zeros(shape, np.float32)
    for j, image in enumerate(images):
        z = np.asarray(image)
        usable = ~mask[j][:, :, None]
        w = weights[z, channel] * usable
        x = log_curve[z, channel] - np.float32(math.log(t[j]))
        w_new = w_sum + w
        delta = x - mean
        mean += np.divide(w, w_new, out=np.zeros_like(w), where=w_new > 0) * delta
        m2 += w * delta * (x - mean)
        w_sum = w_new
        if method == "robertson":
            num += w * np.float32(t[j]) * response.curve[z, channel]
            den += w * np.float32(t[j] ** 2)
        c = np.where(usable, closeness[z], -1)
        # Ties (all frames at 255, or all at 0) go to the tightest bound: the shortest
        # exposure for bright values (lower bound), the longest for dark ones (upper bound).
        t_j = np.float32(t[j])
        tighter = np.where(z >= LDR_LEVELS // 2, t_j < best_t, t_j > best_t)
        better = (c > best) | ((c == best) & (c >= 0) & tighter)
        best = np.where(better, c, best)
        best_x = np.where(better, x, best_x)
        best_z = np.where(better, z, best_z)
        best_t = np.where(better, t_j, best_t)

    # Radiance where some frame is well exposed; a flagged bound from the least-clipped one
    has_weight = w_sum > 0
    if method == "debevec":
        radiance = np.exp(mean)
    else:
        radiance = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
    radiance = np.where(has_weight, radiance, np.exp(best_x))
    seen = best >= 0
    radiance = np.where(seen, radiance, 0.0).astype(np.float32)
    log_std = np.sqrt(np.divide(m2, w_sum, out=np.zeros_like(m2), where=has_weight).clip(0))
    clipped = ~has_weight & seen
    saturated = (clipped & (best_z >= saturation_level)).any(axis=2)
    black = (clipped & (best_z <= black_levels)).any(axis=2)
    no_data = ~seen.any(axis=2)
    result = HdrResult(
        radiance=radiance,
        weight=w_sum,
        log_std=log_std.astype(np.float32),
        valid=has_weight.all(axis=2),
        saturated=saturated,
        black=black,
        no_data=no_data,
        method=method,
        black_level=black_levels,
    )
    log.info(
        "merged %d brackets (%s, black level %s): %d valid, %d saturated, %d black, "
        "%d without data pixels",
        len(images),
        method,
        black_levels.tolist(),
        result.n_valid,
        result.n_saturated,
        result.n_black,
        int(no_data.sum()),
    )
    return result


def merge_hdr_opencv(
    images: Sequence[np.ndarray],
    times: Sequence[float],
    response: CameraResponse,
    method: Method = "debevec",
) -> np.ndarray:
    """Reference merge by OpenCV (``MergeDebevec`` / ``MergeRobertson``), to test
    :func:`merge_hdr` against: OpenCV's own weights (Debevec, OpenCV 5.1: the hat ``min(Z,
    255 - Z)`` averaged over the channels, measured; OpenCV 4 used ``min(Z + 1, 256 - Z)``;
    Robertson: a Gaussian), no masks, no clipping flags (pixels at 0 or 255 in every frame
    come out undefined).

    Returns
    -------
    float32 array (H, W, 3), radiance in the units of :func:`merge_hdr`
    """
    t = _validate_stack(images, times).astype(np.float32)
    curve = response.curve.reshape(LDR_LEVELS, 1, 3)
    merger = cv2.createMergeDebevec() if method == "debevec" else cv2.createMergeRobertson()
    images = [np.ascontiguousarray(im) for im in images]
    return np.asarray(merger.process(images, t, curve), dtype=np.float32)


# --------------------------------------------------------------------------------------------
# Alignment, masks, exposure times


def align_mtb(
    images: Sequence[np.ndarray],
    *,
    max_bits: int = 6,
    exclude_range: int = 4,
    reference: int | None = None,
) -> Alignment:
    """Align hand-held brackets by translation with median threshold bitmaps (Ward 2003).

    Parameters
    ----------
    images : P uint8 arrays (H, W, 3), same size
    max_bits : pyramid levels: the largest shift found is ``2**max_bits - 1`` pixels (fewer
        levels for images under ``MTB_MIN_LEVEL_PX * 2**max_bits`` pixels)
    exclude_range : grey levels around the median left out of the bitmaps (noise)
    reference : frame to align to; None = the middle one (as OpenCV does)

    Returns
    -------
    Alignment
        Shifted images, the (dx, dy) shifts and the masks of pixels moved in from outside.
    """
    if len(images) < 1:
        raise HdrMergeError("no images to align")
    for j, image in enumerate(images):
        if np.shape(image) != np.shape(images[0]) or np.asarray(image).dtype != np.uint8:
            raise HdrMergeError(f"bracket {j}: all brackets must be uint8 of one size")
    ref = len(images) // 2 if reference is None else reference
    if not 0 <= ref < len(images):
        raise HdrMergeError(f"reference frame {ref} out of range 0..{len(images) - 1}")
    # Cap the pyramid so that its coarsest level keeps MTB_MIN_LEVEL_PX pixels (MTB on a
    # 2 x 2 top level finds nonsense shifts).
    smallest = min(np.shape(images[0])[:2])
    bits = max(1, min(max_bits, int(math.log2(max(smallest / MTB_MIN_LEVEL_PX, 2)))))
    if bits < max_bits:
        log.info("MTB: %d pyramid levels instead of %d for a %d px image", bits, max_bits, smallest)
    mtb = cv2.createAlignMTB(max_bits=bits, exclude_range=exclude_range, cut=False)
    grey = [cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY) for im in images]
    full = np.full(grey[0].shape, 255, dtype=np.uint8)
    aligned, shifts, ignore = [], [], []
    for j, image in enumerate(images):
        if j == ref:
            shift = (0, 0)
        else:
            point = mtb.calculateShift(grey[ref], grey[j])
            shift = (int(point[0]), int(point[1]))
        aligned.append(np.asarray(mtb.shiftMat(np.ascontiguousarray(image), shift)))
        ignore.append(np.asarray(mtb.shiftMat(full, shift)) == 0)
        shifts.append(shift)
    log.info("MTB shifts (dx, dy) relative to frame %d: %s", ref, shifts)
    return Alignment(aligned, np.array(shifts, dtype=np.int64), np.stack(ignore), ref)


def detect_registration_border(
    image: np.ndarray, color: tuple[int, int, int] = (0, 0, 255), *, edge_connected: bool = True
) -> np.ndarray:
    """Pixels of exactly ``color`` (RGB; pure blue by default), the fill that registered
    brackets such as Debevec's memorial stack use where a frame has no data.

    Parameters
    ----------
    image : uint8 (H, W, 3) RGB
    edge_connected : keep only regions touching the image border (so a blue object in the
        scene is not taken for fill)

    Returns
    -------
    bool array (H, W)
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise HdrMergeError(f"image must be (H, W, 3), got {image.shape}")
    fill = (image == np.asarray(color, dtype=image.dtype)).all(axis=2)
    if not edge_connected or not fill.any():
        return fill
    count, labels = cv2.connectedComponents(fill.astype(np.uint8), connectivity=8)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    edge = edge[edge > 0]
    return np.isin(labels, edge)


def resolve_exposure_times(
    paths: Sequence[str | os.PathLike[str]], times: Sequence[float | None] | None = None
) -> np.ndarray:
    """Exposure times in seconds: the given (manifest) value, else the file's EXIF.

    Raises
    ------
    HdrMergeError
        A file has neither.
    """
    given = list(times) if times is not None else [None] * len(paths)
    if len(given) != len(paths):
        raise HdrMergeError(f"{len(paths)} bracket files but {len(given)} exposure times")
    out = []
    for path, value in zip(paths, given, strict=True):
        if value is None:
            value = imageio.exposure_time_from_metadata(path)
            if value is None:
                raise HdrMergeError(
                    f"{path}: no exposure_time in the manifest and no EXIF ExposureTime"
                )
        out.append(float(value))
    return np.asarray(out, dtype=np.float64)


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
