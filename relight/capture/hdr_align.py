"""Registering brackets: hand-held stacks aligned by translation, and the fill of registered ones.

:func:`align_mtb` shifts hand-held brackets onto a reference frame with Ward's (2003) median
threshold bitmaps (``cv2.AlignMTB``) and reports the shifts and the pixels moved in from
outside; :func:`detect_registration_border` finds the pure-blue fill that stacks registered
elsewhere (Debevec's memorial scans) put where a frame has no data. Both give masks the fit
and the merge take as ``ignore``; neither touches the code values' meaning.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence

import cv2
import numpy as np

from relight.capture.hdr_brackets import HdrMergeError

log = logging.getLogger(__name__)

MTB_MIN_LEVEL_PX = 8
"""Smallest side of the coarsest MTB pyramid level."""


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
