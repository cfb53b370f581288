"""Annotated shadow pixels -> 3D shadow lines and shadow planes (section 2.4).

Grosch, Müller, Kresse 2003, section 2.4: the user marks a shadow corner and the vertex casting
it (a *shadow line*), or a shadow edge and the edge casting it (a *shadow plane*). A shadow
pixel becomes a 3D point where its camera ray meets the geometry. When that first hit lies on
the occluder itself (the polygons connected to the occluding vertex or edge), the shadow corner
may be hidden behind its occluder, so the first hit beyond the occluder is a second candidate
(:class:`Candidate`, ``behind``): :mod:`relight.light.annotation_fit` fits every combination
and keeps the best.

For the 3D fit the noise of a shadow point is ``annotation_noise_px × distance / focal /
cos(incidence)`` metres: the along-view spread on a tilted surface, an upper bound of the
isotropic one. The image fit (:mod:`relight.light.image_fit`) gets the same pixels with the
plane of their receiving surface.

The annotations are the bundle's ``light`` block: ``shadow_lines`` (``view``, ``vertex``,
``shadow_pixel``) and ``shadow_planes`` (``view``, ``edge``, ``shadow_pixels``), where a
POINT (vertex, edge end) is ``[x, y, z]`` world metres or ``{view, pixel}``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.mesh_io import PolygonMesh
from relight.light.image_fit import ImageShadowLine, ImageShadowPlane
from relight.light.shadow_constraints import ShadowLine, ShadowPlane

MAX_SKIPS = 3
"""At most this many hits on the occluder are skipped to reach a surface beyond it."""
POINT_TOLERANCE_M = 1e-4
"""Mesh vertices closer than this to a point are at that point (the occluder's corners)."""
MIN_COS = 0.1
"""The incidence cosine of a shadow point's noise is floored at this (grazing rays)."""
SKIP_M = 1e-4
"""A ray skipping a hit on the occluder starts again this far beyond it."""


class AnnotationError(ValueError):
    """An annotation that names no view, lies outside its photograph or sees no surface (the
    message says which, as ``light.shadow_lines[i]...``)."""


class AnnotationScene:
    """The geometry with Embree, the cameras, and the polygons around each mesh vertex."""

    def __init__(self, mesh: PolygonMesh, cameras: dict[str, ViewCamera]) -> None:
        from relight.transport.raycast import RayCaster

        self.mesh = mesh
        self.cameras = cameras
        self.caster = RayCaster(mesh.vertices, mesh.faces)
        self.normals = np.asarray(self.caster.face_normals, dtype=np.float64)

    def camera(self, view: str, where: str) -> ViewCamera:
        if view not in self.cameras:
            raise AnnotationError(f"{where}: view {view!r} is not in the camera model")
        return self.cameras[view]

    def polygons_at(self, point: np.ndarray) -> set[int]:
        """Polygons having a triangle corner at ``point`` (within 0.1 mm)."""
        near = np.linalg.norm(self.mesh.vertices - point, axis=1) < POINT_TOLERANCE_M
        faces = np.flatnonzero(near[self.mesh.faces].any(axis=1))
        return {int(p) for p in self.mesh.face_polygon[faces]}

    def occluder(self, points: list[np.ndarray]) -> set[int]:
        """The polygons connected (by shared corner positions) to those at ``points``."""
        component: set[int] = set().union(*(self.polygons_at(p) for p in points))
        frontier = set(component)
        while frontier:
            corners = self.mesh.vertices[
                self.mesh.faces[np.isin(self.mesh.face_polygon, list(frontier))]
            ].reshape(-1, 3)
            found: set[int] = set()
            for corner in np.unique(np.round(corners, 5), axis=0):
                found |= self.polygons_at(corner)
            frontier = found - component
            component |= frontier
        return component

    def surface_point(
        self, view: str, pixel: np.ndarray, where: str, exclude: set[int] = frozenset()
    ) -> tuple[np.ndarray, float, int, np.ndarray]:
        """The first surface point of a pixel's ray not on an excluded polygon, its 1-sigma
        noise per pixel (metres), how many hits were skipped, and the surface's unit normal."""
        cam = self.camera(view, where)
        u, v = float(pixel[0]), float(pixel[1])
        if not (0 <= u <= cam.width and 0 <= v <= cam.height):
            raise AnnotationError(
                f"{where}: pixel ({u}, {v}) is outside {view} ({cam.width}x{cam.height})"
            )
        origin, direction = cam.pixel_rays(np.array([[u, v]]))
        tnear, skipped = 0.0, 0
        while True:
            hits = self.caster.intersect(origin, direction, tnear=tnear)
            if not np.isfinite(hits.t[0]):
                raise AnnotationError(
                    f"{where}: the ray of pixel ({u}, {v}) in {view} hits no surface"
                )
            face = int(hits.prim_id[0])
            t = float(hits.t[0])
            if int(self.mesh.face_polygon[face]) not in exclude or skipped >= MAX_SKIPS:
                break
            skipped += 1
            tnear = t + SKIP_M
        point = origin[0] + t * direction[0]
        cos = abs(float(self.normals[face] @ direction[0]))
        sigma_per_px = t / cam.focal_px() / max(cos, MIN_COS)
        return point, sigma_per_px, skipped, self.normals[face]

    def point(self, spec: list | dict, where: str) -> np.ndarray:
        """A POINT of the bundle: [x, y, z] world metres, or {view, pixel}."""
        if isinstance(spec, dict):
            return self.surface_point(spec["view"], spec["pixel"], where)[0]
        return np.asarray(spec, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Candidate:
    """One reading of an annotation: the 3D constraint (``ShadowLine``/``ShadowPlane``) for
    :mod:`relight.light.shadow_fit`, the same pixels with their receiving planes for
    :mod:`relight.light.image_fit`, and whether the shadow points lie behind the occluder."""

    constraint: ShadowLine | ShadowPlane
    image: ImageShadowLine | ImageShadowPlane
    behind: bool


def _candidates(scene: AnnotationScene, view: str, pixels, where: str, occluder: set[int]):
    """[(points (k,3), normals (k,3), sigma_per_px, behind_occluder)]: the first hits, and
    the first hits beyond the occluder where they differ."""
    first = [scene.surface_point(view, px, where) for px in pixels]
    options = [first]
    beyond = [scene.surface_point(view, px, where, occluder) for px in pixels]
    if any(b[2] for b in beyond):
        options.append(beyond)
    return [
        (np.array([h[0] for h in hits]), np.array([h[3] for h in hits]),
         max(h[1] for h in hits), k == 1)
        for k, hits in enumerate(options)
    ]  # fmt: skip


def _line_candidates(i: int, entry: dict, scene: AnnotationScene, noise_px: float):
    """The readings of shadow line i of the annotations."""
    where = f"light.shadow_lines[{i}]"
    vertex = scene.point(entry["vertex"], f"{where}.vertex")
    pixel = np.asarray(entry["shadow_pixel"], dtype=np.float64)
    cam = scene.camera(entry["view"], where)
    options = _candidates(scene, entry["view"], [pixel], where, scene.occluder([vertex]))
    return [
        Candidate(
            ShadowLine(shadow_point=pts[0], vertex=vertex, sigma_m=noise_px * sigma),
            ImageShadowLine(cam, pixel, vertex, pts[0], nrm[0]),
            behind,
        )
        for pts, nrm, sigma, behind in options
    ]


def _plane_candidates(i: int, entry: dict, scene: AnnotationScene, noise_px: float):
    """The readings of shadow plane i of the annotations."""
    where = f"light.shadow_planes[{i}]"
    edge = np.array([scene.point(p, f"{where}.edge[{k}]") for k, p in enumerate(entry["edge"])])
    pixels = np.asarray(entry["shadow_pixels"], dtype=np.float64).reshape(-1, 2)
    cam = scene.camera(entry["view"], where)
    options = _candidates(scene, entry["view"], pixels, where, scene.occluder(list(edge)))
    return [
        Candidate(
            ShadowPlane(edge=edge, shadow_points=pts, sigma_m=noise_px * sigma),
            ImageShadowPlane(cam, pixels, edge, pts, nrm),
            behind,
        )
        for pts, nrm, sigma, behind in options
    ]


def constraint_candidates(
    annotations: dict, scene: AnnotationScene, noise_px: float
) -> tuple[list[list[Candidate]], list[list[Candidate]]]:
    """Per constraint (lines, then planes) its :class:`Candidate` readings."""
    lines = [
        _line_candidates(i, e, scene, noise_px)
        for i, e in enumerate(annotations.get("shadow_lines", []))
    ]
    planes = [
        _plane_candidates(i, e, scene, noise_px)
        for i, e in enumerate(annotations.get("shadow_planes", []))
    ]
    return lines, planes


def annotation_windows(annotations: dict, views: list[str]) -> list[list[np.ndarray]]:
    """Per view, the annotated shadow pixels (k, 2) of each of its shadow lines and planes:
    where the photometric refinement looks (:func:`relight.light.refine.refine_light_position`
    ``annotations``)."""
    entries = annotations.get("shadow_lines", []) + annotations.get("shadow_planes", [])
    return [
        [
            np.array(e.get("shadow_pixels", [e.get("shadow_pixel")]), float)
            for e in entries
            if e["view"] == n
        ]
        for n in views
    ]
