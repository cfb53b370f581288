"""The files of a synthetic scene bundle other than images: COLMAP text model, OBJ geometry
with one group per polygon, the sphere to insert, LDR brackets, and the ``scene.json`` dict.

Everything follows ``shared/spec/scene-bundle.md`` (format ``relight-bundle/1``), the input of
relight (Grosch, Müller, Kresse 2003): COLMAP's text model exactly as COLMAP writes it (qvec w,
x, y, z and tvec of cam_from_world, the image named after the view), polygons as OBJ ``g``
groups of two triangles each, counter-clockwise seen from the front.

The LDR brackets go through :func:`camera_response`, a made-up but camera-like response:
``g(X) = (2 X / (X + 1))^(1/2.2)`` for exposure X = radiance x time in [0, 1], 1 above (white
clip), applied after noise ``X (1 + σ_rel n1) + σ_abs n2`` (n ~ N(0, 1)), then rounded to
8 bits. It is monotone, so a Debevec-Malik calibration can recover it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from examples.geometry import PinholeModel, icosphere, qvec_from_rotation
from examples.scene_description import BracketSettings, Quad, SceneDescription

LUMA_709 = np.array([0.2126, 0.7152, 0.0722])


def write_colmap_text(folder: Path, model: PinholeModel, image_name: str = "view0") -> None:
    """``cameras.txt`` (one PINHOLE camera), ``images.txt`` (one image, no 2D points) and an
    empty ``points3D.txt``, with COLMAP's own header comments."""
    folder.mkdir(parents=True, exist_ok=True)
    q = [float(v) for v in qvec_from_rotation(model.R)]
    t = [float(v) for v in model.t]
    fx, fy, cx, cy = (float(v) for v in (model.fx, model.fy, model.cx, model.cy))
    (folder / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        "# Number of cameras: 1\n"
        f"1 PINHOLE {model.width} {model.height} {fx!r} {fy!r} {cx!r} {cy!r}\n"
    )
    (folder / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        "# Number of images: 1, mean observations per image: 0\n"
        f"1 {q[0]!r} {q[1]!r} {q[2]!r} {q[3]!r} {t[0]!r} {t[1]!r} {t[2]!r} 1 {image_name}\n"
        "\n"
    )
    (folder / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n"
    )


def write_polygon_obj(path: Path, quads: list[Quad]) -> None:
    """One ``g NAME`` group per polygon: its 4 corners and 2 triangles (1 2 3, 1 3 4)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# relight synthetic scene: one group per polygon (examples/mitsuba_scene.py)"]
    for k, quad in enumerate(quads):
        base = 4 * k
        lines.append(f"g {quad.name}")
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in quad.corners]
        lines += [f"f {base + 1} {base + 2} {base + 3}", f"f {base + 1} {base + 3} {base + 4}"]
    path.write_text("\n".join(lines) + "\n")


def write_sphere_obj(path: Path, radius: float, subdivisions: int) -> tuple[int, int]:
    """An icosphere of ``radius`` m centred at the object origin, group ``sphere``; returns
    (vertices, faces). Its transform in ``scene.json`` places it."""
    vertices, faces = icosphere(radius, subdivisions)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["g sphere"]
    lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return len(vertices), len(faces)


def camera_response(exposure: np.ndarray) -> np.ndarray:
    """The made-up camera response g: exposure X >= 0 -> code value in [0, 1] (see module)."""
    x = np.clip(np.asarray(exposure, dtype=np.float64), 0.0, 1.0)
    return np.power(2.0 * x / (x + 1.0), 1.0 / 2.2)


def bracket_times(hdr: np.ndarray, settings: BracketSettings) -> list[float]:
    """Exposure times (s): powers of two, a factor ``step`` apart, the middle one putting the
    photo's median luminance near ``middle_grey``."""
    median = float(np.median(hdr.reshape(-1, 3) @ LUMA_709))
    if not median > 0:
        raise ValueError("the photo is black: no exposure time puts it at middle grey")
    middle = 2.0 ** round(math.log2(settings.middle_grey / median))
    centre = (settings.count - 1) / 2.0
    return [middle * settings.step ** (k - centre) for k in range(settings.count)]


def make_brackets(
    hdr: np.ndarray, settings: BracketSettings, rng: np.random.Generator
) -> list[tuple[np.ndarray, float]]:
    """LDR brackets of ``hdr`` (float (H, W, 3), linear): [(uint8 (H, W, 3), time_s), ...]."""
    out = []
    for time_s in bracket_times(hdr, settings):
        x = hdr.astype(np.float64) * time_s
        x = x * (1.0 + settings.relative_noise * rng.standard_normal(x.shape))
        x = x + settings.absolute_noise * rng.standard_normal(x.shape)
        code = np.round(255.0 * camera_response(x)).astype(np.uint8)
        out.append((code, time_s))
    return out


def manifest_dict(
    desc: SceneDescription,
    annotations: dict,
    exposures: list[dict],
    include_light_position: bool = False,
) -> dict:
    """The ``scene.json`` dict of a synthetic bundle (see ``shared/spec/scene-bundle.md``)."""
    known = next(q for q in desc.quads() if q.name == desc.known_reflectance)
    view: dict = {"name": "view0", "hdr": "photos/view0.exr"}
    if exposures:
        view["exposures"] = exposures
    light: dict = {}
    if include_light_position:
        light["position"] = list(desc.light.position)
    light["shadow_lines"] = annotations["shadow_lines"]
    light["shadow_planes"] = annotations["shadow_planes"]
    light["extent"] = list(desc.light.extent)
    manifest = {
        "format": "relight-bundle/1",
        "units": "meters",
        "views": [view],
        "cameras": "cameras",
        "geometry": "geometry/scene.obj",
        "known_reflectance": {"polygon": known.name, "rgb": list(known.rgb)},
        "light": light,
    }
    if desc.sphere is not None:
        c = desc.sphere.center
        manifest["render"] = {
            "view": "view0",
            "objects": [
                {
                    "name": "sphere",
                    "mesh": "objects/sphere.obj",
                    "albedo": list(desc.sphere.rgb),
                    "transform": [
                        [1.0, 0.0, 0.0, c[0]],
                        [0.0, 1.0, 0.0, c[1]],
                        [0.0, 0.0, 1.0, c[2]],
                        [0.0, 0.0, 0.0, 1.0],
                    ],
                }
            ],
            "shadow_rays": 16,
            "supersample": 3,
        }
    return manifest
