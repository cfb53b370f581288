"""Forward render of one view: radiance per pixel from the light, the materials and radiosity.

The display half of Grosch, Müller, Kresse 2003 (section 4): for every pixel (or sub-pixel) the
visible point is found by a primary ray, its direct light is recomputed by shadow rays to a
jittered grid over the light's box, and its indirect light comes from the radiosity solution
(:mod:`relight.transport.final_gather` by default, or the paper's interpolation of vertex
radiosities, :mod:`relight.transport.indirect`). In the bundle's convention a diffuse point of
albedo rho shows::

    L = rho / pi * (E_direct + E_indirect),    E_direct = sum over light samples of I(w) cos / r^2

The jobs are in modules of their own: the primary rays, their hits and the patches under them
(:mod:`relight.transport.view_samples`), the direct and indirect light there
(:mod:`relight.transport.view_shading`); this module runs them in order, applies the box filter
over sub-pixels and keeps the buffers. The comparison with a photograph is
:mod:`relight.transport.image_errors`.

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
``light``           a :class:`relight.core.light.Light` (its jittered grid drawn from ``rng``
                    for ``shadow_rays``), or a
                    :class:`relight.transport.direct_light.DirectModel` (any other light)
``shadow_rays``     shadow rays per sub-pixel to the light's jittered grid
``supersample``     s: s x s sub-pixels per pixel
``indirect``        ``"gather"`` (final gathering), ``"vertex"`` (the paper: vertex radiosities
                    interpolated), ``"constant"`` (the patch's value), or no solution: none
``gather_strata``   m: m x m gather rays per pixel, dealt out over its sub-pixels (default 6)
``gather_radius``   gathered irradiance is pooled over (2 r + 1)^2 pixels of one surface
                    (:func:`relight.transport.final_gather.smooth_gathered`; default 1, 0 = off)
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
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.light import Light
from relight.core.mesh_io import PolygonMesh
from relight.transport.direct_light import DirectModel, DirectResult, light_direct_model
from relight.transport.indirect import Interpolation, PatchSolution, Secondary
from relight.transport.raycast import CompositeCaster, RayCaster
from relight.transport.view_samples import (
    PatchLocation,
    RenderError,
    SubPixels,
    ViewSamples,
    cast_primary_rays,
    locate_samples,
    scene_of,
)
from relight.transport.view_shading import (
    IndirectMethod,
    IndirectSettings,
    ViewIndirect,
    direct_at_samples,
    indirect_at_samples,
)

logger = logging.getLogger(__name__)

RAY_OFFSET_REL = 1e-5
"""Default ray offset as a fraction of the scene's bounding-box diagonal."""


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


