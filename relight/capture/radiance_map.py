"""HDR radiance maps from LDR exposure brackets: the merge of a stack with a known response.

Grosch, Müller and Kresse (2003) reconstruct light and reflectance from a *linear* HDR photo
of the room; when a view is given as exposure brackets (``views[].exposures`` in the scene
bundle), the ``hdr_merge`` stage makes that photo, after Debevec and Malik (1997, "Recovering
high dynamic range radiance maps from photographs") or Robertson et al. (2003).

Pure functions, arrays in and out (files are :mod:`relight.core.imageio`'s job), in four modules:

=====================================  =====================================================
:mod:`relight.capture.hdr_brackets`    stack checks, hat weights, black level
                                       (:func:`~relight.capture.hdr_brackets.estimate_black_level`),
                                       exposure times (manifest, else EXIF)
:mod:`relight.capture.hdr_response`    inverse camera response ``f^-1`` (256, 3) from a
                                       stack (OpenCV ``CalibrateDebevec`` / ``Robertson``)
                                       with the fit's log residual, and its plot
:mod:`relight.capture.hdr_align`       align hand-held brackets (Ward's median threshold
                                       bitmaps, ``cv2.AlignMTB``); the pure-blue fill of
                                       registered brackets
this module                            :func:`merge_hdr`: radiance map (H, W, 3) + weights,
                                       per-pixel log spread and masks of clipped pixels;
                                       :func:`merge_hdr_opencv`, OpenCV's merge, the
                                       reference :func:`merge_hdr` is tested against
=====================================  =====================================================

Conventions. Images are uint8 (H, W, 3) RGB code values ``Z`` (OpenCV's functions are
per-channel, so RGB order is fine). ``times`` are exposure times in seconds. The response
``X = curve[Z]`` is the relative exposure (radiance x time) producing code value ``Z``,
normalised so that ``curve[128] = 1``; radiance is therefore in *relative units*: the
radiance that gives code value 128 in a 1 s exposure. Code values ``Z <= black_level`` (5,
or per channel above the stack's floor with ``"auto"``, see
:func:`relight.capture.hdr_brackets.estimate_black_level`) or ``Z >= saturation_level`` (250)
carry no weight (hat weights that fall to zero there). A pixel channel with zero weight in
every frame gets a *flagged, bounded* value: the estimate from its least-clipped frame (for a
channel saturated everywhere, the shortest exposure's ``curve[Z] / t``, a lower bound), and is
marked in ``HdrResult.saturated`` / ``HdrResult.black``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence

import cv2
import numpy as np

from relight.capture.hdr_brackets import (
    LDR_LEVELS,
    SATURATION_LEVEL,
    BlackLevel,
    HdrMergeError,
    Method,
    check_stack,
    hat_weights,
    validate_stack,
)
from relight.capture.hdr_response import CameraResponse

log = logging.getLogger(__name__)

_CLOSENESS = np.minimum(np.arange(LDR_LEVELS), 255 - np.arange(LDR_LEVELS)).astype(np.int16)
"""How far each code value is from clipping (0 at 0 and 255): ranks a pixel's frames."""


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


