"""Body of the ``light_position`` stage: annotated shadow pixels -> 3D shadow lines and
planes -> the least-squares light position (paper section 2.4, ``stages/light_fit.py``) ->
its maximum-likelihood polish in the image (``stages/light_image_fit.py``) -> the photometric
refinement from the photographs' shadows (``stages/light_refine.py``).

A shadow pixel becomes a 3D point where its camera ray meets the geometry. When that first
hit lies on the occluder itself (the polygons connected to the occluding vertex or edge), the
shadow corner may be hidden behind its occluder, so the first hit beyond the occluder is a
second candidate. Every combination of candidates is fitted and the one with the fewest
outliers, then the smallest residual, wins (first hits win ties); the figures count the
shadow points taken from behind an occluder.

For the 3D fit the noise of a shadow point is ``annotation_noise_px × distance / focal /
cos(incidence)`` metres: the along-view spread on a tilted surface, an upper bound of the
isotropic one. The image fit then weighs the inliers' pixels by their actual sensitivity
(``annotation_noise_px`` per pixel coordinate); its position and covariance are the prior of
the refinement, and the answer where the photographs' shadows say nothing.

``light_position.json``: ``position``, ``std_m`` and ``covariance_m2`` of the final answer,
``extent``, ``source`` (``fit`` or ``fit+photometric``), and the blocks ``fit`` (3D),
``image_fit`` (None if it failed: ``image_fit_error`` says why) and ``refinement``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

import numpy as np

from relight.pipeline.stage import StageContext, StageFailure
from relight.transport.steps_scene_impl import load_geometry

MAX_SKIPS = 3
POINT_TOLERANCE_M = 1e-4
MIN_COS = 0.1

logger = logging.getLogger(__name__)


class _Scene:
    """The geometry with Embree, the cameras, and the polygons around each mesh vertex."""

    def __init__(self, mesh, cameras) -> None:
        from relight.transport.raycast import RayCaster

        self.mesh = mesh
        self.cameras = cameras
        self.caster = RayCaster(mesh.vertices, mesh.faces)
        self.normals = np.asarray(self.caster.face_normals, dtype=np.float64)

    def camera(self, view: str, where: str):
        if view not in self.cameras:
            raise StageFailure(f"{where}: view {view!r} is not in the camera model")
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
        self, view: str, pixel, where: str, exclude: set[int] = frozenset()
    ) -> tuple[np.ndarray, float, int, np.ndarray]:
        """The first surface point of a pixel's ray not on an excluded polygon, its 1-sigma
        noise per pixel (metres), how many hits were skipped, and the surface's unit normal."""
        cam = self.camera(view, where)
        u, v = float(pixel[0]), float(pixel[1])
        if not (0 <= u <= cam.width and 0 <= v <= cam.height):
            raise StageFailure(
                f"{where}: pixel ({u}, {v}) is outside {view} ({cam.width}x{cam.height})"
            )
        origin, direction = cam.pixel_rays(np.array([[u, v]]))
        tnear, skipped = 0.0, 0
        while True:
            hits = self.caster.intersect(origin, direction, tnear=tnear)
            if not np.isfinite(hits.t[0]):
                raise StageFailure(
                    f"{where}: the ray of pixel ({u}, {v}) in {view} hits no surface"
                )
            face = int(hits.prim_id[0])
            t = float(hits.t[0])
            if int(self.mesh.face_polygon[face]) not in exclude or skipped >= MAX_SKIPS:
                break
            skipped += 1
            tnear = t + 1e-4
        point = origin[0] + t * direction[0]
        cos = abs(float(self.normals[face] @ direction[0]))
        sigma_per_px = t / cam.focal_px() / max(cos, MIN_COS)
        return point, sigma_per_px, skipped, self.normals[face]

    def point(self, spec, where: str) -> np.ndarray:
        """A POINT of the bundle: [x, y, z] world metres, or {view, pixel}."""
        if isinstance(spec, dict):
            return self.surface_point(spec["view"], spec["pixel"], where)[0]
        return np.asarray(spec, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Candidate:
    """One reading of an annotation: the 3D constraint (``ShadowLine``/``ShadowPlane``) for
    :mod:`relight.light.shadow_fit`, the same pixels with their receiving planes for
    :mod:`relight.light.image_fit`, and whether the shadow points lie behind the occluder."""

    constraint: object
    image: object
    behind: bool


def _candidates(scene: _Scene, view: str, pixels, where: str, occluder: set[int]):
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


def constraint_candidates(annotations: dict, scene: _Scene, noise_px: float):
    """Per constraint (lines first, then planes) its :class:`Candidate` readings."""
    from relight.light.image_fit import ImageShadowLine, ImageShadowPlane
    from relight.light.shadow_fit import ShadowLine, ShadowPlane

    line_options, plane_options = [], []
    for i, entry in enumerate(annotations.get("shadow_lines", [])):
        where = f"light.shadow_lines[{i}]"
        vertex = scene.point(entry["vertex"], f"{where}.vertex")
        pixel = np.asarray(entry["shadow_pixel"], dtype=np.float64)
        cam = scene.camera(entry["view"], where)
        options = _candidates(scene, entry["view"], [pixel], where, scene.occluder([vertex]))
        line_options.append([
            Candidate(
                ShadowLine(shadow_point=pts[0], vertex=vertex, sigma_m=noise_px * sigma),
                ImageShadowLine(cam, pixel, vertex, pts[0], nrm[0]),
                behind,
            )
            for pts, nrm, sigma, behind in options
        ])  # fmt: skip
    for i, entry in enumerate(annotations.get("shadow_planes", [])):
        where = f"light.shadow_planes[{i}]"
        edge = np.array([scene.point(p, f"{where}.edge[{k}]") for k, p in enumerate(entry["edge"])])
        pixels = np.asarray(entry["shadow_pixels"], dtype=np.float64).reshape(-1, 2)
        cam = scene.camera(entry["view"], where)
        options = _candidates(scene, entry["view"], pixels, where, scene.occluder(list(edge)))
        plane_options.append([
            Candidate(
                ShadowPlane(edge=edge, shadow_points=pts, sigma_m=noise_px * sigma),
                ImageShadowPlane(cam, pixels, edge, pts, nrm),
                behind,
            )
            for pts, nrm, sigma, behind in options
        ])  # fmt: skip
    return line_options, plane_options


MAX_COMBINATIONS = 1024


@dataclass(frozen=True, eq=False)
class AnnotationFit:
    """The 3D fit of the best candidate combination and its image-space polish.

    fit : :class:`relight.light.shadow_fit.LightFit` (the paper's fit, robust, with outliers)
    image : :class:`relight.light.image_fit.ImageFit` over the inliers, or None if it failed
    position, covariance : the image fit's, else the 3D fit's
    behind : shadow points taken from behind an occluder; tried : combinations fitted
    """

    fit: object
    image: object
    behind: int
    tried: int
    image_error: str | None = None

    @property
    def position(self) -> np.ndarray:
        return self.fit.position if self.image is None else self.image.position

    @property
    def covariance(self) -> np.ndarray:
        return self.fit.covariance if self.image is None else self.image.covariance


def fit_best_combination(line_options, plane_options, loss: str):
    """The fit over the candidate combination with the fewest outliers, then the least
    residual; returns (fit, points taken from behind an occluder, combinations tried, the
    picked candidates, lines first)."""
    import itertools

    from relight.light.shadow_fit import LightFitError, fit_light_position

    options = line_options + plane_options
    n_lines = len(line_options)
    choices = [range(len(o)) for o in options]
    combos = list(itertools.islice(itertools.product(*choices), MAX_COMBINATIONS))
    best, best_score, error = None, None, None
    for combo in combos:
        picked = [options[k][c] for k, c in enumerate(combo)]
        try:
            fit = fit_light_position(
                [p.constraint for p in picked[:n_lines]],
                [p.constraint for p in picked[n_lines:]],
                loss=loss,
                rng=np.random.default_rng(0),
            )
        except LightFitError as exc:
            error = error or exc
            continue
        behind = sum(p.behind for p in picked)
        score = (int((~fit.inlier).sum()), round(fit.rms_distance_m, 6), behind)
        if best_score is None or score < best_score:
            best, best_score = (fit, behind, picked), score
    if best is None:
        raise error
    return best[0], best[1], len(combos), best[2]


def fit_annotations(line_options, plane_options, loss: str, noise_px: float) -> AnnotationFit:
    """The robust 3D fit (:func:`fit_best_combination`), then the maximum-likelihood fit of
    its inliers' pixels in the image (:mod:`relight.light.image_fit`) from its position; when
    that fails, the 3D fit stands and ``image_error`` says why."""
    from relight.light.image_fit import ImageFitError, fit_in_image

    fit, behind, tried, picked = fit_best_combination(line_options, plane_options, loss)
    inliers = [p.image for p, ok in zip(picked, fit.inlier, strict=True) if ok]
    is_line = [k < len(line_options) for k, ok in enumerate(fit.inlier) if ok]
    lines = [c for c, line in zip(inliers, is_line, strict=True) if line]
    planes = [c for c, line in zip(inliers, is_line, strict=True) if not line]
    try:
        image = fit_in_image(lines, planes, noise_px, fit.position)
    except ImageFitError as exc:
        return AnnotationFit(fit, None, behind, tried, image_error=str(exc))
    return AnnotationFit(fit, image, behind, tried)


def _refine(ctx: StageContext, scene: _Scene, annotations: dict, fit):
    """Photometric refinement: the position whose predicted shadows match the photos'."""
    from relight.core.imageio import read_image
    from relight.inverse.steps_impl import _hdr_file
    from relight.light.refine import refine_light_position

    names = list(scene.cameras)
    views = [
        (scene.cameras[n], read_image(_hdr_file(ctx.input("hdr"), n), rgb=True)) for n in names
    ]
    entries = annotations.get("shadow_lines", []) + annotations.get("shadow_planes", [])
    windows = [
        [
            np.array(e.get("shadow_pixels", [e.get("shadow_pixel")]), float)
            for e in entries
            if e["view"] == n
        ]
        for n in names
    ]
    return refine_light_position(
        fit.position,
        fit.covariance,
        views,
        scene.caster,
        scene.mesh,
        light_extent=annotations.get("extent"),
        annotations=windows,
        rng=np.random.default_rng(ctx.params.seed),
    )


def run_light_position(ctx: StageContext) -> None:
    from relight.core.cameras import load_cameras
    from relight.light.shadow_fit import LightFitError

    annotations = json.loads((ctx.input("annotations") / "light_annotations.json").read_text())
    scene = _Scene(load_geometry(ctx.input("geometry")), load_cameras(ctx.input("cameras")))
    noise_px = ctx.params.annotation_noise_px
    line_options, plane_options = constraint_candidates(annotations, scene, noise_px)
    try:
        found = fit_annotations(line_options, plane_options, ctx.params.loss, noise_px)
    except LightFitError as exc:
        raise StageFailure(f"light: {exc}") from None
    fit = found.fit
    for warning in fit.warnings:  # the chosen fit's (the combinations tried log at info)
        logger.warning("light position fit: %s", warning)
    position, covariance = found.position, found.covariance
    result = {
        "position": [float(x) for x in position],
        "extent": annotations.get("extent"),
        "fit": fit.to_json(),
        "image_fit": None if found.image is None else found.image.to_json(),
        "source": "fit",
    }
    if found.image_error:
        result["image_fit_error"] = found.image_error
    if ctx.params.photometric:
        refined = _refine(ctx, scene, annotations, found)
        position = refined.position
        covariance = refined.covariance
        result["refinement"] = refined.to_json()
        result["source"] = "fit+photometric" if refined.converged else "fit"
        ctx.figures.update(
            refinement_converged=bool(refined.converged),
            determined_directions=int(refined.determined_directions),
            information_ratio=[float(v) for v in refined.information_ratio],
            refined_std_m=[float(s) for s in refined.std_m],
            refinement_why=refined.why,
        )
    result["position"] = [float(c) for c in position]
    result["covariance_m2"] = [[float(c) for c in row] for row in covariance]
    result["std_m"] = [float(s) for s in np.sqrt(np.clip(np.diag(covariance), 0, None))]
    out = ctx.output("light.position") / "light_position.json"
    out.write_text(json.dumps(result, indent=1))
    ctx.figures.update(
        rms_distance_m=fit.rms_distance_m,
        condition_number=fit.condition_number,
        std_m=[float(s) for s in fit.std_m],
        lines=fit.lines,
        planes=fit.planes,
        constraints_behind_occluder=int(found.behind),
        combinations_tried=found.tried,
        outliers=int((~fit.inlier).sum()),
        image_fit_rms_px=None if found.image is None else found.image.rms_px,
        image_fit_std_m=None if found.image is None else [float(s) for s in found.image.std_m],
    )
