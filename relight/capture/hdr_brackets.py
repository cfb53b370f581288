"""Exposure bracket stacks: the limits, checks and weights an HDR fit and merge share.

Both the camera response fit (:mod:`relight.capture.hdr_response`) and the merge
(:mod:`relight.capture.radiance_map`) start from the same stack and must read it the same way:
uint8 RGB frames of one size with distinct positive exposure times (:func:`validate_stack`),
masks of pixels to ignore (:func:`ignore_stack`), the code values that carry no information (at
or below the black level, at or above the saturation level), the hat weights between them
(:func:`hat_weights`) and the black level itself, fixed or above the stack's floor
(:func:`estimate_black_level`, :func:`resolve_black_levels`), all four at once
(:func:`check_stack`). The exposure times of bracket
files (manifest, else EXIF) are here too (:func:`resolve_exposure_times`). The conventions
(code values ``Z``, times in seconds, relative radiance) are in
:mod:`relight.capture.radiance_map`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from relight.core import imageio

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


class HdrMergeError(ValueError):
    """A bracket stack cannot be calibrated or merged; the message says what and where."""


# --------------------------------------------------------------------------------------------
# Validation


def validate_stack(images: Sequence[np.ndarray], times: Sequence[float]) -> np.ndarray:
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


def ignore_stack(ignore: np.ndarray | None, n: int, shape: tuple[int, int]) -> np.ndarray:
    """Broadcast an ignore mask (H, W) or (P, H, W) to bool (P, H, W)."""
    if ignore is None:
        return np.zeros((n, *shape), dtype=bool)
    mask = np.asarray(ignore, dtype=bool)
    if mask.shape == shape:
        return np.broadcast_to(mask, (n, *shape))
    if mask.shape == (n, *shape):
        return mask
    raise HdrMergeError(f"ignore mask must be {shape} or {(n, *shape)}, got {mask.shape}")


def check_exposed(images: Sequence[np.ndarray], black: int, saturation: int) -> None:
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
    t = validate_stack(images, times)
    height, width = np.shape(images[0])[:2]
    masks = ignore_stack(ignore, len(images), (height, width))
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


def resolve_black_levels(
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


@dataclass(frozen=True)
class CheckedStack:
    """A bracket stack as the fit and the merge read it (:func:`check_stack`).

    Attributes
    ----------
    times : float64 (P,), exposure times, seconds
    ignore : bool (P, H, W), pixels each frame gives no weight
    black_level : int (3,), per channel
    """

    times: np.ndarray
    ignore: np.ndarray
    black_level: np.ndarray


def check_stack(
    images: Sequence[np.ndarray],
    times: Sequence[float],
    ignore: np.ndarray | None,
    black_level: BlackLevel,
    saturation_level: int,
) -> CheckedStack:
    """Check a stack (:func:`validate_stack`), broadcast its ignore mask, resolve its black
    level and make sure some pixel is well exposed; raises HdrMergeError."""
    t = validate_stack(images, times)
    height, width = np.shape(images[0])[:2]
    mask = ignore_stack(ignore, len(images), (height, width))
    black = resolve_black_levels(black_level, saturation_level, images, t, ignore)
    check_exposed(images, int(black.min()), saturation_level)
    return CheckedStack(t, mask, black)


# --------------------------------------------------------------------------------------------
# Exposure times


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