@dataclasses.dataclass
class _FrameSums:
    """Per-pixel running sums over the frames of a stack, all (H, W, 3).

    The weighted mean and variance of ``ln E`` (Welford, float32), Robertson's sums, and the
    least-clipped usable frame seen so far (its closeness to mid-grey, estimate, code value
    and exposure time), the bound a pixel gets when no frame is well exposed.
    """

    w_sum: np.ndarray
    mean: np.ndarray
    m2: np.ndarray
    num: np.ndarray  # Robertson: sum w t curve[Z]
    den: np.ndarray  # Robertson: sum w t^2
    best: np.ndarray  # closeness of the least-clipped usable frame
    best_x: np.ndarray
    best_z: np.ndarray
    best_t: np.ndarray

    @classmethod
    def empty(cls, shape: tuple[int, int, int]) -> _FrameSums:
        zeros = [np.zeros(shape, np.float32) for _ in range(5)]
        return cls(
            *zeros,
            best=np.full(shape, -1, np.int16),
            best_x=np.zeros(shape, np.float32),
            best_z=np.zeros(shape, np.uint8),
            best_t=np.zeros(shape, np.float32),
        )

    def add(
        self,
        z: np.ndarray,
        usable: np.ndarray,
        t: float,
        weights: np.ndarray,
        response: CameraResponse,
        robertson: bool,
    ) -> None:
        """Add one frame: code values ``z`` (H, W, 3), ``usable`` (H, W, 1), time ``t`` s."""
        channel = np.arange(3)
        w = weights[z, channel] * usable
        x = response.log_curve[z, channel] - np.float32(math.log(t))
        w_new = self.w_sum + w
        delta = x - self.mean
        self.mean += np.divide(w, w_new, out=np.zeros_like(w), where=w_new > 0) * delta
        self.m2 += w * delta * (x - self.mean)
        self.w_sum = w_new
        if robertson:
            self.num += w * np.float32(t) * response.curve[z, channel]
            self.den += w * np.float32(t**2)
        c = np.where(usable, _CLOSENESS[z], -1)
        # Ties (all frames at 255, or all at 0) go to the tightest bound: the shortest
        # exposure for bright values (lower bound), the longest for dark ones (upper bound).
        t_j = np.float32(t)
        tighter = np.where(z >= LDR_LEVELS // 2, t_j < self.best_t, t_j > self.best_t)
        better = (c > self.best) | ((c == self.best) & (c >= 0) & tighter)
        self.best = np.where(better, c, self.best)
        self.best_x = np.where(better, x, self.best_x)
        self.best_z = np.where(better, z, self.best_z)
        self.best_t = np.where(better, t_j, self.best_t)

    def result(self, method: Method, black_levels: np.ndarray, saturation_level: int) -> HdrResult:
        """Radiance where some frame is well exposed; a flagged bound from the least-clipped one."""
        has_weight = self.w_sum > 0
        if method == "debevec":
            radiance = np.exp(self.mean)
        else:
            radiance = np.divide(
                self.num, self.den, out=np.zeros_like(self.num), where=self.den > 0
            )
        radiance = np.where(has_weight, radiance, np.exp(self.best_x))
        seen = self.best >= 0
        radiance = np.where(seen, radiance, 0.0).astype(np.float32)
        variance = np.divide(self.m2, self.w_sum, out=np.zeros_like(self.m2), where=has_weight)
        clipped = ~has_weight & seen
        return HdrResult(
            radiance=radiance,
            weight=self.w_sum,
            log_std=np.sqrt(variance.clip(0)).astype(np.float32),
            valid=has_weight.all(axis=2),
            saturated=(clipped & (self.best_z >= saturation_level)).any(axis=2),
            black=(clipped & (self.best_z <= black_levels)).any(axis=2),
            no_data=~seen.any(axis=2),
            method=method,
            black_level=black_levels,
        )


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
    response : the camera's inverse response
        (:func:`relight.capture.hdr_response.calibrate_response`)
    method : "debevec": ``ln E = sum w (ln curve[Z] - ln t) / sum w``; "robertson":
        ``E = sum w t curve[Z] / sum w t^2`` (the least-squares estimate in linear units)
    ignore : bool (H, W) or (P, H, W): pixels to give zero weight (registration border,
        alignment fill)
    black_level : code value(s) at or below which a frame is unused: an int, one per channel,
        or "auto" (:func:`relight.capture.hdr_brackets.estimate_black_level`: 5 unless the
        stack has a raised floor)
    saturation_level : code value at or above which a frame is unused. With ``black_level=0,
        saturation_level=255`` the weights are Debevec & Malik's hat ``min(Z, 255 - Z)``, as
        in OpenCV 5's ``MergeDebevec``

    Returns
    -------
    HdrResult
        Radiance in relative units with weights, per-pixel log spread and clipping masks.
    """
    if method not in ("debevec", "robertson"):
        raise HdrMergeError(f"unknown merge method {method!r} (debevec or robertson)")
    stack = check_stack(images, times, ignore, black_level, saturation_level)
    black_levels = stack.black_level
    weights = hat_weights(black_levels, saturation_level)

    # Accumulate each frame's estimate
    sums = _FrameSums.empty((*np.shape(images[0])[:2], 3))
    for j, image in enumerate(images):
        usable = ~stack.ignore[j][:, :, None]
        sums.add(
            np.asarray(image), usable, stack.times[j], weights, response, method == "robertson"
        )
    result = sums.result(method, black_levels, saturation_level)
    log.info(
        "merged %d brackets (%s, black level %s): %d valid, %d saturated, %d black, "
        "%d without data pixels",
        len(images),
        method,
        black_levels.tolist(),
        result.n_valid,
        result.n_saturated,
        result.n_black,
        int(result.no_data.sum()),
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
