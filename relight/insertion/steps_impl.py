"""Bodies of the ``pixel_data`` and ``insert_objects`` stages (declared in
:mod:`relight.insertion.steps`; Grosch, Müller, Kresse 2003, sections 3 and 4).

Artifacts written
-----------------
=========================  ===============================================================
``pixel_data/``            the view's Pixel Data Array
(:func:`relight.insertion.pixel_data_array.save_pixel_data`:
                           one ``.npy`` per per-pixel array, the shaft hierarchy's levels,
                           ``pixel_data.json``); loaded memory-mapped by ``insert_objects``
``render/render.exr``      the composite, linear, photo units (float32)
``render/render.png``      its tone-mapped 8-bit preview
``render/render.json``     the figures of the insertion (also the stage's figures)
=========================  ===============================================================

Read: ``render.view`` (``view.json``), ``render.request`` (``request.json``, ``objects/*``),
``cameras``, ``geometry``, ``patches``, ``form_factors``, ``radiosity``, ``light``,
``materials``, ``light.position`` (``light_position.json``), ``hdr`` (``<view><ext>``),
through the readers of :mod:`relight.inverse.steps_impl` and :mod:`relight.transport.steps_impl`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from relight.core.artifacts.json_files import read_json
from relight.pipeline.stage import StageContext, StageFailure

logger = logging.getLogger(__name__)

HDR_SUFFIXES = (".exr", ".hdr", ".tif", ".tiff", ".pfm")
RAY_OFFSET_REL = 1e-5
"""Secondary-ray offset as a fraction of the scene's bounding-box diagonal."""


def _camera(tree: Path, view: str):
    from relight.core.cameras import CameraModelError, load_cameras

    try:
        cameras = load_cameras(tree)
    except CameraModelError as exc:
        raise StageFailure(f"cameras: {exc}") from None
    if view not in cameras:
        raise StageFailure(f"render.view: {view!r} is not an image of the camera model")
    return cameras[view]


def _photo(tree: Path, view: str, camera) -> np.ndarray:
    from relight.core.imageio import read_image

    for suffix in HDR_SUFFIXES:
        path = Path(tree) / f"{view}{suffix}"
        if path.is_file():
            photo = read_image(path, rgb=True)
            if photo.shape[:2] != (camera.height, camera.width):
                raise StageFailure(
                    f"hdr: {view} is {photo.shape[1]}x{photo.shape[0]} but its camera "
                    f"{camera.width}x{camera.height}"
                )
            return photo
    raise StageFailure(f"hdr: no HDR photograph of view {view!r} in the artifact")


def _scene(ctx: StageContext):
    """Mesh, its caster, patches, the light (model, position, extent), reflectances, offset."""
    from relight.transport.steps_impl import forward_inputs

    mesh, caster, patches, light, position, extent, rho = forward_inputs(ctx)
    diagonal = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    offset = RAY_OFFSET_REL * max(diagonal, 1e-3)
    return mesh, caster, patches, light, position, extent, rho, offset


def run_pixel_data(ctx: StageContext) -> None:
    """Render the view once without objects and keep its per-pixel buffers and shafts."""
    from relight.insertion.pixel_data_array import pixel_data_from_render, save_pixel_data
    from relight.transport.render_view import render_view
    from relight.transport.steps_impl import load_radiosity

    prm = ctx.params
    view = read_json(ctx.input("view") / "view.json", "render.view")["view"]
    camera = _camera(ctx.input("cameras"), view)
    mesh, caster, patches, light, position, extent, rho, offset = _scene(ctx)
    solution = load_radiosity(ctx.input("radiosity"), patches)
    ctx.progress(0.0, f"rendering {view} for its Pixel Data Array")
    render = render_view(
        camera,
        mesh,
        caster,
        rho,
        light.intensity_world,
        position,
        extent,
        solution,
        rng=np.random.default_rng(prm.seed),
        shadow_rays=prm.shadow_rays,
        indirect=prm.indirect,
        gather_strata=prm.gather_strata,
        ray_offset_m=offset,
    )
    data = pixel_data_from_render(
        render,
        position,
        extent,
        shadow_rays=prm.shadow_rays,
        ray_offset_m=offset,
        block_size=prm.block_size,
        scene=caster,
        intensity_fn=light.intensity_world,
    )
    save_pixel_data(data, ctx.output("pixel_data"))
    ctx.figures.update(
        view=view,
        pixels=int(camera.width * camera.height),
        bytes_per_pixel=round(data.bytes_per_pixel, 1),
        memory_mb=round(data.memory_bytes / 2**20, 2),
        shaft_nodes=data.hierarchy.nodes,
        seconds_render=round(float(render.seconds.get("total", 0.0)), 3),
    )


