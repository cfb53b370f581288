"""Stage ``pixel_data``: a view rendered once without objects, and its Pixel Data Array kept.

Grosch, Müller, Kresse 2003, section 3.1 (after Loscos et al. 1999): after the first
lighting simulation every pixel keeps what an object insertion needs to update it (its point,
normal, polygon, patch, reflectance, unoccluded and direct light, visibility, indirect light)
and the view keeps the pixel-shaft hierarchy over the points
(:mod:`relight.insertion.pixel_data_array`). The render is the forward renderer's
(:func:`relight.transport.render_view.render_view`) with one sample per pixel.

Artifacts
---------
=========================  ===============================================================
read ``render.view``       ``view.json``: which view (``{"view": name}``)
read ``cameras``,          the view's camera, the scene (:mod:`relight.transport.forward_inputs`:
``geometry``,              mesh, patches, the one Light, reflectances) and the radiosity
``patches``, ``light``,    solution (:mod:`relight.core.artifacts.radiosity`)
``materials``,
``radiosity``
written ``pixel_data/``    the view's Pixel Data Array (:mod:`relight.core.artifacts.pixel_data`:
                           one ``.npy`` per per-pixel array, the shaft hierarchy's levels,
                           ``pixel_data.json``); loaded memory-mapped by ``insert_objects``
=========================  ===============================================================
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import Field

from relight.pipeline.stage import SceneFacts, StageContext, StageFailure, StageParams, stage

if TYPE_CHECKING:
    from relight.core.cameras import ViewCamera
    from relight.core.mesh_io import PolygonMesh


def needs_render(facts: SceneFacts) -> str | None:
    """The insertion stages run for a bundle that asks for a render."""
    return None if "render.view" in facts.provided else "no render in the bundle"


def view_camera(ctx: StageContext, view: str) -> ViewCamera:
    """The camera of view ``view`` in the stage's ``cameras`` input."""
    from relight.core.artifacts.cameras import load_camera_model

    cameras = load_camera_model(ctx.input("cameras"))
    if view not in cameras:
        raise StageFailure(f"render.view: {view!r} is not an image of the camera model")
    return cameras[view]


def ray_offset_m(mesh: PolygonMesh) -> float:
    """Secondary-ray offset, metres: the forward renderer's default for this scene
    (:data:`relight.transport.render_view.RAY_OFFSET_REL` x its bounding-box diagonal)."""
    import numpy as np

    from relight.transport.render_view import RAY_OFFSET_REL

    diagonal = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    return RAY_OFFSET_REL * max(diagonal, 1e-3)


class PixelDataParams(StageParams):
    shadow_rays: int = Field(64, ge=1, le=1024, description="shadow rays per pixel, first pass")
    block_size: int = Field(
        8, ge=1, le=64, description="leaf pixel-block size of the shaft hierarchy"
    )
    indirect: Literal["gather", "vertex", "constant"] = Field(
        "gather", description="indirect light: final gathering, or the paper's vertex interpolation"
    )
    gather_strata: int = Field(6, ge=1, le=32, description="m: m x m final-gather rays per pixel")
    seed: int = Field(0, description="random seed")


@stage(
    name="pixel_data",
    version="4",  # light_intensity: the light's intensity toward each pixel
    inputs={
        "view": "render.view",
        "cameras": "cameras",
        "geometry": "geometry",
        "patches": "patches",
        "radiosity": "radiosity",
        "light": "light",
        "materials": "materials",
    },
    outputs=("pixel_data",),
    params=PixelDataParams,
    needed=needs_render,
    libraries=("embreex", "numpy"),
)
def pixel_data(ctx: StageContext) -> None:
    """Per pixel: position, normal, polygon, reflectance, direct and indirect light."""
    import numpy as np

    from relight.core.artifacts.json_files import read_json
    from relight.core.artifacts.pixel_data import save_pixel_data
    from relight.core.artifacts.radiosity import load_radiosity
    from relight.insertion.pixel_data_array import pixel_data_from_render
    from relight.transport.forward_inputs import forward_inputs
    from relight.transport.render_view import render_view

    prm = ctx.params
    view = read_json(ctx.input("view") / "view.json", "render.view")["view"]
    camera = view_camera(ctx, view)
    scene = forward_inputs(ctx)
    offset = ray_offset_m(scene.mesh)
    solution = load_radiosity(ctx.input("radiosity"), scene.patches)
    ctx.progress(0.0, f"rendering {view} for its Pixel Data Array")
    render = render_view(
        camera,
        scene.mesh,
        scene.caster,
        scene.reflectance,
        scene.light,
        solution,
        rng=np.random.default_rng(prm.seed),
        shadow_rays=prm.shadow_rays,
        indirect=prm.indirect,
        gather_strata=prm.gather_strata,
        ray_offset_m=offset,
    )
    data = pixel_data_from_render(
        render,
        scene.light,
        shadow_rays=prm.shadow_rays,
        ray_offset_m=offset,
        block_size=prm.block_size,
        scene=scene.caster,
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
