"""Stage ``export_scene``: the recovered room in the tools people use (issue 15).

Reads the geometry, the recovered light and reflectances and the cameras and writes the
``scene_export`` artifact, copied into a run's ``export/`` folder. The room only: a render's
inserted objects would make every re-render (``relight render``, ``POST /renders``) run this
stage again; the writers take objects (:class:`relight.core.export.scene.InsertedObject`).

========================  =======================================================================
``scene.usda``            USD stage: polygons, ``UsdPreviewSurface`` reflectances, a
                          ``UsdLux.SphereLight`` with ``ShapingAPI`` -> ``light.ies``, cameras
                          (:mod:`relight.core.export.usd_scene`)
``light.ies``             the goniometric as the run's ``light.ies`` (LM-63, relative photometry)
``light_cycles.ies``      the same table re-indexed for Cycles' horizontal-angle convention
                          (:mod:`relight.core.export.cycles_ies`)
``blender_scene.py``      a self-contained script rebuilding the room in Blender
                          (:mod:`relight.core.export.blender_script`)
``formats.json``          ``{format: [file, ...]}``: what ``relight export FORMAT`` copies
========================  =======================================================================

``relight export {usd,blender} RUN_DIR`` copies one format's files out of this artifact.
"""

from __future__ import annotations

from pydantic import Field

from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage


class ExportSceneParams(StageParams):
    blender_samples: int = Field(
        64, ge=1, le=65536, description="Cycles samples per pixel the Blender script sets"
    )


@stage(
    name="export_scene",
    version="6",  # the room only (no render.request input)
    inputs={
        "geometry": "geometry",
        "light": "light",
        "materials": "materials",
        "cameras": "cameras",
    },
    outputs=("scene_export",),
    params=ExportSceneParams,
    libraries=("numpy", "usd-core"),
    exports={"scene_export/": "export/"},
)
def export_scene(ctx: StageContext) -> None:
    """The room as a USD stage, a Blender script and IES files for lighting tools."""
    import json

    from relight.core.artifacts.cameras import load_camera_model
    from relight.core.artifacts.geometry import load_geometry
    from relight.core.artifacts.light import load_light, load_materials
    from relight.core.export.blender_script import write_blender_script
    from relight.core.export.scene import load_export_scene
    from relight.core.export.usd_scene import write_usd
    from relight.core.photometry_ies import write_ies

    mesh = load_geometry(ctx.input("geometry"))
    rho = load_materials(ctx.input("materials"), list(mesh.polygon_names))
    light = load_light(ctx.input("light"))
    cameras = load_camera_model(ctx.input("cameras"))
    try:
        scene = load_export_scene(mesh, rho, light, cameras)
    except ValueError as exc:
        raise StageFailure(f"export_scene: {exc}") from None
    out = ctx.output("scene_export")
    write_ies(scene.table, out / "light.ies", keywords={"LUMINAIRE": "relight reconstruction"})
    ctx.progress(0.3, "USD")
    write_usd(scene, out / "scene.usda", "light.ies")
    ctx.progress(0.6, "Blender script")
    write_blender_script(scene, out / "blender_scene.py", ctx.params.blender_samples)
    formats = {
        "usd": ["scene.usda", "light.ies"],
        "blender": ["blender_scene.py", "light_cycles.ies"],
    }
    (out / "formats.json").write_text(json.dumps(formats, indent=1))
    ctx.figures.update(
        polygons=len(mesh.polygon_names),
        cameras=len(cameras),
        photo_units_per_candela=scene.photo_units_per_candela,
    )
