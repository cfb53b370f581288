"""Stage ``insert_objects``: differential rendering of a request's objects into a photograph.

Grosch, Müller, Kresse 2003, sections 3 and 4: the request's objects (meshes, albedos,
placements) are inserted into the view's HDR photograph using its Pixel Data Array, the
cached radiosity solution and the recovered light
(:func:`relight.insertion.differential.insert_objects`; every parameter of
:class:`relight.insertion.request.InsertionSettings` but the request's own ``shadow_rays``
and ``supersample`` is a parameter of this stage).

Artifacts
---------
=========================  ===============================================================
read ``render.request``    ``request.json`` (view, objects, ``shadow_rays``,
                           ``supersample``) and ``objects/*`` (their meshes)
read ``pixel_data``,       the view's Pixel Data Array, its photograph, its camera, the
``hdr``, ``cameras``       scene (:mod:`relight.transport.forward_inputs`)
read ``geometry``,         ... mesh, patches, the one Light, reflectances, and the cached
``patches``, ``light``,    radiosity solution with its form factors and direct light
``materials``,
``form_factors``,
``radiosity``
written ``render.exr``     the composite, linear, photo units (float32)
written ``render.png``     its tone-mapped 8-bit preview
written ``render.json``    the figures of the insertion (also the stage's figures)
=========================  ===============================================================
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Literal

from pydantic import Field

from relight.insertion.pixel_data import needs_render, view_camera
from relight.insertion.request import InsertionSettings
from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage

if TYPE_CHECKING:
    import numpy as np

    from relight.core.cameras import ViewCamera
    from relight.insertion.inserted_object import InsertedObject
    from relight.transport.raycast import RayCaster

DEFAULTS = InsertionSettings()
"""The parameters' defaults are the library's."""

MIN_GRID_RAYS = 4
"""The light's jittered grid is split for at least this many shadow rays per point."""


class InsertParams(StageParams):
    adaptive: bool = Field(
        DEFAULTS.adaptive, description="choose shadow rays per pixel from the variance"
    )
    adaptive_min_rays: int = Field(
        DEFAULTS.adaptive_min_rays, ge=1, le=1024, description="rays per pixel before the oracle"
    )
    oracle_rel_stderr: float = Field(
        DEFAULTS.oracle_rel_stderr,
        gt=0,
        lt=1,
        description="the oracle stops at this relative standard error",
    )
    per_pixel_shafts: bool = Field(
        DEFAULTS.per_pixel_shafts, description="refine the hierarchy's leaf blocks to pixels"
    )
    triangle_test: Literal["auto", "always", "never"] = Field(
        DEFAULTS.triangle_test,
        description="test the objects' triangles against the leaf shafts (auto: objects "
        "filling little of their bounding box)",
    )
    max_candidate_fraction: float = Field(
        DEFAULTS.max_candidate_fraction,
        gt=0,
        le=1,
        description="recompute every pixel when more than this share may change",
    )
    object_rays: int = Field(
        DEFAULTS.object_rays,
        ge=1,
        le=4096,
        description="rays per object triangle for its form factors",
    )
    patch_points: int = Field(
        DEFAULTS.patch_points,
        ge=1,
        le=1024,
        description="points per shadowed real patch for its change of direct light",
    )
    gather_rays: int = Field(
        DEFAULTS.gather_rays, ge=1, le=1024, description="gather rays for changed indirect"
    )
    gather_min_form_factor: float = Field(
        DEFAULTS.gather_min_form_factor,
        ge=0,
        description="pixels seeing an object under a larger form factor gather its light",
    )
    gather_max_pixels: int = Field(
        DEFAULTS.gather_max_pixels, ge=1, description="at most this many pixels gather"
    )
    change_threshold: float = Field(
        DEFAULTS.change_threshold,
        ge=0,
        lt=1,
        description="relative change below which a pixel stays the photo",
    )
    radiosity_tol: float = Field(
        DEFAULTS.radiosity_tol,
        gt=0,
        lt=0.1,
        description="relative error bound of the incremental radiosity solve",
    )
    max_object_patches: int = Field(
        DEFAULTS.max_object_patches,
        ge=1,
        le=100_000,
        description="objects with more triangles join the radiosity system as this many patches",
    )
    seed: int = Field(0, description="random seed")


