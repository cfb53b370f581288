"""The photographs the reconstruction stages read: view names, their HDR files, extra photos.

``reconstruct_cameras`` and ``reconstruct_geometry`` both start from the views of
``scene.views`` and their photographs in ``hdr``; the camera stage also takes the extra photos
of ``photos.reconstruction`` (``photos_for_reconstruction`` in the bundle), named
``extra/<path in folder>`` in the COLMAP model (view names cannot contain ``/``, so the two
never collide). Errors are :class:`relight.pipeline.stage.StageFailure` naming the artifact.
"""

from __future__ import annotations

from pathlib import Path

from relight.core.artifacts.hdr import hdr_path
from relight.core.artifacts.json_files import read_json

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr", ".hdr")
"""File endings of the extra photos used for structure from motion."""
EXTRA_PREFIX = "extra/"
"""Image names of ``photos_for_reconstruction`` in the COLMAP model: ``extra/<path in folder>``."""


def view_names(views_tree: Path) -> list[str]:
    """View names in manifest order, from the ``scene.views`` artifact."""
    data = read_json(views_tree / "views.json", "scene.views")
    return [v["name"] for v in data["views"]]


def view_photos(hdr_tree: Path, names: list[str]) -> dict[str, Path]:
    """View name -> its HDR photograph in the ``hdr`` tree, for every view of ``names``."""
    return {name: hdr_path(hdr_tree, name) for name in names}


def extra_photos(tree: Path) -> dict[str, Path]:
    """Image name -> file of every photo under ``photos_for_reconstruction``."""
    photos = {}
    for path in sorted(tree.rglob("*")):
        rel = path.relative_to(tree).as_posix()
        if path.is_file() and path.suffix.lower() in PHOTO_SUFFIXES and not rel.startswith("."):
            photos[EXTRA_PREFIX + rel] = path
    return photos
