"""The exported Blender script rendered by Cycles (``bpy``, in its own environment because it
pins numpy < 2: ``make bpy-setup`` makes ``.venv-bpy``, or ``RELIGHT_BPY_PYTHON`` names an
interpreter that has ``bpy``) against the photograph (rendered by Mitsuba 3, an independent
renderer): 8x8-pixel block means on the directly lit surfaces, no scale fitted.

The scene is the example room as truth.json gives it, written by our exporter: this checks the
export (units, IES re-indexing, light and camera placement), not the reconstruction. The
measured numbers on a reconstructed room are in docs/exports.md.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from relight.core.export.blender_script import write_blender_script
from relight.core.imageio import read_image
from tests.export_scenes import truth_scene

REPO = Path(__file__).resolve().parents[1]
BLOCK_PX = 8
BLOCK_RTOL = 0.03  # the 3 % per block
SAMPLES = 32  # per pixel: Cycles' noise in an 8x8 block (of 2x2-averaged pixels) stays < 1 %


def _bpy_python() -> str:
    candidates = [os.environ.get("RELIGHT_BPY_PYTHON"), str(REPO / ".venv-bpy" / "bin" / "python")]
    for c in candidates:
        if c and Path(c).is_file():
            return c
    pytest.skip("no Python with bpy: run make bpy-setup (or set RELIGHT_BPY_PYTHON)")


def _directly_lit(scene, truth: dict, width: int, height: int, scale: int) -> np.ndarray:
    """bool (H, W) at the render's resolution: the pixel sees a room surface (not an inserted
    object) inside the spot's full beam that sees the light, objects casting shadows (the
    ceiling and upper walls get indirect light only)."""
    from relight.transport.raycast import RayCaster

    cam = next(iter(scene.cameras.values()))
    vertices, faces = [scene.mesh.vertices], [scene.mesh.faces]
    offset = len(scene.mesh.vertices)
    for obj in scene.objects:
        vertices.append(np.asarray(obj.vertices, float))
        faces.append(np.asarray(obj.faces, np.int64) + offset)
        offset += len(obj.vertices)
    caster = RayCaster(np.vstack(vertices), np.vstack(faces))
    w, h = width // scale, height // scale
    u, v = np.meshgrid((np.arange(w) + 0.5) * scale, (np.arange(h) + 0.5) * scale)
    o, d = cam.pixel_rays(np.stack([u.ravel(), v.ravel()], axis=1))
    hits = caster.intersect(o, d)
    on_room = np.isfinite(hits.t) & (hits.prim_id < len(scene.mesh.faces))
    p = o + d * np.where(np.isfinite(hits.t), hits.t, 0.0)[:, None]
    to_light = np.asarray(truth["light_position"]) - p
    dist = np.linalg.norm(to_light, axis=1)
    axis = np.asarray(truth["light_axis"])
    in_beam = (-to_light / dist[:, None]) @ axis > np.cos(np.radians(truth["beam_deg"]))
    seen = ~caster.occluded(p + 1e-4 * to_light / dist[:, None], to_light, tfar=dist - 2e-3)
    return (on_room & in_beam & seen).reshape(h, w)


def _blocks(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[0] // BLOCK_PX * BLOCK_PX, img.shape[1] // BLOCK_PX * BLOCK_PX
    return img[:h, :w].reshape(h // BLOCK_PX, BLOCK_PX, w // BLOCK_PX, BLOCK_PX, -1).mean((1, 3))


def _render_and_compare(
    scene, truth: dict, photo_path: Path, tmp_path: Path, objects: bool = False
) -> np.ndarray:
    """Export ``scene``, render its first view with Cycles at half resolution and return the
    relative error of every wholly, directly lit 8x8 block of the photograph's luminance."""
    python = _bpy_python()
    view = next(iter(scene.cameras))
    write_blender_script(scene, tmp_path / "blender_scene.py", SAMPLES)
    out = tmp_path / "render.exr"
    args = ["--render", view, str(out), "--samples", str(SAMPLES), "--scale", "50"]
    proc = subprocess.run(
        [python, str(tmp_path / "blender_scene.py"), *args, *([] if objects else ["--no-objects"])],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0 and out.is_file(), proc.stderr[-2000:]
    render = np.asarray(read_image(out))[..., :3]
    photo = np.asarray(read_image(photo_path))[..., :3]
    h, w = render.shape[:2]
    photo = photo[: 2 * h, : 2 * w].reshape(h, 2, w, 2, 3).mean((1, 3))  # the render is 50 %
    lit = _directly_lit(scene, truth, 2 * w, 2 * h, 2)
    lit_blocks = _blocks(lit[:, :, None].astype(float))[:, :, 0] == 1.0  # wholly lit
    luma = np.array([0.2126, 0.7152, 0.0722])
    rel = (_blocks(render) @ luma)[lit_blocks] / (_blocks(photo) @ luma)[lit_blocks] - 1.0
    assert lit_blocks.sum() >= 40, "too few lit blocks to judge"
    worst = np.abs(rel).max()
    print(f"{lit_blocks.sum()} lit blocks: median {np.median(rel):+.4f}, max |rel| {worst:.4f}")
    return rel


def test_exported_room_renders_the_photograph(example_room: Path, tmp_path: Path):
    truth = json.loads((example_room / "truth.json").read_text())
    photo = example_room / "bundle" / "photos" / "view0.exr"
    rel = _render_and_compare(truth_scene(example_room), truth, photo, tmp_path)
    assert np.abs(np.median(rel)) < 0.005  # no scale left to fit
    assert np.abs(rel).max() < BLOCK_RTOL


def test_inserted_object_renders_the_truth_with_the_object(example_room: Path, tmp_path: Path):
    """The render's sphere exported with the room: Cycles against Mitsuba's render of the room
    with the sphere (its shadow and the light it reflects included)."""
    _bpy_python()
    truth = json.loads((example_room / "truth.json").read_text())
    photo = example_room / "truth_with_object.exr"
    scene = truth_scene(example_room, with_objects=True)
    rel = _render_and_compare(scene, truth, photo, tmp_path, objects=True)
    assert np.abs(np.median(rel)) < 0.005
    assert np.abs(rel).max() < BLOCK_RTOL


def test_asymmetric_tilted_light_renders_the_photograph(tmp_path: Path):
    """The ``asym-room`` preset: a spot tilted 30 degrees off nadir with a projected texture
    (a lobe off-axis, brighter towards one side, coloured): what the Cycles convention gets
    wrong when the LM-63 file is used as is."""
    from tests.export_scenes import mitsuba_spot_scene
    from tests.scenes import render_scene

    _bpy_python()  # skip before rendering the photograph
    root = render_scene("asym-room", tmp_path / "asym", spp=64, brackets=False)
    truth = json.loads((root / "truth.json").read_text())
    photo = root / "bundle" / "photos" / "view0.exr"
    rel = _render_and_compare(mitsuba_spot_scene(root), truth, photo, tmp_path)
    assert np.abs(np.median(rel)) < 0.01
    assert np.abs(rel).max() < BLOCK_RTOL


def vendor_texture(cutoff_deg: float, size: int = 64) -> np.ndarray:
    """A real asymmetric luminaire (RAB ``flood_2.1.IES``, a type B floodlight) as the
    projected texture of a Mitsuba spot aimed along its nadir: texel (row v, column u) holds
    the vendor's candela toward the texel's direction (luminaire x = spot x, y = -spot y),
    scaled to a maximum of 1; directions beyond the cutoff are dark in any case."""
    from relight.core.photometry_ies import read_ies

    phot = REPO.parent / "shared" / "data" / "photometry" / "ies_rab_echowuzangye"
    vendor = read_ies(phot / "flood_2.1.IES").to_goniometric(units_per_candela=1.0)
    t = np.tan(np.radians(cutoff_deg))
    c = (np.arange(size) + 0.5) / size
    v, u = np.meshgrid(c, c, indexing="ij")
    d = np.stack([(2 * u - 1) * t, (2 * v - 1) * t, np.ones_like(u)], axis=-1).reshape(-1, 3)
    d_lum = d * np.array([1.0, -1.0, -1.0])
    cd = vendor.intensity(d_lum)[:, 1].reshape(size, size)
    return np.repeat((cd / cd.max())[:, :, None], 3, axis=2)


def test_vendor_ies_light_tilted_renders_the_photograph(tmp_path: Path):
    """A real vendor's asymmetric distribution (RAB flood_2.1.IES inside a 60 degree cone),
    tilted 30 degrees and turned about its axis, rendered by Mitsuba; the export is given the
    vendor's table as the spot emits it."""
    import dataclasses

    from examples.presets import preset
    from tests.export_scenes import mitsuba_spot_scene
    from tests.scenes import render_scene

    _bpy_python()  # skip before rendering the photograph
    desc = preset("asym-room")
    light = dataclasses.replace(
        desc.light, texture=vendor_texture(desc.light.cutoff_deg), beam_deg=59.0,
        up=(0.6, 0.8, 0.0), rgb=(20.0, 19.0, 17.0),
    )  # fmt: skip
    root = render_scene(desc.replace(light=light), tmp_path / "vendor", spp=64, brackets=False)
    truth = json.loads((root / "truth.json").read_text())
    photo = root / "bundle" / "photos" / "view0.exr"
    rel = _render_and_compare(mitsuba_spot_scene(root), truth, photo, tmp_path)
    assert np.abs(np.median(rel)) < 0.01
    assert np.abs(rel).max() < BLOCK_RTOL


PROJECT_SNIPPET = """
import importlib.util, json, sys
import bpy  # noqa: F401  (makes mathutils and bpy_extras importable)
from mathutils import Vector
from bpy_extras.object_utils import world_to_camera_view
spec = importlib.util.spec_from_file_location("room", sys.argv[1])
room = importlib.util.module_from_spec(spec)
spec.loader.exec_module(room)
scene = room.build(1)
cam = room.SCENE["cameras"][0]
room.use_camera(scene, cam)
points = json.loads(sys.argv[2])
ndc = [list(world_to_camera_view(scene, scene.objects[cam["name"]], Vector(p))) for p in points]
print("NDC", json.dumps(ndc))
"""


def test_blender_camera_projects_as_colmap(example_room: Path, tmp_path: Path):
    """Blender's camera (lens, sensor, shift from an off-centre principal point, pixel aspect
    for fx != fy, pose) maps
    world points to the pixels COLMAP's model gives (``world_to_camera_view``)."""
    import dataclasses

    python = _bpy_python()
    scene = truth_scene(example_room)
    view = scene.cameras["view0"]
    # off-centre principal point, non-square pixels
    shifted = dataclasses.replace(view, params=np.array([251.0, 262.0, 141.0, 131.5]))
    scene = dataclasses.replace(scene, cameras={"view0": shifted})
    write_blender_script(scene, tmp_path / "blender_scene.py", 1)
    px, depth = shifted.project(scene.mesh.vertices)
    front = depth > 0.1
    points = scene.mesh.vertices[front].tolist()
    (tmp_path / "project.py").write_text(PROJECT_SNIPPET)
    proc = subprocess.run(
        [python, str(tmp_path / "project.py"), str(tmp_path / "blender_scene.py"),
         json.dumps(points)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = next(s for s in proc.stdout.splitlines() if s.startswith("NDC "))
    ndc = np.asarray(json.loads(line[4:]))
    u = ndc[:, 0] * shifted.width
    v = (1.0 - ndc[:, 1]) * shifted.height
    np.testing.assert_allclose(np.stack([u, v], axis=1), px[front], atol=1e-3)
    np.testing.assert_allclose(ndc[:, 2], depth[front], rtol=1e-6)


def test_cli_saves_a_blend_file(example_room: Path, tmp_path: Path):
    """``relight export blender RUN_DIR --blend``: the script run by bpy saves room.blend."""
    from relight.pipeline.store import ArtifactStore
    from relight.pipeline.workflow import RUN_META
    from relight.service.cli import main

    python = _bpy_python()
    write_blender_script(truth_scene(example_room), tmp_path / "blender_scene.py", 1)
    store = ArtifactStore(tmp_path / "store")
    formats = {"blender": ["blender_scene.py", "light_cycles.ies"]}
    digest = store.put_files(
        {
            "formats.json": json.dumps(formats).encode(),
            "blender_scene.py": tmp_path / "blender_scene.py",
            "light_cycles.ies": tmp_path / "light_cycles.ies",
        }
    )
    run = tmp_path / "run"
    (run / RUN_META).parent.mkdir(parents=True)
    meta = {"store": str(store.root), "sources": {}, "manifest": {}}
    (run / RUN_META).write_text(json.dumps({**meta, "artifacts": {"scene_export": digest}}))
    argv = ["export", "blender", str(run), "--executor", "inline", "--blend"]
    assert main([*argv, "--bpy-python", python]) == 0
    blend = run / "export" / "room.blend"
    magic = blend.read_bytes()[:7]
    assert magic == b"BLENDER" or magic[:4] == b"\x28\xb5\x2f\xfd"  # plain or zstd (Blender 5)
    assert blend.stat().st_size > 10_000
