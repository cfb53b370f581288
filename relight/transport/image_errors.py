"""Relative error of an image against a reference, per pixel and per block.

The measure of the re-render check (issue 3) and of every comparison with Mitsuba in the tests
and benchmarks: ``|a - b| / max(b, floor)`` where the reference is above a floor, so dark
values do not dominate, and the same on block means, where the Monte Carlo noise of both
images averages out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class ImageCompareError(ValueError):
    """Images that cannot be compared (shapes, NaN, a black reference)."""


FLOOR_FRACTION = 0.01
"""Reference values below this fraction of the reference's 99th percentile are not compared."""


@dataclass(frozen=True)
class ImageErrors:
    """Relative error of an image against a reference (see :func:`image_errors`).

    Attributes
    ----------
    pixel : float, mean over pixels and channels of |a - b| / max(b, floor)
    block : float, the same for the means of ``block`` x ``block`` pixel blocks
    block_signed : float, mean of (A - B) / max(B, floor) over blocks (a bias indicator)
    block_p90, block_max : float, 90th percentile and maximum of the block errors
    masked_block : float or None, ``block`` over the blocks wholly inside ``mask``
    floor : float, the floor used, reference units
    pixels, blocks, masked_blocks : int, how many values were compared
    pixel_map : float32 (H, W), per-pixel error averaged over channels (0 where not compared)
    """

    pixel: float
    block: float
    block_signed: float
    block_p90: float
    block_max: float
    masked_block: float | None
    floor: float
    pixels: int
    blocks: int
    masked_blocks: int
    pixel_map: np.ndarray


def image_errors(
    image: np.ndarray,
    reference: np.ndarray,
    *,
    block: int = 8,
    valid: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    floor_fraction: float = FLOOR_FRACTION,
) -> ImageErrors:
    """Robust relative error of ``image`` against ``reference``, per pixel and per block.

    The relative error of a value is ``|a - b| / max(b, floor)`` with ``floor =
    floor_fraction x`` the 99th percentile of the reference, counted only where ``b > floor``
    (dark values would dominate a plain ratio; a percentile, not the maximum, so one hot pixel
    does not set the scale). The same measure between two renders of one scene with different
    seeds is the reference's noise floor. Blocks are the means of ``block`` x ``block`` pixels
    (the image is cropped to whole blocks); blocks with a pixel outside ``valid`` are skipped.

    Parameters
    ----------
    image, reference : float (H, W, 3) (or (H, W)), linear, the same units
    block : int >= 1, block size in pixels
    valid : optional bool (H, W): pixels to compare (e.g. ``ViewRender.covered``)
    mask : optional bool (H, W): a region whose wholly-inside blocks are also reported
    floor_fraction : float in (0, 1)

    Returns
    -------
    ImageErrors
    """
    a = np.asarray(image, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape or a.ndim not in (2, 3):
        raise ImageCompareError(
            f"image and reference must be equal (H, W[, C]) arrays, got {a.shape}, {b.shape}"
        )
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ImageCompareError("image or reference has NaN or inf values")
    h, w, _ = a.shape
    ok = np.ones((h, w), bool) if valid is None else np.asarray(valid, bool)
    floor = floor_fraction * float(np.percentile(b[ok], 99)) if ok.any() else 0.0
    if not floor > 0:
        raise ImageCompareError("the reference is black where compared: no relative error defined")

    # Per pixel: |a - b| / max(b, floor) where b > floor
    use = (b > floor) & ok[..., None]
    rel = np.abs(a - b) / np.maximum(b, floor)
    pixel_map = np.where(use, rel, 0.0).sum(axis=2) / np.maximum(use.sum(axis=2), 1)
    blocks = _block_errors(a, b, ok, mask, block, floor)
    return ImageErrors(
        pixel=float(rel[use].mean()),
        block=blocks.mean,
        block_signed=blocks.signed,
        block_p90=blocks.p90,
        block_max=blocks.max,
        masked_block=blocks.masked,
        floor=floor,
        pixels=int(use.any(axis=2).sum()),
        blocks=blocks.count,
        masked_blocks=blocks.masked_count,
        pixel_map=pixel_map.astype(np.float32),
    )


@dataclass(frozen=True)
class _BlockErrors:
    """The block part of :class:`ImageErrors`."""

    mean: float
    signed: float
    p90: float
    max: float
    count: int
    masked: float | None
    masked_count: int


def _block_errors(
    a: np.ndarray, b: np.ndarray, ok: np.ndarray, mask: np.ndarray | None, block: int, floor: float
) -> _BlockErrors:
    """Relative errors of the means of ``block`` x ``block`` pixel blocks wholly in ``ok``
    (the image cropped to whole blocks), and of those wholly inside ``mask``."""
    h, w, _ = a.shape
    hb, wb = h // block, w // block
    crop = (slice(0, hb * block), slice(0, wb * block))
    means = lambda x: x[crop].reshape(hb, block, wb, block, -1).mean(axis=(1, 3))  # noqa: E731
    A, B = means(a), means(b)
    whole = ok[crop].reshape(hb, block, wb, block).all(axis=(1, 3))
    use_b = (B > floor) & whole[..., None]
    brel = np.abs(A - B) / np.maximum(B, floor)
    signed = (A - B) / np.maximum(B, floor)
    masked = None
    n_masked = 0
    if mask is not None:
        inside = np.asarray(mask, bool)[crop].reshape(hb, block, wb, block).all(axis=(1, 3))
        sel = use_b & inside[..., None]
        n_masked = int(sel.any(axis=2).sum())
        masked = float(brel[sel].mean()) if sel.any() else None
    return _BlockErrors(
        mean=float(brel[use_b].mean()),
        signed=float(signed[use_b].mean()),
        p90=float(np.percentile(brel[use_b], 90)),
        max=float(brel[use_b].max()),
        count=int(use_b.any(axis=2).sum()),
        masked=masked,
        masked_count=n_masked,
    )
