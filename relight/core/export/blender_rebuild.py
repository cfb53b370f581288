"""Rebuild a room exported by relight in Blender, and optionally render a view with Cycles.

This file is a template: :func:`relight.core.export.blender_script.write_blender_script`
copies it with the scene's data in ``SCENE`` (geometry, reflectances, the light with its IES
file re-indexed for Cycles, the cameras, the inserted objects). It runs inside Blender
(``blender --python blender_scene.py -- [options]``) or with the ``bpy`` module
(``python blender_scene.py [options]``); it imports nothing of relight.

Options: ``--render VIEW OUT.exr`` renders that view (linear EXR in the photographs' units),
``--samples N``, ``--scale PERCENT`` (resolution), ``--save FILE.blend``, ``--no-objects``
(leave the inserted objects out: the room as photographed).

Units: every light and surface is set so that Cycles' scene-linear output is the
photographs' radiance: a point light of power P (W) with an IES node's factor f emits
P / (4 pi) x f W/sr, the factor being the file's value x 4 pi / 177.83; the power written
makes that the recovered intensity. Film exposure 0, no clamping, no denoising, box filter.
"""

import argparse
import json  # noqa: F401  (the exporter's SCENE line reads its data with it)
import sys

import bpy  # Blender's own module: there is no other way to drive it
from mathutils import Matrix

SCENE: dict = {}
"""Filled in by the exporter."""


def _diffuse_material(name: str, rgb) -> "bpy.types.Material":
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):  # always on from 5.0 (and deprecated)
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    bsdf = nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (rgb[0], rgb[1], rgb[2], 1.0)
    bsdf.inputs["Roughness"].default_value = 0.0
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return mat


def _mesh_object(entry: dict, collection) -> None:
    mesh = bpy.data.meshes.new(entry["name"])
    mesh.from_pydata(entry["vertices"], [], entry["faces"])
    mesh.update()
    mesh.materials.append(_diffuse_material(entry["name"], entry["rgb"]))
    obj = bpy.data.objects.new(entry["name"], mesh)
    collection.objects.link(obj)


def _light(entry: dict, collection) -> None:
    data = bpy.data.lights.new("relight_light", type="POINT")
    data.energy = entry["power_w"]
    data.color = entry["color"]
    data.shadow_soft_size = entry["radius_m"]
    if hasattr(data, "use_soft_falloff"):
        data.use_soft_falloff = False
    if bpy.app.version < (5, 0, 0) or not data.use_nodes:
        data.use_nodes = True
    text = bpy.data.texts.new("light_cycles.ies")
    text.from_string(entry["ies_text"])
    nodes, links = data.node_tree.nodes, data.node_tree.links
    nodes.clear()
    ies = nodes.new("ShaderNodeTexIES")
    ies.mode = "INTERNAL"
    ies.ies = text
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    out = nodes.new("ShaderNodeOutputLight")
    links.new(ies.outputs["Fac"], emission.inputs["Strength"])
    links.new(emission.outputs["Emission"], out.inputs["Surface"])
    obj = bpy.data.objects.new("relight_light", data)
    obj.matrix_world = Matrix(entry["matrix_world"])
    collection.objects.link(obj)


def _camera(entry: dict, collection) -> None:
    data = bpy.data.cameras.new(entry["name"])
    data.sensor_fit = "HORIZONTAL"
    data.sensor_width = entry["sensor_width_mm"]
    data.lens = entry["lens_mm"]
    data.shift_x, data.shift_y = entry["shift_x"], entry["shift_y"]
    data.clip_start, data.clip_end = 0.01, 1000.0
    obj = bpy.data.objects.new(entry["name"], data)
    obj.matrix_world = Matrix(entry["matrix_world"])
    collection.objects.link(obj)


def _render_settings(scene, samples: int) -> None:
    scene.render.engine = "CYCLES"
    cyc = scene.cycles
    cyc.device = "CPU"
    cyc.samples = samples
    cyc.use_denoising = False
    cyc.use_adaptive_sampling = False
    cyc.sample_clamp_direct = 0.0
    cyc.sample_clamp_indirect = 0.0
    cyc.max_bounces = cyc.diffuse_bounces = 64
    cyc.pixel_filter_type = "BOX"
    cyc.filter_width = 1.0
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    world = bpy.data.worlds.new("relight_world")
    world.color = (0.0, 0.0, 0.0)
    scene.world = world
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"


def build(samples: int = 64, with_objects: bool = True):
    """The room (and the render's inserted objects) in an empty Blender scene."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    collection = scene.collection
    for entry in SCENE["polygons"] + (SCENE["objects"] if with_objects else []):
        _mesh_object(entry, collection)
    _light(SCENE["light"], collection)
    for entry in SCENE["cameras"]:
        _camera(entry, collection)
    _render_settings(scene, samples)
    return scene


def use_camera(scene, cam: dict) -> None:
    """Make ``cam`` the scene's camera: its image size and pixel aspect."""
    scene.camera = bpy.data.objects[cam["name"]]
    scene.render.resolution_x, scene.render.resolution_y = cam["width"], cam["height"]
    scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = cam.get("pixel_aspect", (1, 1))


def render(scene, view: str, out_path: str, scale_percent: int) -> None:
    """Render ``view`` to a linear EXR at ``out_path``."""
    cam = next((c for c in SCENE["cameras"] if c["name"] == view), None)
    if cam is None:
        raise SystemExit(f"no view {view!r}; views are {[c['name'] for c in SCENE['cameras']]}")
    use_camera(scene, cam)
    scene.render.resolution_percentage = scale_percent
    scene.render.filepath = out_path
    bpy.ops.render.render(write_still=True)


def main(argv) -> None:
    parser = argparse.ArgumentParser(description="rebuild a relight room in Blender")
    parser.add_argument("--render", nargs=2, metavar=("VIEW", "OUT_EXR"))
    parser.add_argument("--samples", type=int, default=SCENE.get("samples", 64))
    parser.add_argument("--scale", type=int, default=100, help="resolution, percent")
    parser.add_argument("--save", metavar="FILE_BLEND")
    parser.add_argument("--no-objects", action="store_true", help="the room as photographed")
    args = parser.parse_args(argv)
    scene = build(args.samples, not args.no_objects)
    if args.save:
        bpy.ops.wm.save_as_mainfile(filepath=args.save)
    if args.render:
        render(scene, args.render[0], args.render[1], args.scale)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:])
