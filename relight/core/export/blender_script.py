"""A self-contained Python script that rebuilds the room in Blender (issue 15).

The script is :mod:`relight.core.export.blender_rebuild` with the scene's data filled in
(``SCENE = {...}``): the polygons with their recovered reflectance as Diffuse BSDFs, the
inserted objects, a point light at the recovered position whose object axes are the
luminaire axes (rows of ``luminaire_from_world``) with an IES Texture node holding the table
re-indexed for Cycles (:mod:`relight.core.export.cycles_ies`, embedded as a text block, so
the script needs no other file), its colour and its power in Cycles' units, and every view's
camera with its intrinsics.

Power: the IES file holds candela per 1000 lm; ``photo_units_per_candela`` converts them to
the photographs' units, and Cycles turns a file value c into an intensity of
``P / (4 pi) x c x 1.00001 x 4 pi / 177.83`` W/sr, so ``P = photo_units_per_candela x
cycles_watts_per_candela()`` renders the photographs' radiance with no scale left to fit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.export.cycles_ies import cycles_watts_per_candela, write_cycles_ies
from relight.core.export.scene import ExportScene
from relight.core.export.usd_scene import camera_apertures_mm, usd_camera_rows

TEMPLATE = Path(__file__).with_name("blender_rebuild.py")
PAYLOAD_LINE = "SCENE: dict = {}\n"


def _world_matrix(axes_as_rows: np.ndarray, origin: np.ndarray) -> list[list[float]]:
    """Blender's 4x4 (column vectors): the local axes as columns, then the origin."""
    m = np.eye(4)
    m[:3, :3] = np.asarray(axes_as_rows, float).T
    m[:3, 3] = origin
    return m.tolist()


def blender_camera(cam: ViewCamera) -> dict:
    """A view's camera as Blender's: lens and sensor (mm), shift (fraction of the larger
    image side), pose (COLMAP's x right, y down, z forward -> Blender's looking along -z)."""
    mm = camera_apertures_mm(cam)
    side = float(max(cam.width, cam.height))
    mm_per_px = mm["horizontalAperture"] / cam.width
    return {
        "name": cam.name,
        "width": int(cam.width),
        "height": int(cam.height),
        "lens_mm": mm["focalLength"],
        "sensor_width_mm": mm["horizontalAperture"],
        "shift_x": mm["horizontalApertureOffset"] / mm_per_px / side,
        "shift_y": mm["verticalApertureOffset"] / mm_per_px / side,
        "matrix_world": _world_matrix(usd_camera_rows(cam), cam.center_in_world),
        "pixel_aspect": _pixel_aspect(mm["horizontalAperture"], mm["verticalAperture"], cam),
    }


def _pixel_aspect(h_mm: float, v_mm: float, cam: ViewCamera) -> list[float]:
    """Blender's pixel aspect (x, y), each >= 1: a pixel's width over its height is fy / fx
    (= the film's aspect over the image's)."""
    ratio = (h_mm / cam.width) / (v_mm / cam.height)
    return [ratio, 1.0] if ratio >= 1.0 else [1.0, 1.0 / ratio]


def light_power_w(scene: ExportScene) -> float:
    """Cycles point-light power that reproduces the photographs' radiance."""
    return scene.photo_units_per_candela * cycles_watts_per_candela()


def scene_payload(scene: ExportScene, ies_text: str, samples: int) -> dict:
    """The ``SCENE`` dictionary of the script."""
    polygons = []
    for k, name in enumerate(scene.mesh.polygon_names):
        v, f = scene.polygon_triangles(k)
        polygons.append(
            {
                "name": name,
                "vertices": v.tolist(),
                "faces": f.tolist(),
                "rgb": scene.rho[k].tolist(),
            }
        )
    objects = [
        {"name": f"object_{o.name}", "vertices": np.asarray(o.vertices).tolist(),
         "faces": np.asarray(o.faces).tolist(), "rgb": list(o.rgb)}
        for o in scene.objects
    ]  # fmt: skip
    light = scene.light
    return {
        "polygons": polygons,
        "objects": objects,
        "light": {
            "power_w": light_power_w(scene),
            "color": [float(c) for c in scene.rgb_ratio],
            "radius_m": 0.0 if light.is_point else scene.light_radius_m,
            "matrix_world": _world_matrix(light.luminaire_from_world, light.position_in_world),
            "ies_text": ies_text,
        },
        "cameras": [blender_camera(c) for _, c in sorted(scene.cameras.items())],
        "samples": int(samples),
    }


def write_blender_script(scene: ExportScene, path: Path, samples: int = 64) -> None:
    """The script at ``path`` and, beside it, ``light_cycles.ies`` (the table it embeds)."""
    path = Path(path)
    ies_path = path.with_name("light_cycles.ies")
    write_cycles_ies(scene.table, ies_path)
    payload = scene_payload(scene, ies_path.read_text(), samples)
    source = TEMPLATE.read_text()
    if PAYLOAD_LINE not in source:
        raise RuntimeError(f"{TEMPLATE.name} has no {PAYLOAD_LINE.strip()!r} line")
    line = f"SCENE: dict = json.loads({json.dumps(json.dumps(payload))})\n"
    path.write_text(source.replace(PAYLOAD_LINE, line, 1))
