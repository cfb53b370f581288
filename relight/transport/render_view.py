"""Forward render of one view: radiance per pixel from the light, the materials and radiosity.

The display half of Grosch, Müller, Kresse 2003 (section 4): for every pixel (or sub-pixel) the
visible point is found by a primary ray, its direct light is recomputed by shadow rays to a
jittered grid over the light's box, and its indirect light comes from the radiosity solution
(:mod:`relight.transport.indirect`: final gathering by default, or the paper's interpolation of
vertex
radiosities). In the bundle's convention a diffuse point of albedo rho shows::

    L = rho / pi * (E_direct + E_indirect),    E_direct = sum over light samples of I(w) cos / r^2

The per-sample buffers (hit point, normal, polygon, patch and barycentrics, direct irradiance
with its unoccluded value, visibility and standard error, indirect irradiance) are what the
Pixel Data Array of the object insertion (issue 5) stores, so it reuses them.

Pixel model
-----------
Each pixel is split into ``supersample`` x ``supersample`` sub-pixels at the regular centres
of :meth:`relight.core.cameras.ViewCamera.pixel_centers`; the pixel is their mean (a box filter over
the pixel, as the paper's anti-aliasing). A sub-pixel that sees nothing adds 0; a pixel none of
whose sub-pixels sees anything is 0 and ``covered`` is False there. Primary hits are shaded
two-sided (the normal is turned towards the camera; ``backfacing`` says where that happened);
final gathering reads the radiosity solution one-sided, like the form factors.

==================  ==========================================================================
``shadow_rays``     shadow rays per sub-pixel to the light's jittered grid
``supersample``     s: s x s sub-pixels per pixel
``indirect``        ``"gather"`` (final gathering), ``"vertex"`` (the paper: vertex radiosities
                    interpolated), ``"constant"`` (the patch's value), or no solution: none
``gather_strata``   m: m x m gather rays per pixel, dealt out over its sub-pixels (default 6)
``gather_radius``   gathered irradiance is pooled over (2 r + 1)^2 pixels of one surface
                    (:func:`relight.transport.indirect.smooth_gathered`; default 1, 0 = off)
``secondary``       how a gather ray's hit is lit: ``"light"`` (its direct light by a shadow
                    ray, only further bounces from the solution; default) or ``"radiosity"``
``gather_interp.``  ``gather_interpolation``: the solution read at a hit, ``"constant"`` per
                    patch (default) or ``"vertex"``-interpolated
``ray_offset_m``    secondary rays start this far off surfaces; default 1e-5 x the scene's size
==================  ==========================================================================

Why final gathering is the default
----------------------------------
Measured on the shared ``example-room`` against Mitsuba (``tests/test_forward_mitsuba.py``,
``bench/forward_view.py``; 0.5 m patches, 2x2 sub-pixels, a point light): the paper's vertex
interpolation has 8x8-block errors of 0.74% on average and up to 24% where a patch straddles
the contact of the box with the floor (it averages the lit floor with the floor hidden under
the box, and vertex averages are biased at polygon borders); the final gather (6x6 rays per
pixel, pooled over 3x3 pixels) reads only the solution's further bounces there: 0.29% on
average, 7% at most (at a shadow edge), 0.14% on the directly lit floor, per-pixel error 0.83x
Mitsuba's own noise floor. Its cost at 320x240: about 3.6 CPU-seconds for a point light
(2.8 M gather rays), 6.4 with the bundle's 2 cm light box and 16 shadow rays per pixel (a box
light takes two shadow rays per gather hit).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.mesh_io import PolygonMesh
from relight.transport.indirect import (
    GatherLight,
    IndirectLight,
    Interpolation,
    PatchSolution,
    Secondary,
    gather_indirect,
    interpolate_indirect,
    smooth_gathered,
)
from relight.transport.raycast import CompositeCaster, Hits, RayCaster

logger = logging.getLogger(__name__)

RAY_OFFSET_REL = 1e-5
"""Default ray offset as a fraction of the scene's bounding-box diagonal."""