def _check_reflectances(
    mesh: PolygonMesh,
    caster: RayCaster | CompositeCaster,
    reflectance_per_polygon: np.ndarray,
    object_reflectance: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The albedo of the mesh's polygons (K, 3) and of the caster's objects, float64, checked
    against the mesh and the caster."""
    scene = scene_of(caster)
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
        if n_obj:
            raise RenderError(f"the caster holds {n_obj} objects: give object_reflectance")
        return rho, np.zeros((n_obj, 3))
    obj = np.asarray(object_reflectance, dtype=np.float64).reshape(-1, 3)
    if obj.shape != (n_obj, 3) or not np.isfinite(obj).all() or (obj < 0).any() or (obj > 1).any():
        raise RenderError(
            f"object_reflectance must be ({n_obj}, 3) in [0, 1], got {np.shape(object_reflectance)}"
        )
    return rho, obj


def _check_settings(
    camera: ViewCamera, supersample: int, shadow_rays: int, settings: IndirectSettings
) -> None:
    """:class:`RenderError` for counts below 1, an unknown method or a camera without pixels."""
    if int(supersample) < 1 or int(shadow_rays) < 1 or int(settings.gather_strata) < 1:
        raise RenderError(
            f"supersample, shadow_rays and gather_strata must be >= 1, got {supersample}, "
            f"{shadow_rays}, {settings.gather_strata}"
        )
    if int(settings.gather_radius) < 0:
        raise RenderError(f"gather_radius must be >= 0 pixels, got {settings.gather_radius}")
    if settings.method not in ("gather", "vertex", "constant"):
        raise RenderError(
            f"indirect must be 'gather', 'vertex' or 'constant', got {settings.method!r}"
        )
    if camera.width < 1 or camera.height < 1:
        raise RenderError(f"camera {camera.name!r} has no pixels ({camera.width}x{camera.height})")


def render_view(
    camera: ViewCamera,
    mesh: PolygonMesh,
    caster: RayCaster | CompositeCaster,
    reflectance_per_polygon: np.ndarray,
    light: Light | DirectModel,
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
) -> ViewRender:
    """Render one view: per sub-pixel the visible point, its direct and its indirect light.

    Parameters
    ----------
    camera, mesh : the view and the scene (its polygons index ``reflectance_per_polygon``,
        float (n_polygons, 3) albedo in [0, 1])
    caster : RayCaster over ``mesh``, or a CompositeCaster of it and inserted objects (albedo
        ``object_reflectance``, float (n_objects, 3))
    light : Light, or a DirectModel; solution : PatchSolution or None (no indirect light)
    rng : numpy Generator (the light's grid, gather rays); the other options: see the module
        docstring (``ray_offset_m`` default: ``RAY_OFFSET_REL`` x the mesh's diagonal)

    Raises
    ------
    RenderError: a mesh and caster that disagree, reflectances outside [0, 1] or of the wrong
        shape, non-positive counts, an unknown method, or a light giving NaN / negative light.
    """
    t_start = time.perf_counter()
    seconds: dict[str, float] = {}
    settings = IndirectSettings(
        indirect, gather_strata, gather_radius, secondary, gather_interpolation
    )
    rho_poly, rho_obj = _check_reflectances(
        mesh, caster, reflectance_per_polygon, object_reflectance
    )
    _check_settings(camera, supersample, shadow_rays, settings)
    if ray_offset_m is None:
        diagonal = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
        ray_offset_m = RAY_OFFSET_REL * max(diagonal, 1e-3)
    if not isinstance(light, DirectModel):
        light = light_direct_model(light, caster, int(shadow_rays), rng, ray_offset_m)
    grid = SubPixels(camera.height, camera.width, int(supersample))
    with _phase(seconds, "primary"):
        samples = cast_primary_rays(camera, mesh, caster, rho_poly, rho_obj, grid)
    with _phase(seconds, "locate"):
        location = locate_samples(samples, mesh, solution, ray_offset_m)
    with _phase(seconds, "direct"):
        direct = direct_at_samples(samples, light, shadow_rays)
    with _phase(seconds, "indirect"):
        ind = indirect_at_samples(samples, location, solution, light, settings, rng, ray_offset_m)
    filtered = _box_filter(samples, direct, ind)
    seconds["total"] = time.perf_counter() - t_start
    rays = {
        "primary": int(samples.hit.shape[0]),
        "locate": int((location.patch >= 0).sum()) if solution is not None else 0,
        "shadow": int(samples.idx.size) * int(shadow_rays),
        "gather": ind.gather_rays,
    }
    logger.info(
        "rendered view %s %dx%d (s=%d, %d shadow rays, indirect %s) in %.2f s: %s",
        camera.name,
        camera.width,
        camera.height,
        grid.s,
        shadow_rays,
        ind.method,
        seconds["total"],
        rays,
    )
    return _view_render(samples, location, direct, ind, filtered, rays, seconds)


@contextmanager
def _phase(seconds: dict[str, float], name: str) -> Iterator[None]:
    """Record the wall time of the block as ``seconds[name]``."""
    t0 = time.perf_counter()
    yield
    seconds[name] = time.perf_counter() - t0


@dataclass(frozen=True)
class _Filtered:
    """The box filter's pixels: radiance and its standard error (H, W, 3), coverage (H, W)."""

    radiance: np.ndarray
    stderr: np.ndarray
    covered: np.ndarray


def _box_filter(samples: ViewSamples, direct: DirectResult, ind: ViewIndirect) -> _Filtered:
    """L = rho/pi (E_direct + E_indirect) per sample, averaged over each pixel's sub-pixels."""
    rho, hit, grid = samples.rho, samples.hit, samples.grid
    L = rho / np.pi * (direct.E + ind.light.E)
    var = (rho / np.pi) ** 2 * (direct.stderr**2 + ind.light.stderr**2)
    L[~hit] = 0.0
    var[~hit] = 0.0
    bad = ~np.isfinite(L).all(axis=1) | (L < 0).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise RenderError(
            f"radiance is NaN, inf or negative at sample {i} (point {samples.point[i]}): check "
            "the light's intensity function and the radiosity solution"
        )
    H, W, s = grid.height, grid.width, grid.s
    radiance = grid.group(L).mean(axis=1).reshape(H, W, 3)
    stderr = np.sqrt(grid.group(var).sum(axis=1)).reshape(H, W, 3) / (s * s)
    covered = grid.group(hit).any(axis=1).reshape(H, W)
    return _Filtered(radiance, stderr, covered)


def _view_render(
    samples: ViewSamples,
    location: PatchLocation,
    direct: DirectResult,
    ind: ViewIndirect,
    filtered: _Filtered,
    rays: dict,
    seconds: dict,
) -> ViewRender:
    """The :class:`ViewRender` of the samples: per-sample buffers as (H*s, W*s, ...) images."""
    img = samples.grid.image
    hit = samples.hit
    return ViewRender(
        radiance=filtered.radiance.astype(np.float32),
        radiance_stderr=filtered.stderr.astype(np.float32),
        covered=filtered.covered,
        supersample=samples.grid.s,
        hit=img(hit, bool),
        point=img(samples.point, np.float64),
        normal=img(samples.normal, np.float32),
        backfacing=img(samples.backfacing & hit, bool),
        geom_id=img(samples.geom, np.int32),
        prim_id=img(np.where(hit, samples.prim_id, -1), np.int32),
        polygon=img(samples.polygon, np.int32),
        reflectance=img(samples.rho, np.float32),
        patch=img(location.patch, np.int32),
        patch_u=img(location.u, np.float32),
        patch_v=img(location.v, np.float32),
        E_direct=img(direct.E, np.float32),
        E_direct_stderr=img(direct.stderr, np.float32),
        E_unoccluded=img(direct.E_unoccluded, np.float32),
        visibility=img(direct.visibility, np.float32),
        E_indirect=img(ind.light.E, np.float32),
        E_indirect_stderr=img(ind.light.stderr, np.float32),
        indirect_method=ind.method,
        rays=rays,
        seconds=seconds,
    )
