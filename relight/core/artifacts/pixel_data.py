"""The ``pixel_data`` artifact: a view's Pixel Data Array and its pixel-shaft hierarchy on disk.

Grosch, Müller, Kresse 2003 (section 3.1) keep per pixel what an object insertion needs
(:mod:`relight.insertion.pixel_data_array`, whose module docstring lists the arrays); stored,
a re-render starts without re-reading the scene. The folder holds (:mod:`.arrays`):

============================  ==============================================================
``<name>.npy``                one per array of :data:`relight.insertion.pixel_data_array.ARRAYS`
                              (H, W, ...), loaded memory-mapped read-only: a re-render
                              touches only the pages of the pixels it changes
``shaft_level<k>_min.npy``    float64 (h_k, w_k, 3) node boxes of hierarchy level k, and
``shaft_level<k>_max.npy``    (inf / -inf where a node sees nothing)
``pixel_data.json``           :data:`FORMAT`, shape, shadow rays, ray offset, light box, the
                              indirect method, the scene digest, the hierarchy's block size,
                              levels, padding and light box, and the memory figures
============================  ==============================================================
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from relight.core.artifacts.arrays import load_array, read_header, save_arrays, write_header

if TYPE_CHECKING:
    from relight.insertion.pixel_data_array import PixelData
    from relight.insertion.shaft_hierarchy import ShaftHierarchy

FORMAT = "relight-pixel-data/1"
"""The ``format`` of ``pixel_data.json``."""

OPTIONAL = ("scene_free",)
"""Arrays an older Pixel Data Array may lack (read as all False: nothing skipped)."""

ABSENT_OK = ("light_intensity",)
"""Arrays a Pixel Data Array may lack altogether (not kept: the update computes them)."""


def save_pixel_data(data: PixelData, directory: Path) -> None:
    """Write ``data`` as one ``.npy`` per array, the hierarchy's levels, and a JSON header."""
    directory = Path(directory)
    h = data.hierarchy
    save_arrays(directory, data.arrays)
    for k, (lo, hi) in enumerate(zip(h.level_min, h.level_max, strict=True)):
        np.save(directory / f"shaft_level{k}_min.npy", lo)
        np.save(directory / f"shaft_level{k}_max.npy", hi)
    meta = {
        "format": FORMAT,
        "height": h.shape[0],
        "width": h.shape[1],
        "shadow_rays": data.shadow_rays,
        "ray_offset_m": data.ray_offset_m,
        "light_position": data.light_position.tolist(),
        "light_extent": data.light_extent.tolist(),
        "indirect_method": data.indirect_method,
        "scene_digest": data.scene_digest,
        "hierarchy": {
            "block_size": h.block_size,
            "levels": h.levels,
            "pad_m": h.pad_m,
            "light_min": h.light_min.tolist(),
            "light_max": h.light_max.tolist(),
        },
        "memory_bytes": data.memory_bytes,
        "bytes_per_pixel": data.bytes_per_pixel,
    }
    write_header(directory / "pixel_data.json", meta)


def load_pixel_data(directory: Path, mmap: bool = True) -> PixelData:
    """Read what :func:`save_pixel_data` wrote; arrays memory-mapped read-only if ``mmap``.

    Raises
    ------
    relight.insertion.pixel_data_array.PixelDataError
        Missing or unreadable files, a wrong format tag, arrays of the wrong shape.
    """
    from relight.insertion.pixel_data_array import PixelData, PixelDataError

    directory = Path(directory)
    meta = read_header(directory / "pixel_data.json", FORMAT, PixelDataError, "Pixel Data header")
    arrays = _load_arrays(directory, (int(meta["height"]), int(meta["width"])), mmap)
    return PixelData(
        arrays=arrays,
        hierarchy=_load_hierarchy(directory, meta, arrays, mmap),
        shadow_rays=int(meta["shadow_rays"]),
        ray_offset_m=float(meta["ray_offset_m"]),
        light_position=np.asarray(meta["light_position"], np.float64),
        light_extent=np.asarray(meta["light_extent"], np.float64),
        indirect_method=str(meta.get("indirect_method", "")),
        scene_digest=str(meta.get("scene_digest", "")),
    )


def _load_arrays(directory: Path, shape: tuple[int, int], mmap: bool) -> dict[str, np.ndarray]:
    """The per-pixel arrays, each checked to be (H, W, ...) (see :data:`OPTIONAL`,
    :data:`ABSENT_OK` for those a folder may lack)."""
    from relight.insertion.pixel_data_array import ARRAYS, PixelDataError

    H, W = shape
    arrays = {}
    for name in ARRAYS:
        path = directory / f"{name}.npy"
        if name in ABSENT_OK and not path.exists():
            continue
        if name in OPTIONAL and not path.exists():
            arrays[name] = np.zeros((H, W), ARRAYS[name])
            continue
        arr = load_array(path, PixelDataError, "Pixel Data array", mmap)
        if arr.shape[:2] != (H, W):
            raise PixelDataError(f"{path}: shape {arr.shape}, expected ({H}, {W}, ...)")
        arrays[name] = arr
    return arrays


def _load_hierarchy(
    directory: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray], mmap: bool
) -> ShaftHierarchy:
    """The shaft hierarchy: its node boxes per level and the header's light box, over the
    arrays' ``point`` and ``valid``."""
    from relight.insertion.pixel_data_array import PixelDataError
    from relight.insertion.shaft_hierarchy import ShaftHierarchy

    hm = meta["hierarchy"]
    levels = int(hm["levels"])

    def level(k: int, side: str) -> np.ndarray:
        path = directory / f"shaft_level{k}_{side}.npy"
        return load_array(path, PixelDataError, "Pixel Data array", mmap)

    return ShaftHierarchy(
        shape=(int(meta["height"]), int(meta["width"])),
        block_size=int(hm["block_size"]),
        light_min=np.asarray(hm["light_min"], np.float64),
        light_max=np.asarray(hm["light_max"], np.float64),
        level_min=tuple(level(k, "min") for k in range(levels)),
        level_max=tuple(level(k, "max") for k in range(levels)),
        points=arrays["point"],
        valid=arrays["valid"],
        pad_m=float(hm["pad_m"]),
    )
