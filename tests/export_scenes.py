"""Scenes for the export tests, built from the example room's truth (truth.json, the bundle's
geometry and COLMAP cameras), not from our reconstruction: what an export must carry is known
exactly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from relight.core.cameras import load_cameras
from relight.core.export.scene import ExportScene, InsertedObject, load_export_scene
from relight.core.goniometric import Goniometric
from relight.core.goniometric_fit import beam_aligned_luminaire_from_world
from relight.core.light import Light
from relight.core.mesh_io import load_polygon_mesh


def truth_spot(truth: dict, step_deg: float = 1.0, asymmetry: float = 0.0) -> Goniometric:
    """The room's Mitsuba spot (1 inside the beam, linear to 0 at the cutoff) x the on-axis
    RGB; ``asymmetry`` > 0 brightens the C0 side by (1 + a sin(gamma) cos(phi))."""
    g = np.arange(0.0, 180.0 + step_deg / 2, step_deg)
    p = np.arange(0.0, 360.0, step_deg * 2)
    gg, pp = np.meshgrid(g, p, indexing="ij")
    beam, cut = truth["beam_deg"], truth["cutoff_deg"]
    f = np.clip((cut - gg) / (cut - beam), 0.0, 1.0)
    f = f * (1.0 + asymmetry * np.sin(np.radians(gg)) * np.cos(np.radians(pp)))
    return Goniometric.from_table(g, p, f[:, :, None] * np.asarray(truth["light_rgb_on_axis"]))


def truth_objects(example_room: Path) -> list[InsertedObject]:
    """The bundle's render request's objects (mesh, transform, albedo) in world metres."""
    bundle = example_room / "bundle"
    manifest = json.loads((bundle / "scene.json").read_text())
    out = []
    for obj in manifest["render"]["objects"]:
        mesh = load_polygon_mesh(bundle / obj["mesh"])
        m = np.asarray(obj["transform"], float)
        v = mesh.vertices @ m[:3, :3].T + m[:3, 3]
        out.append(InsertedObject(obj["name"], v, mesh.faces, tuple(obj["albedo"])))
    return out


def truth_scene(
    example_room: Path, asymmetry: float = 0.0, tilt_x_hint=None, with_objects: bool = False
) -> ExportScene:
    """The example room as truth.json says it is (geometry, reflectances, light, camera), and
    the render's inserted objects if asked."""
    truth = json.loads((example_room / "truth.json").read_text())
    bundle = example_room / "bundle"
    mesh = load_polygon_mesh(bundle / "geometry" / "scene.obj")
    refl = truth["reflectances"]
    rho = np.asarray([refl[n] for n in mesh.polygon_names], float)
    frame = beam_aligned_luminaire_from_world(np.asarray([truth["light_axis"]]), x_hint=tilt_x_hint)
    light = Light.make(truth["light_position"], None, truth_spot(truth, asymmetry=asymmetry), frame)
    objects = truth_objects(example_room) if with_objects else []
    return load_export_scene(mesh, rho, light, load_cameras(bundle / "cameras"), objects)


def mitsuba_spot_scene(root: Path, step_deg: float = 0.5) -> ExportScene:
    """A scene rendered by :mod:`examples.mitsuba_scene` (e.g. the ``asym-room`` preset: a
    tilted, textured, coloured spot) as its truth.json gives it: the spot's exact profile
    (:class:`examples.spot_profile.SpotGeometry`) tabulated in a luminaire frame whose nadir
    is the spot's axis (rows x, -y, -z of the spot frame)."""
    from examples.spot_profile import SpotGeometry

    truth = json.loads((root / "truth.json").read_text())
    spot = SpotGeometry.from_truth(truth)
    rows = spot.frame_rows * np.array([[1.0], [-1.0], [-1.0]])
    g = np.arange(0.0, 180.0 + step_deg / 2, step_deg)
    p = np.arange(0.0, 360.0, step_deg)
    gg, pp = np.meshgrid(np.radians(g), np.radians(p), indexing="ij")
    d_lum = np.stack([np.sin(gg) * np.cos(pp), np.sin(gg) * np.sin(pp), -np.cos(gg)], axis=-1)
    rgb = spot.intensity_rgb(d_lum.reshape(-1, 3) @ rows).reshape(g.size, p.size, 3)
    gonio = Goniometric.from_table(g, p, rgb)
    bundle = root / "bundle"
    mesh = load_polygon_mesh(bundle / "geometry" / "scene.obj")
    refl = truth["reflectances"]
    rho = np.asarray([refl[n] for n in mesh.polygon_names], float)
    light = Light.make(truth["light_position"], None, gonio, rows)
    return load_export_scene(mesh, rho, light, load_cameras(bundle / "cameras"))
