"""HDR radiance maps from LDR exposure brackets: camera response, merge, alignment.

Grosch, Müller and Kresse (2003) reconstruct light and reflectance from a *linear* HDR photo
of the room; when a view is given as exposure brackets (``views[].exposures`` in the scene
bundle), this module makes that photo, after Debevec and Malik (1997, "Recovering high
dynamic range radiance maps from photographs") or Robertson et al. (2003).

Pure functions, arrays in and out (files are :mod:`relight.core.imageio`'s job):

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

Modules: :mod:`relight.capture.hdr_brackets` (stack checks, weights, black level, exposure times),
:mod:`relight.capture.hdr_response` (the response fit and its plot),
:mod:`relight.capture.hdr_align`
(alignment, registration fill) and this one (the merge). Every name above stays importable
from here.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence

import cv2
import numpy as np

from relight.capture.hdr_align import (
    MTB_MIN_LEVEL_PX,
    Alignment,
    align_mtb,
    detect_registration_border,
)
from relight.capture.hdr_brackets import (
    BLACK_LEVEL,
    DUPLICATE_TIME_RTOL,
    FLOOR_MARGIN,
    FLOOR_MAX,
    FLOOR_PERCENTILE,
    LDR_LEVELS,
    SATURATION_LEVEL,
    BlackLevel,
    HdrMergeError,
    Method,
    check_exposed,
    estimate_black_level,
    hat_weights,
    ignore_stack,
    resolve_black_levels,
    resolve_exposure_times,
    validate_stack,
)
from relight.capture.hdr_response import (
    DEBEVEC_LAMBDA,
    MIN_CALIBRATION_PIXELS,
    CameraResponse,
    calibrate_response,
    plot_response,
)

__all__ = [
    "BLACK_LEVEL",
    "DEBEVEC_LAMBDA",
    "DUPLICATE_TIME_RTOL",
    "FLOOR_MARGIN",
    "FLOOR_MAX",
    "FLOOR_PERCENTILE",
    "LDR_LEVELS",
    "MIN_CALIBRATION_PIXELS",
    "MTB_MIN_LEVEL_PX",
    "SATURATION_LEVEL",
    "Alignment",
    "BlackLevel",
    "CameraResponse",
    "HdrMergeError",
    "HdrResult",
    "Method",
    "align_mtb",
    "calibrate_response",
    "detect_registration_border",
    "estimate_black_level",
    "hat_weights",
    "merge_hdr",
    "merge_hdr_opencv",
    "plot_response",
    "resolve_exposure_times",
]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# Results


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
    t = validate_stack(images, times)
    if method not in ("debevec", "robertson"):
        raise HdrMergeError(f"unknown merge method {method!r} (debevec or robertson)")
    height, width = np.shape(images[0])[:2]
    mask = ignore_stack(ignore, len(images), (height, width))
    black_levels = resolve_black_levels(black_level, saturation_level, images, t, ignore)
    check_exposed(images, int(black_levels.min()), saturation_level)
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
    t = validate_stack(images, times).astype(np.float32)
    curve = response.curve.reshape(LDR_LEVELS, 1, 3)
    merger = cv2.createMergeDebevec() if method == "debevec" else cv2.createMergeRobertson()
    images = [np.ascontiguousarray(im) for im in images]
    return np.asarray(merger.process(images, t, curve), dtype=np.float32)