def _surface_point(
    point, camera: ViewCamera, caster: RayCaster, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """A bundle POINT (world [x, y, z], or {view, pixel}) and the surface normal there."""
    import numpy as np

    if isinstance(point, dict):
        if point.get("view") != camera.name:
            raise StageFailure(
                f"{where}: points in view {point.get('view')!r} need that "
                f"view's camera; this render is of {camera.name!r}"
            )
        o, d = camera.pixel_rays(np.asarray(point["pixel"], np.float64).reshape(1, 2))
    else:
        p = np.asarray(point, np.float64).reshape(1, 3)
        o = np.asarray(camera.center_in_world, np.float64).reshape(1, 3)
        d = p - o
    hits = caster.intersect(o, d)
    if not hits.hit[0]:
        raise StageFailure(f"{where}: the ray to {point} meets no surface")
    n = caster.face_normals[hits.prim_id[0]]
    if n @ d[0] > 0:
        n = -n
    return hits.points(o, d)[0], n


def _objects(
    ctx: StageContext, request: dict, camera: ViewCamera, caster: RayCaster
) -> list[InsertedObject]:
    """The request's objects, placed (a ``transform``, or ``place`` on a surface point)."""
    import numpy as np

    from relight.core.mesh_io import MeshFormatError, load_polygon_mesh
    from relight.insertion.inserted_object import InsertedObject, InsertionError, place_on_surface

    tree = ctx.input("request")
    out = []
    for i, spec in enumerate(request.get("objects", [])):
        where = f"render.objects[{i}] ({spec.get('name')!r})"
        try:
            mesh = load_polygon_mesh(tree / spec["mesh"])
        except (MeshFormatError, KeyError) as exc:
            raise StageFailure(f"{where}.mesh: {exc}") from None
        if spec.get("place") is not None:
            place = spec["place"]
            point, normal = _surface_point(place["on"], camera, caster, f"{where}.place.on")
            m = place_on_surface(
                point, normal, place.get("offset_m", 0.0), place.get("yaw_deg", 0.0)
            )
        else:
            m = np.asarray(spec.get("transform") or np.eye(4), dtype=np.float64)
        try:
            out.append(
                InsertedObject(
                    mesh.vertices,
                    mesh.faces,
                    np.asarray(spec["albedo"]),
                    m,
                    spec.get("name", f"object{i}"),
                )
            )
        except InsertionError as exc:
            raise StageFailure(f"{where}: {exc}") from None
    if not out:
        raise StageFailure("render.request: no objects to insert")
    return out


def _settings(prm: InsertParams, request: dict) -> InsertionSettings:
    """The update's settings: the stage's parameters, the request's rays and supersampling
    (the ray offset is the Pixel Data Array's)."""
    fields = {k: v for k, v in prm.model_dump().items() if k != "seed"}
    return InsertionSettings(
        shadow_rays=int(request.get("shadow_rays", DEFAULTS.shadow_rays)),
        supersample=int(request.get("supersample", DEFAULTS.supersample)),
        **fields,
    )


@stage(
    name="insert_objects",
    version="4",  # the light's intensity from the Pixel Data Array (float32)
    inputs={
        "request": "render.request",
        "pixel_data": "pixel_data",
        "hdr": "hdr",
        "geometry": "geometry",
        "patches": "patches",
        "form_factors": "form_factors",
        "radiosity": "radiosity",
        "light": "light",
        "materials": "materials",
        "cameras": "cameras",
    },
    outputs=("render",),
    params=InsertParams,
    needed=needs_render,
    libraries=("embreex", "OpenImageIO", "numpy"),
    exports={
        "render/render.exr": "render_{render_index}.exr",
        "render/render.png": "render_{render_index}.png",
    },
)
def insert_objects(ctx: StageContext) -> None:
    """Differential rendering of the inserted objects into the photograph."""
    import numpy as np

    from relight.core.artifacts.form_factors import load_form_factors
    from relight.core.artifacts.hdr import read_view_photo
    from relight.core.artifacts.json_files import read_json
    from relight.core.artifacts.pixel_data import load_pixel_data
    from relight.core.artifacts.radiosity import load_direct_irradiance, load_radiosity
    from relight.core.imageio import tonemap_preview, write_exr, write_png
    from relight.insertion import differential
    from relight.insertion.indirect_change import SceneRadiosity
    from relight.insertion.inserted_object import InsertionError
    from relight.insertion.pixel_data_array import PixelDataError
    from relight.transport.forward_inputs import forward_inputs

    request = read_json(ctx.input("request") / "request.json", "render.request")
    camera = view_camera(ctx, request["view"])
    scene = forward_inputs(ctx)
    try:
        data = load_pixel_data(ctx.input("pixel_data"))
    except PixelDataError as exc:
        raise StageFailure(f"pixel_data: {exc}") from None
    photo = read_view_photo(ctx.input("hdr"), request["view"], camera)
    F, _ = load_form_factors(ctx.input("form_factors"))
    radiosity = SceneRadiosity(
        load_radiosity(ctx.input("radiosity"), scene.patches),
        np.asarray(F),
        load_direct_irradiance(ctx.input("radiosity")),
    )
    objects = _objects(ctx, request, camera, scene.caster)
    settings = _settings(ctx.params, request)
    rng = np.random.default_rng(ctx.params.seed)
    light = scene.light.with_sampler(max(settings.shadow_rays, MIN_GRID_RAYS), rng)
    try:
        result = differential.insert_objects(
            data,
            photo,
            camera,
            scene.mesh,
            scene.caster,
            light,
            objects,
            scene.reflectance,
            radiosity,
            rng=rng,
            settings=settings,
        )
    except InsertionError as exc:
        raise StageFailure(f"insert_objects: {exc}") from None
    out = ctx.output("render")
    write_exr(out / "render.exr", result.composite)
    write_png(out / "render.png", tonemap_preview(result.composite))
    (out / "render.json").write_text(json.dumps(result.figures, indent=1, default=float))
    ctx.figures.update({k: v for k, v in result.figures.items() if k != "seconds_by_phase"})
