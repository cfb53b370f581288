"""The ``cameras`` artifact: a COLMAP model folder (text or binary), one image per view."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from relight.pipeline.stage import StageFailure

if TYPE_CHECKING:
    from relight.core.cameras import ViewCamera


def load_camera_model(tree: Path) -> dict[str, ViewCamera]:
    """Every view's camera of a ``cameras`` artifact, by view name (= image name)."""
    from relight.core.cameras import CameraModelError, load_cameras

    try:
        return load_cameras(tree)
    except CameraModelError as exc:
        raise StageFailure(f"cameras: {exc}") from None
