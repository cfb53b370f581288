"""Which polygon a known reflectance belongs to, when the user outlines it in a photograph.

Grosch, Müller, Kresse 2003, section 2.3 anchor the inversion on one surface of known
reflectance. The bundle names that polygon, or outlines it in a view (``known_reflectance``:
``view`` and ``pixels``, an image polygon); then it is the polygon most of the pixels inside
the outline see.
"""

from __future__ import annotations

import logging

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.mesh_io import PolygonMesh
from relight.inverse.definitions import InverseRadiosityError

logger = logging.getLogger(__name__)

MIN_AGREEMENT = 0.8
"""Below this share of the outlined pixels seeing the chosen polygon, a warning says so."""


def pixels_inside(centers: np.ndarray, outline_px: np.ndarray) -> np.ndarray:
    """bool (N,): the pixel centres (N, 2) inside an image polygon (K, 2), even-odd rule."""
    inside = np.zeros(len(centers), bool)
    for a, b in zip(outline_px, np.roll(outline_px, -1, axis=0), strict=True):
        crosses = (a[1] > centers[:, 1]) != (b[1] > centers[:, 1])
        t = (centers[:, 1] - a[1]) / np.where(b[1] != a[1], b[1] - a[1], 1.0)
        inside ^= crosses & (centers[:, 0] < a[0] + t * (b[0] - a[0]))
    return inside


def outlined_polygon(mesh: PolygonMesh, camera: ViewCamera, outline_px: np.ndarray) -> int:
    """Index of the polygon that most pixels inside the image polygon ``outline_px`` (K, 2)
    see; :class:`InverseRadiosityError` if none is inside or none sees the geometry."""
    from relight.transport.raycast import RayCaster

    centers = camera.pixel_centers()
    inside = pixels_inside(centers, np.asarray(outline_px, dtype=np.float64))
    if not inside.any():
        raise InverseRadiosityError(
            "known_reflectance.pixels: the image polygon contains no pixel centre"
        )
    hits = RayCaster(mesh.vertices, mesh.faces).intersect(*camera.pixel_rays(centers[inside]))
    faces = hits.prim_id[hits.hit]
    if faces.size == 0:
        raise InverseRadiosityError("known_reflectance.pixels: no pixel inside sees the geometry")
    votes = np.bincount(mesh.face_polygon[faces], minlength=len(mesh.polygon_names))
    k = int(np.argmax(votes))
    if votes[k] < MIN_AGREEMENT * faces.size:
        logger.warning(
            "known_reflectance.pixels: only %.0f%% of the pixels see polygon %r",
            100 * votes[k] / faces.size,
            mesh.polygon_names[k],
        )
    return k