def _objects(ctx: StageContext, request: dict, camera, caster):
    """The request's objects as :class:`relight.insertion.differential.InsertedObject`, placed."""
    from relight.core.mesh_io import MeshFormatError, load_polygon_mesh
    from relight.insertion.differential import InsertedObject, InsertionError, place_on_surface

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


def _surface_point(point, camera, caster, where: str):
    """A bundle POINT (world [x, y, z], or {view, pixel}) and the surface normal there."""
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


def run_insert_objects(ctx: StageContext) -> None:
    """Differential rendering of the request's objects into the view's photograph."""
    from relight.core.artifacts.form_factors import load_form_factors
    from relight.core.imageio import tonemap_preview, write_exr, write_png
    from relight.insertion.differential import (
        InsertionError,
        InsertionSettings,
        SceneRadiosity,
        insert_objects,
    )
    from relight.insertion.pixel_data_array import PixelDataError, load_pixel_data, make_light
    from relight.transport.steps_impl import load_radiosity

    prm = ctx.params
    request = read_json(ctx.input("request") / "request.json", "render.request")
    view = request["view"]
    camera = _camera(ctx.input("cameras"), view)
    mesh, caster, patches, light, position, extent, rho, offset = _scene(ctx)
    try:
        data = load_pixel_data(ctx.input("pixel_data"))
    except PixelDataError as exc:
        raise StageFailure(f"pixel_data: {exc}") from None
    photo = _photo(ctx.input("hdr"), view, camera)
    solution = load_radiosity(ctx.input("radiosity"), patches)
    F, _ = load_form_factors(ctx.input("form_factors"))
    E_direct = np.load(ctx.input("radiosity") / "E_direct.npy", allow_pickle=False)
    objects = _objects(ctx, request, camera, caster)
    shadow_rays = int(request.get("shadow_rays", 16))
    rng = np.random.default_rng(prm.seed)
    settings = InsertionSettings(
        shadow_rays=shadow_rays,
        adaptive=prm.adaptive,
        adaptive_min_rays=prm.adaptive_min_rays,
        oracle_rel_stderr=prm.oracle_rel_stderr,
        supersample=int(request.get("supersample", 3)),
        object_rays=prm.object_rays,
        gather_rays=prm.gather_rays,
        change_threshold=prm.change_threshold,
        ray_offset_m=offset,
    )
    try:
        result = insert_objects(
            data,
            photo,
            camera,
            mesh,
            caster,
            make_light(light.intensity_world, position, extent, max(shadow_rays, 4), rng),
            objects,
            rho,
            SceneRadiosity(solution, np.asarray(F), E_direct),
            rng=rng,
            settings=settings,
        )
    except InsertionError as exc:
        raise StageFailure(f"insert_objects: {exc}") from None
    out = ctx.output("render")
    write_exr(out / "render.exr", result.composite)
    write_png(out / "render.png", tonemap_preview(result.composite))
    figures = {k: v for k, v in result.figures.items() if k != "seconds_by_phase"}
    (out / "render.json").write_text(json.dumps(result.figures, indent=1, default=float))
    ctx.figures.update(figures)
