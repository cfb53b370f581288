"""The visible points of a view: primary rays through sub-pixel centres, what they hit, and
the patch of the radiosity solution under each hit (:func:`relight.transport.render_view.
render_view`, Grosch, Müller, Kresse 2003 section 4).

Samples are kept flat, in the order of ``camera.pixel_centers(s)``: sub-pixel row ``v*s + j``
and column ``u*s + i`` belong to pixel (u, v). :class:`SubPixels` regroups them by pixel (the
box filter, the final gather's strata) and back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.transport.raycast import CompositeCaster, Hits, RayCaster

if TYPE_CHECKING:
    from relight.core.cameras import ViewCamera
    from relight.core.mesh_io import PolygonMesh
    from relight.transport.indirect import PatchSolution

LOCATE_FACTOR = 10.0
"""A primary hit is matched to the patch found within this many ray offsets of it."""


class RenderError(ValueError):
    """Bad input to the view renderer (shapes, reflectances, a caster of another mesh)."""


@dataclass(frozen=True)
class SubPixels:
    """The s x s sub-pixels of an H x W image, as flat samples (H*s*W*s, ...)."""

    height: int
    width: int
    s: int

    @property
    def shape(self) -> tuple[int, int]:
        """(H*s, W*s), the supersampled image."""
        return self.height * self.s, self.width * self.s

    @property
    def count(self) -> int:
        """H*s*W*s samples."""
        return self.height * self.s * self.width * self.s

    def group(self, a: np.ndarray) -> np.ndarray:
        """Samples in sub-pixel image order (H*s*W*s, ...) -> (H*W, s*s, ...) by pixel."""
        H, W, s = self.height, self.width, self.s
        rest = a.shape[1:]
        b = a.reshape(H, s, W, s, *rest)
        return np.moveaxis(b, 2, 1).reshape(H * W, s * s, *rest)

    def ungroup(self, a: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`group`: (H*W, s*s, ...) -> (H*s*W*s, ...)."""
        H, W, s = self.height, self.width, self.s
        rest = a.shape[2:]
        b = a.reshape(H, W, s, s, *rest)
        return np.moveaxis(b, 1, 2).reshape(H * s * W * s, *rest)

    def image(self, a: np.ndarray, dtype: type | None = None) -> np.ndarray:
        """Flat samples (H*s*W*s, ...) as a contiguous image (H*s, W*s, ...)."""
        return np.ascontiguousarray(a.reshape(*self.shape, *a.shape[1:]), dtype)


@dataclass(frozen=True)
class ViewSamples:
    """What the primary ray of every sub-pixel sees (flat arrays of N = H*s*W*s samples;
    0, or -1 for indices, where a ray hits nothing).

    Attributes
    ----------
    hit : bool (N,); idx : int64, the indices of the hits
    point : float64 (N, 3), world metres
    normal : float64 (N, 3), unit, turned towards the camera
    backfacing : bool (N,), the ray met the back of its triangle
    geom : int (N,), 0 scene, 1+k inserted object k, -1 nothing
    prim_id : int (N,), triangle of that geometry
    polygon : int64 (N,), polygon of the scene mesh (-1 for objects and misses)
    on_scene : bool (N,), the hit is on the scene mesh
    rho : float64 (N, 3), albedo
    grid : SubPixels, the image the samples belong to
    n_polygons : int, polygons of the scene mesh (object surfaces are numbered after them)
    """

    hit: np.ndarray
    idx: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    backfacing: np.ndarray
    geom: np.ndarray
    prim_id: np.ndarray
    polygon: np.ndarray
    on_scene: np.ndarray
    rho: np.ndarray
    grid: SubPixels
    n_polygons: int

    def surface_id(self) -> np.ndarray:
        """int (N,): one id per surface (a scene polygon, or an object), -1 for no hit."""
        surface = np.where(self.on_scene, self.polygon, self.n_polygons + self.geom - 1)
        return np.where(self.hit, surface, -1)


def scene_of(caster: RayCaster | CompositeCaster) -> RayCaster:
    """The caster of the scene mesh alone (without inserted objects)."""
    return caster.scene if isinstance(caster, CompositeCaster) else caster


def hit_normals(caster: RayCaster | CompositeCaster, hits: Hits) -> np.ndarray:
    """Unit geometric normals (N, 3) float64 of the hit triangles in world; 0 on a miss."""
    n = np.zeros((hits.prim_id.shape[0], 3))
    scene = scene_of(caster)
    sel = hits.geom_id == 0
    n[sel] = scene.face_normals[hits.prim_id[sel]]
    objects = caster.objects if isinstance(caster, CompositeCaster) else []
    for k, obj in enumerate(objects):
        sel = hits.geom_id == k + 1
        if sel.any():
            # Normals map by the inverse transpose: row vector n_obj @ object_from_world
            nk = obj.caster.face_normals[hits.prim_id[sel]] @ obj.object_from_world[:3, :3]
            n[sel] = nk / np.maximum(np.linalg.norm(nk, axis=1, keepdims=True), 1e-300)
    return n


