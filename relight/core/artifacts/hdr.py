"""The ``hdr`` artifact: one linear HDR photograph per view, ``<view><ext>``.

Every stage that compares with or measures the photographs (patch radiosity, the re-render
check, object insertion, the light's refinement) finds a view's photograph through these
functions, so the file layout and its errors are written once.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from relight.pipeline.stage import StageFailure

if TYPE_CHECKING:
    import numpy as np

    from relight.core.cameras import ViewCamera

HDR_SUFFIXES = (".exr", ".hdr", ".tif", ".tiff", ".pfm")
"""File endings of an HDR photograph, in the order they are looked for."""


def hdr_path(tree: Path, view: str) -> Path:
    """The file of view ``view``'s HDR photograph in an ``hdr`` tree."""
    tree = Path(tree)
    for suffix in HDR_SUFFIXES:
        path = tree / f"{view}{suffix}"
        if path.is_file():
            return path
    names = sorted(p.name for p in tree.iterdir())
    raise StageFailure(f"hdr: no HDR photograph of view {view!r} (the artifact holds {names})")


def read_view_photo(tree: Path, view: str, camera: ViewCamera) -> np.ndarray:
    """float32 (H, W, 3): view ``view``'s HDR photograph, checked against its camera's size."""
    from relight.core.imageio import ImageReadError, read_image

    try:
        photo = read_image(hdr_path(tree, view), rgb=True)
    except ImageReadError as exc:
        raise StageFailure(f"hdr: {exc}") from None
    if photo.shape[:2] != (camera.height, camera.width):
        raise StageFailure(
            f"hdr: {view} is {photo.shape[1]}x{photo.shape[0]} but its camera "
            f"{camera.width}x{camera.height}"
        )
    return photo
