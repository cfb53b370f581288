"""What every exporter writes: the room's polygons, their recovered reflectance, the light
and the cameras, in the bundle's world frame (metres) and photo-radiance units.

The light's photometric scale is that of ``light.ies``
(:func:`relight.core.photometry.light_table`): candela values per 1000 lm, and
``photo_units_per_candela`` (photo radiance x m^2 per file candela) converts them back to the
photographs' units, so a renderer given the file and that factor reproduces the photographs'
radiance. ``rgb_ratio`` is the light's colour (flux of R, G, B over the flux of Y).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.light import Light
from relight.core.mesh_io import PolygonMesh
from relight.core.photometry import PhotometricTable, light_table

POINT_LIGHT_RADIUS_M = 0.005
"""Sphere radius written for a point light (no extent) where a format needs one."""


@dataclass(frozen=True)
class InsertedObject:
    """A virtual object of the run's render: triangles in world metres and its RGB albedo."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    rgb: tuple[float, float, float]


@dataclass(frozen=True)
class ExportScene:
    """The room as the exporters read it.

    mesh : the polygons (world metres), ``rho`` (K, 3) their diffuse reflectance
    light : position, extent, goniometric, ``luminaire_from_world``
    table : the scalar candela table of ``light.ies`` (relative: per 1000 lm)
    cameras : every view's camera by name; objects : the run's inserted objects
    """

    mesh: PolygonMesh
    rho: np.ndarray
    light: Light
    table: PhotometricTable
    cameras: dict[str, ViewCamera]
    objects: list[InsertedObject] = field(default_factory=list)

    @property
    def photo_units_per_candela(self) -> float:
        """Photo radiance x m^2 per candela of the IES file (``_RELIGHT_UNITS``)."""
        return float(self.table.keywords["_RELIGHT_UNITS"])

    @property
    def rgb_ratio(self) -> np.ndarray:
        """The light's colour: flux of R, G, B over the flux of luminance Y (Y of it is 1)."""
        return np.asarray([float(v) for v in self.table.keywords["_RELIGHT_RGB"].split()])

    @property
    def light_radius_m(self) -> float:
        """Radius of the sphere standing for the light: half its largest extent."""
        r = 0.5 * float(np.max(self.light.extent_m))
        return r if r > 0 else POINT_LIGHT_RADIUS_M

    def polygon_triangles(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Polygon k as its own mesh: vertices (V, 3) and faces (F, 3) indexing them."""
        faces = self.mesh.faces[self.mesh.face_polygon == k]
        used, inverse = np.unique(faces, return_inverse=True)
        return self.mesh.vertices[used], inverse.reshape(-1, 3)


def identifier(name: str, prefix: str = "p") -> str:
    """A name valid as a USD prim / Python identifier: other characters become ``_``."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return out if re.match(r"[A-Za-z_]", out) else f"{prefix}_{out}"


def load_export_scene(
    mesh: PolygonMesh,
    rho: np.ndarray,
    light: Light,
    cameras: dict[str, ViewCamera],
    objects: list[InsertedObject] | None = None,
) -> ExportScene:
    """An :class:`ExportScene` with the light's table as ``light.ies`` holds it."""
    gonio = light.goniometric
    if not hasattr(gonio, "gamma_deg"):
        raise ValueError("exports need a tabulated goniometric (the light artifact's)")
    return ExportScene(
        mesh, np.asarray(rho, float), light, light_table(gonio), cameras, objects or []
    )