def cast_primary_rays(
    camera: ViewCamera,
    mesh: PolygonMesh,
    caster: RayCaster | CompositeCaster,
    rho_polygon: np.ndarray,
    rho_object: np.ndarray,
    grid: SubPixels,
) -> ViewSamples:
    """Cast one ray through every sub-pixel centre; its hit, normal, polygon and albedo."""
    origins, dirs = camera.pixel_rays(camera.pixel_centers(grid.s))
    hits = caster.intersect(origins, dirs)
    hit = hits.hit
    idx = np.flatnonzero(hit)
    n_samples = hit.shape[0]
    point = np.zeros((n_samples, 3))
    point[idx] = origins[idx] + hits.t[idx, None].astype(np.float64) * dirs[idx]
    normal = hit_normals(caster, hits)
    backfacing = np.einsum("ij,ij->i", normal, dirs) > 0
    normal[backfacing] *= -1.0
    geom = hits.geom_id
    polygon = np.full(n_samples, -1, np.int64)
    on_scene = geom == 0
    polygon[on_scene] = mesh.face_polygon[hits.prim_id[on_scene]]
    rho = np.zeros((n_samples, 3))
    rho[on_scene] = rho_polygon[polygon[on_scene]]
    for k in range(rho_object.shape[0]):
        rho[geom == k + 1] = rho_object[k]
    return ViewSamples(
        hit,
        idx,
        point,
        normal,
        backfacing,
        geom,
        hits.prim_id,
        polygon,
        on_scene,
        rho,
        grid,
        len(mesh.polygon_names),
    )


@dataclass(frozen=True)
class PatchLocation:
    """The patch under each sample and its barycentrics there.

    Attributes
    ----------
    patch : int64 (N,), -1 where none was found (or there is no solution)
    u, v : float64 (N,), barycentrics of the point in that patch (Embree's convention)
    """

    patch: np.ndarray
    u: np.ndarray
    v: np.ndarray


def locate_patches(
    solution: PatchSolution,
    points: np.ndarray,
    normals: np.ndarray,
    patch_polygon: np.ndarray,
    ray_offset_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The patch under each surface point, found by a short ray along -normal.

    Parameters
    ----------
    solution : PatchSolution
    points, normals : float (N, 3), points on the scene and their unit normals
    patch_polygon : int (N,), the polygon (as indexed by ``solution.patches``) each point is
        on; a patch of another polygon does not count; -1 skips the point
    ray_offset_m : float, metres; the ray runs from ``LOCATE_FACTOR`` offsets above the point
        to as far below

    Returns
    -------
    patch int64 (N,) (-1 where none was found), u, v float64 (N,) barycentrics in the patch.
    """
    n_points = points.shape[0]
    patch = np.full(n_points, -1, np.int64)
    u = np.zeros(n_points)
    v = np.zeros(n_points)
    todo = np.flatnonzero(patch_polygon >= 0)
    if todo.size == 0:
        return patch, u, v
    delta = LOCATE_FACTOR * ray_offset_m
    o = points[todo] + delta * normals[todo]
    hits = solution.caster.intersect(o, -normals[todo], 0.0, 2.0 * delta)
    found = hits.prim_id >= 0
    found[found] = solution.patches.polygon[hits.prim_id[found]] == patch_polygon[todo][found]
    idx = todo[found]
    patch[idx] = hits.prim_id[found]
    u[idx] = hits.u[found]
    v[idx] = hits.v[found]
    return patch, u, v


def locate_samples(
    samples: ViewSamples,
    mesh: PolygonMesh,
    solution: PatchSolution | None,
    ray_offset_m: float,
) -> PatchLocation:
    """The patch of ``solution`` under every visible scene point (none without a solution)."""
    n_samples = samples.hit.shape[0]
    if solution is None:
        return PatchLocation(
            np.full(n_samples, -1, np.int64), np.zeros(n_samples), np.zeros(n_samples)
        )
    names = {name: i for i, name in enumerate(solution.patches.polygon_names)}
    poly_map = np.array([names.get(name, -1) for name in mesh.polygon_names], dtype=np.int64)
    wanted = np.where(samples.on_scene, poly_map[np.maximum(samples.polygon, 0)], -1)
    return PatchLocation(
        *locate_patches(solution, samples.point, samples.normal, wanted, ray_offset_m)
    )