LIGHT_POINTS_PER_CELL = 8
"""Random points precomputed per finest cell of the light's box (paper, section 3.1)."""

LOCATE_FACTOR = 10.0
"""A primary hit is matched to the patch found within this many ray offsets of it."""

IndirectMethod = Literal["gather", "vertex", "constant"]


class RenderError(ValueError):
    """Bad input to the view renderer (shapes, reflectances, a caster of another mesh)."""


@dataclass(frozen=True)
class ViewRender:
    """A rendered view and the per-sample data it was made from.

    Per-sample buffers have the supersampled image's shape ``(H*s, W*s, ...)``, in the order
    of ``camera.pixel_centers(s)`` (sub-pixel row ``v*s + j`` and column ``u*s + i`` belong
    to pixel (u, v)); :meth:`per_pixel` regroups them as ``(H, W, s*s, ...)``. Where a sample
    sees nothing (``hit`` False) every buffer holds 0 (and -1 for indices).

    Attributes
    ----------
    radiance : float32 (H, W, 3), linear, photo radiance units
    radiance_stderr : float32 (H, W, 3), standard error of ``radiance`` (Monte Carlo)
    covered : bool (H, W), some sub-pixel of the pixel sees a surface
    supersample : int, s
    hit : bool (H*s, W*s)
    point : float64 (H*s, W*s, 3), world metres
    normal : float32 (H*s, W*s, 3), unit, turned towards the camera
    backfacing : bool (H*s, W*s), the primary ray met the back of its triangle
    geom_id : int32 (H*s, W*s), 0 scene, 1+k inserted object k, -1 nothing
    prim_id : int32 (H*s, W*s), triangle of that geometry
    polygon : int32 (H*s, W*s), polygon of the scene mesh (-1 for objects and misses)
    reflectance : float32 (H*s, W*s, 3)
    patch : int32 (H*s, W*s), patch containing the point (-1: none found or no solution)
    patch_u, patch_v : float32 (H*s, W*s), barycentrics of the point in that patch
    E_direct, E_direct_stderr, E_unoccluded : float32 (H*s, W*s, 3), irradiance
    visibility : float32 (H*s, W*s), fraction of shadow rays that reached the light
    E_indirect, E_indirect_stderr : float32 (H*s, W*s, 3), irradiance
    indirect_method : str
    rays : dict of ray counts (``primary``, ``locate``, ``shadow``, ``gather``)
    seconds : dict of wall times per phase
    """

    radiance: np.ndarray
    radiance_stderr: np.ndarray
    covered: np.ndarray
    supersample: int
    hit: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    backfacing: np.ndarray
    geom_id: np.ndarray
    prim_id: np.ndarray
    polygon: np.ndarray
    reflectance: np.ndarray
    patch: np.ndarray
    patch_u: np.ndarray
    patch_v: np.ndarray
    E_direct: np.ndarray
    E_direct_stderr: np.ndarray
    E_unoccluded: np.ndarray
    visibility: np.ndarray
    E_indirect: np.ndarray
    E_indirect_stderr: np.ndarray
    indirect_method: str
    rays: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)

    def per_pixel(self, buffer: np.ndarray) -> np.ndarray:
        """A per-sample buffer regrouped by pixel: (H*s, W*s, ...) -> (H, W, s*s, ...)."""
        s = self.supersample
        h, w = self.radiance.shape[:2]
        b = np.asarray(buffer).reshape(h, s, w, s, *buffer.shape[2:])
        return np.moveaxis(b, 2, 1).reshape(h, w, s * s, *buffer.shape[2:])


def _scene_of(caster: RayCaster | CompositeCaster) -> RayCaster:
    return caster.scene if isinstance(caster, CompositeCaster) else caster


def hit_normals(caster: RayCaster | CompositeCaster, hits: Hits) -> np.ndarray:
    """Unit geometric normals (N, 3) float64 of the hit triangles in world; 0 on a miss."""
    n = np.zeros((hits.prim_id.shape[0], 3))
    scene = _scene_of(caster)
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


