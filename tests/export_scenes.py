"""Scenes for the export tests, built from the example room's truth (truth.json, the bundle's
geometry and COLMAP cameras), not from our reconstruction: what an export must carry is known
exactly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from relight.core.cameras import load_cameras
from relight.core.export.scene import ExportScene, load_export_scene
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


def truth_scene(example_room: Path, asymmetry: float = 0.0, tilt_x_hint=None) -> ExportScene:
    """The example room as truth.json says it is (geometry, reflectances, light, camera)."""
    truth = json.loads((example_room / "truth.json").read_text())
    bundle = example_room / "bundle"
    mesh = load_polygon_mesh(bundle / "geometry" / "scene.obj")
    refl = truth["reflectances"]
    rho = np.asarray([refl[n] for n in mesh.polygon_names], float)
    frame = beam_aligned_luminaire_from_world(np.asarray([truth["light_axis"]]), x_hint=tilt_x_hint)
    light = Light.make(truth["light_position"], None, truth_spot(truth, asymmetry=asymmetry), frame)
    return load_export_scene(mesh, rho, light, load_cameras(bundle / "cameras"))