def _patch_polygon_map(mesh: PolygonMesh, solution: PatchSolution) -> np.ndarray:
    """Index of each mesh polygon among the solution's polygon names (-1 if absent)."""
    names = {name: i for i, name in enumerate(solution.patches.polygon_names)}
    return np.array([names.get(name, -1) for name in mesh.polygon_names], dtype=np.int64)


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


def _check_inputs(
    camera,
    mesh,
    caster,
    reflectance_per_polygon,
    object_reflectance,
    supersample,
    shadow_rays,
    gather_strata,
    gather_radius,
    indirect,
):
    scene = _scene_of(caster)
    if len(scene.faces) != len(mesh.faces):
        raise RenderError(
            f"the caster's scene has {len(scene.faces)} triangles but the mesh {len(mesh.faces)}:"
            " build the caster from this mesh"
        )
    rho = np.asarray(reflectance_per_polygon, dtype=np.float64)
    n_poly = len(mesh.polygon_names)
    if rho.shape != (n_poly, 3):
        raise RenderError(
            f"reflectance_per_polygon must be ({n_poly}, 3) for the mesh's polygons, "
            f"got {rho.shape}"
        )
    bad = ~np.isfinite(rho).all(axis=1) | (rho < 0).any(axis=1) | (rho > 1).any(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise RenderError(
            f"reflectance of polygon {mesh.polygon_names[k]!r} must lie in [0, 1], got {rho[k]}"
        )
    n_obj = len(caster.objects) if isinstance(caster, CompositeCaster) else 0
    if object_reflectance is None:
        obj = np.zeros((n_obj, 3))
        if n_obj:
            raise RenderError(f"the caster holds {n_obj} objects: give object_reflectance")
    else:
        obj = np.asarray(object_reflectance, dtype=np.float64).reshape(-1, 3)
        if (
            obj.shape != (n_obj, 3)
            or not np.isfinite(obj).all()
            or (obj < 0).any()
            or (obj > 1).any()
        ):
            raise RenderError(
                f"object_reflectance must be ({n_obj}, 3) in [0, 1], "
                f"got {np.shape(object_reflectance)}"
            )
    if int(supersample) < 1 or int(shadow_rays) < 1 or int(gather_strata) < 1:
        raise RenderError(
            f"supersample, shadow_rays and gather_strata must be >= 1, got {supersample}, "
            f"{shadow_rays}, {gather_strata}"
        )
    if int(gather_radius) < 0:
        raise RenderError(f"gather_radius must be >= 0 pixels, got {gather_radius}")
    if indirect not in ("gather", "vertex", "constant"):
        raise RenderError(f"indirect must be 'gather', 'vertex' or 'constant', got {indirect!r}")
    if camera.width < 1 or camera.height < 1:
        raise RenderError(f"camera {camera.name!r} has no pixels ({camera.width}x{camera.height})")
    return rho, obj


@dataclass(frozen=True)
class DirectResult:
    """Direct irradiance at points (the fields of
    :class:`relight.transport.direct_light.DirectLight`)."""

    E: np.ndarray
    E_unoccluded: np.ndarray
    visibility: np.ndarray
    stderr: np.ndarray


@dataclass(frozen=True)
class DirectModel:
    """The light as the renderer uses it.

    Attributes
    ----------
    shade : ``(points (N,3), normals (N,3), n_samples, keys (N,) int) -> DirectResult``
        Direct irradiance with ``n_samples`` shadow rays per point; ``keys`` choose which of
        the light's precomputed points each point gets (the same key, the same points).
        Called from several threads at once.
    min_samples : int
        Fewest samples ``shade`` accepts (1 for a point light).
    """

    shade: Callable[[np.ndarray, np.ndarray, int, np.ndarray], DirectResult]
    min_samples: int = 1


def light_box_model(
    intensity_fn: Callable[[np.ndarray], np.ndarray],
    light_position: np.ndarray,
    light_extent: np.ndarray | None,
    caster: RayCaster | CompositeCaster,
    shadow_rays: int,
    rng: np.random.Generator,
    ray_offset_m: float = 1e-4,
) -> DirectModel:
    """The bundle's light: intensity ``I(w)`` from a box of ``light_extent`` (None: a point),
    shadow rays to its jittered grid (:mod:`relight.transport.direct_light`), split finely enough
    for
    ``shadow_rays`` samples."""
    from relight.core.sampling import LightSampler
    from relight.transport.direct_light import direct_irradiance

    levels = max(1, int(np.ceil(np.log2(max(int(shadow_rays), 2)))))
    sampler = LightSampler(
        np.asarray(light_position, dtype=np.float64),
        None if light_extent is None else np.asarray(light_extent, dtype=np.float64),
        levels,
        LIGHT_POINTS_PER_CELL,
        rng,
    )

    def shade(points, normals, n_samples, keys):
        d = direct_irradiance(
            points,
            normals,
            intensity_fn,
            sampler,
            caster,
            n_samples,
            pixel_index=keys,
            ray_offset_m=ray_offset_m,
        )
        return DirectResult(d.E, d.E_unoccluded, d.visibility, d.stderr)

    return DirectModel(shade, 1 if sampler.is_point else 2)


def render_view(
    camera: ViewCamera,
    mesh: PolygonMesh,
    caster: RayCaster | CompositeCaster,
    reflectance_per_polygon: np.ndarray,
    intensity_fn: Callable[[np.ndarray], np.ndarray],
    light_position: np.ndarray,
    light_extent: np.ndarray | None,
    solution: PatchSolution | None,
    *,
    rng: np.random.Generator,
    shadow_rays: int = 16,
    supersample: int = 1,
    indirect: IndirectMethod = "gather",
    gather_strata: int = 6,
    gather_radius: int = 1,
    secondary: Secondary = "light",
    gather_interpolation: Interpolation = "constant",
    object_reflectance: np.ndarray | None = None,
    ray_offset_m: float | None = None,
    light: DirectModel | None = None,
) -> ViewRender:
    """Render one view: per sub-pixel the visible point, its direct and its indirect light.

    Parameters
    ----------
    camera : ViewCamera
    mesh : PolygonMesh, the scene (its polygons index ``reflectance_per_polygon``)
    caster : RayCaster over ``mesh``, or a CompositeCaster of it and inserted objects
    reflectance_per_polygon : float (n_polygons, 3), albedo in [0, 1]
    intensity_fn : ``I(dir_in_world (N, 3)) -> (N, 3)``, RGB luminous intensity towards unit
        directions from the light, photo radiance units x m^2
    light_position : float (3,), world metres; light_extent : float (3,) box size or None
    solution : PatchSolution or None (no indirect light)
    rng : numpy Generator (light samples, gather rays)
    shadow_rays, supersample, indirect, gather_strata : see the module docstring
    secondary, gather_interpolation : how a gather ray's hit is lit (:func:`gather_indirect`)
    object_reflectance : float (n_objects, 3), for a CompositeCaster's objects
    ray_offset_m : metres; default ``RAY_OFFSET_REL`` x the mesh's bounding-box diagonal
    light : optional DirectModel replacing the light box of ``intensity_fn`` (other lights)

    Returns
    -------
    ViewRender

    Raises
    ------
    RenderError
        Mismatched mesh and caster, reflectances outside [0, 1] or of the wrong shape,
        non-positive counts, an unknown method, or a light that gives NaN / negative light.
    """
    t_start = time.perf_counter()
    seconds: dict[str, float] = {}
    rho_poly, rho_obj = _check_inputs(
        camera,
        mesh,
        caster,
        reflectance_per_polygon,
        object_reflectance,
        supersample,
        shadow_rays,
        gather_strata,
        gather_radius,
        indirect,
    )
    s = int(supersample)
    H, W = camera.height, camera.width
    if ray_offset_m is None:
        diagonal = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
        ray_offset_m = RAY_OFFSET_REL * max(diagonal, 1e-3)
    if light is None:
        light = light_box_model(
            intensity_fn, light_position, light_extent, caster, int(shadow_rays), rng, ray_offset_m
        )

    # Cast the primary rays through the sub-pixel centres
    t0 = time.perf_counter()
    origins, dirs = camera.pixel_rays(camera.pixel_centers(s))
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
    rho[on_scene] = rho_poly[polygon[on_scene]]
    for k in range(rho_obj.shape[0]):
        rho[geom == k + 1] = rho_obj[k]
    seconds["primary"] = time.perf_counter() - t0

    # Find the patch under every visible scene point (for interpolation and the buffers)
    t0 = time.perf_counter()
    patch = np.full(n_samples, -1, np.int64)
    pu = np.zeros(n_samples)
    pv = np.zeros(n_samples)
    if solution is not None:
        poly_map = _patch_polygon_map(mesh, solution)
        wanted = np.where(on_scene, poly_map[np.maximum(polygon, 0)], -1)
        patch, pu, pv = locate_patches(solution, point, normal, wanted, ray_offset_m)
    seconds["locate"] = time.perf_counter() - t0

    # Direct light by shadow rays to the light's jittered grid
    t0 = time.perf_counter()
    E_dir = np.zeros((n_samples, 3))
    E_dir_se = np.zeros((n_samples, 3))
    E_unocc = np.zeros((n_samples, 3))
    vis = np.zeros(n_samples)
    if idx.size:
        d = light.shade(point[idx], normal[idx], max(int(shadow_rays), light.min_samples), idx)
        E_dir[idx], E_dir_se[idx] = d.E, d.stderr
        E_unocc[idx], vis[idx] = d.E_unoccluded, d.visibility
    seconds["direct"] = time.perf_counter() - t0

    # Indirect light from the radiosity solution
    t0 = time.perf_counter()
    gather_rays = 0
    if solution is None or idx.size == 0:
        ind = IndirectLight(
            np.zeros((n_samples, 3)), np.zeros((n_samples, 3)), np.zeros(n_samples, np.int64)
        )
        method = "none"
    elif indirect == "gather":
        by_pixel = lambda a: _group_by_pixel(a, H, W, s)  # noqa: E731

        def relight_hits(p: np.ndarray, n: np.ndarray, r: np.random.Generator) -> np.ndarray:
            keys = r.integers(0, 1 << 62, p.shape[0])
            return light.shade(p, n, light.min_samples, keys).E

        relight = GatherLight(direct=relight_hits)
        g = gather_indirect(
            by_pixel(point),
            by_pixel(normal),
            solution,
            rng=rng,
            strata=gather_strata,
            valid=by_pixel(hit),
            secondary=secondary,
            interpolation=gather_interpolation,
            light=relight,
            ray_offset_m=ray_offset_m,
        )
        gather_rays = int(g.rays.sum())
        img = lambda a: _ungroup(a, H, W, s).reshape(H * s, W * s, *a.shape[2:])  # noqa: E731
        surface = np.where(on_scene, polygon, len(mesh.polygon_names) + geom - 1)
        surface = np.where(hit, surface, -1).reshape(H * s, W * s)
        pooled = smooth_gathered(
            IndirectLight(img(g.E), img(g.stderr), img(g.rays)),
            point.reshape(H * s, W * s, 3),
            normal.reshape(H * s, W * s, 3),
            surface,
            int(gather_radius) * s,
        )
        n_s = H * s * W * s
        ind = IndirectLight(
            pooled.E.reshape(n_s, 3), pooled.stderr.reshape(n_s, 3), pooled.rays.reshape(n_s)
        )
        method = (
            f"gather({gather_strata}x{gather_strata} rays/pixel, {secondary}, "
            f"{gather_interpolation}, pooled over {2 * gather_radius + 1} px)"
        )
    else:
        ind = interpolate_indirect(solution, patch, pu, pv, indirect)
        method = indirect
        lost = int((hit & (patch < 0)).sum())
        if lost:
            logger.warning(
                "%d visible samples lie on no patch of the solution (inserted objects?): no "
                "indirect light there with indirect=%r (final gathering has no such gap)",
                lost,
                indirect,
            )
    seconds["indirect"] = time.perf_counter() - t0

    # Radiance: L = rho/pi (E_direct + E_indirect), the box filter over sub-pixels
    L = rho / np.pi * (E_dir + ind.E)
    var = (rho / np.pi) ** 2 * (E_dir_se**2 + ind.stderr**2)
    L[~hit] = 0.0
    var[~hit] = 0.0
    bad = ~np.isfinite(L).all(axis=1) | (L < 0).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise RenderError(
            f"radiance is NaN, inf or negative at sample {i} (point {point[i]}): check the "
            "light's intensity function and the radiosity solution"
        )
    radiance = _group_by_pixel(L, H, W, s).mean(axis=1).reshape(H, W, 3)
    stderr = np.sqrt(_group_by_pixel(var, H, W, s).sum(axis=1)).reshape(H, W, 3) / (s * s)
    covered = _group_by_pixel(hit, H, W, s).any(axis=1).reshape(H, W)
    seconds["total"] = time.perf_counter() - t_start

    img = lambda a, dtype: np.ascontiguousarray(a.reshape(H * s, W * s, *a.shape[1:]), dtype)  # noqa: E731
    rays = {
        "primary": int(n_samples),
        "locate": int((patch >= 0).sum()) if solution is not None else 0,
        "shadow": int(idx.size) * int(shadow_rays),
        "gather": gather_rays,
    }
    logger.info(
        "rendered view %s %dx%d (s=%d, %d shadow rays, indirect %s) in %.2f s: %s",
        camera.name,
        W,
        H,
        s,
        shadow_rays,
        method,
        seconds["total"],
        rays,
    )
    return ViewRender(
        radiance=radiance.astype(np.float32),
        radiance_stderr=stderr.astype(np.float32),
        covered=covered,
        supersample=s,
        hit=img(hit, bool),
        point=img(point, np.float64),
        normal=img(normal, np.float32),
        backfacing=img(backfacing & hit, bool),
        geom_id=img(geom, np.int32),
        prim_id=img(np.where(hit, hits.prim_id, -1), np.int32),
        polygon=img(polygon, np.int32),
        reflectance=img(rho, np.float32),
        patch=img(patch, np.int32),
        patch_u=img(pu, np.float32),
        patch_v=img(pv, np.float32),
        E_direct=img(E_dir, np.float32),
        E_direct_stderr=img(E_dir_se, np.float32),
        E_unoccluded=img(E_unocc, np.float32),
        visibility=img(vis, np.float32),
        E_indirect=img(ind.E, np.float32),
        E_indirect_stderr=img(ind.stderr, np.float32),
        indirect_method=method,
        rays=rays,
        seconds=seconds,
    )


def _group_by_pixel(a: np.ndarray, H: int, W: int, s: int) -> np.ndarray:
    """Samples in sub-pixel image order (H*s*W*s, ...) -> (H*W, s*s, ...) grouped by pixel."""
    rest = a.shape[1:]
    b = a.reshape(H, s, W, s, *rest)
    return np.moveaxis(b, 2, 1).reshape(H * W, s * s, *rest)


def _ungroup(a: np.ndarray, H: int, W: int, s: int) -> np.ndarray:
    """Inverse of :func:`_group_by_pixel`: (H*W, s*s, ...) -> (H*s*W*s, ...)."""
    rest = a.shape[2:]
    b = a.reshape(H, W, s, s, *rest)
    return np.moveaxis(b, 1, 2).reshape(H * s * W * s, *rest)


FLOOR_FRACTION = 0.01
"""Reference values below this fraction of the reference's 99th percentile are not compared."""


@dataclass(frozen=True)
class ImageErrors:
    """Relative error of an image against a reference (see :func:`image_errors`).

    Attributes
    ----------
    pixel : float, mean over pixels and channels of |a - b| / max(b, floor)
    block : float, the same for the means of ``block`` x ``block`` pixel blocks
    block_signed : float, mean of (A - B) / max(B, floor) over blocks (a bias indicator)
    block_p90, block_max : float, 90th percentile and maximum of the block errors
    masked_block : float or None, ``block`` over the blocks wholly inside ``mask``
    floor : float, the floor used, reference units
    pixels, blocks, masked_blocks : int, how many values were compared
    pixel_map : float32 (H, W), per-pixel error averaged over channels (0 where not compared)
    """

    pixel: float
    block: float
    block_signed: float
    block_p90: float
    block_max: float
    masked_block: float | None
    floor: float
    pixels: int
    blocks: int
    masked_blocks: int
    pixel_map: np.ndarray


def image_errors(
    image: np.ndarray,
    reference: np.ndarray,
    *,
    block: int = 8,
    valid: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    floor_fraction: float = FLOOR_FRACTION,
) -> ImageErrors:
    """Robust relative error of ``image`` against ``reference``, per pixel and per block.

    The relative error of a value is ``|a - b| / max(b, floor)`` with ``floor =
    floor_fraction x`` the 99th percentile of the reference, counted only where ``b > floor``
    (dark values would dominate a plain ratio; a percentile, not the maximum, so one hot pixel
    does not set the scale). The same measure between two renders of one scene with different
    seeds is the reference's noise floor. Blocks are the means of ``block`` x ``block`` pixels
    (the image is cropped to whole blocks); blocks with a pixel outside ``valid`` are skipped.

    Parameters
    ----------
    image, reference : float (H, W, 3) (or (H, W)), linear, the same units
    block : int >= 1, block size in pixels
    valid : optional bool (H, W): pixels to compare (e.g. ``ViewRender.covered``)
    mask : optional bool (H, W): a region whose wholly-inside blocks are also reported
    floor_fraction : float in (0, 1)

    Returns
    -------
    ImageErrors
    """
    a = np.asarray(image, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape or a.ndim not in (2, 3):
        raise RenderError(
            f"image and reference must be equal (H, W[, C]) arrays, got {a.shape}, {b.shape}"
        )
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise RenderError("image or reference has NaN or inf values")
    h, w, _ = a.shape
    ok = np.ones((h, w), bool) if valid is None else np.asarray(valid, bool)
    floor = floor_fraction * float(np.percentile(b[ok], 99)) if ok.any() else 0.0
    if not floor > 0:
        raise RenderError("the reference is black where compared: no relative error defined")

    # Per pixel: |a - b| / max(b, floor) where b > floor
    use = (b > floor) & ok[..., None]
    rel = np.abs(a - b) / np.maximum(b, floor)
    pixel_map = np.where(use, rel, 0.0).sum(axis=2) / np.maximum(use.sum(axis=2), 1)

    # Per block: the same on block means, over blocks wholly valid
    hb, wb = h // block, w // block
    crop = (slice(0, hb * block), slice(0, wb * block))
    means = lambda x: x[crop].reshape(hb, block, wb, block, -1).mean(axis=(1, 3))  # noqa: E731
    A, B = means(a), means(b)
    whole = ok[crop].reshape(hb, block, wb, block).all(axis=(1, 3))
    use_b = (B > floor) & whole[..., None]
    brel = np.abs(A - B) / np.maximum(B, floor)
    signed = (A - B) / np.maximum(B, floor)
    masked = None
    n_masked = 0
    if mask is not None:
        inside = np.asarray(mask, bool)[crop].reshape(hb, block, wb, block).all(axis=(1, 3))
        sel = use_b & inside[..., None]
        n_masked = int(sel.any(axis=2).sum())
        masked = float(brel[sel].mean()) if sel.any() else None
    return ImageErrors(
        pixel=float(rel[use].mean()),
        block=float(brel[use_b].mean()),
        block_signed=float(signed[use_b].mean()),
        block_p90=float(np.percentile(brel[use_b], 90)),
        block_max=float(brel[use_b].max()),
        masked_block=masked,
        floor=floor,
        pixels=int(use.any(axis=2).sum()),
        blocks=int(use_b.any(axis=2).sum()),
        masked_blocks=n_masked,
        pixel_map=pixel_map.astype(np.float32),
    )
