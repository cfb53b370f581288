"""Benchmark of the view render: time at the example's size and at 1920x1080, next to its error.

The example room (``/work/shared/data/scenes/example-room``, a Mitsuba 3 render) is solved once
with the true light and reflectances (patches, form factors, direct light, radiosity: the
shared modules), then its view is rendered with several settings of the indirect method,
gather rays, shadow rays and supersampling (:func:`relight.transport.render_view.render_view`).
Each render at 320x240 is printed with its wall and CPU seconds and its error against Mitsuba's
photo (:func:`relight.transport.image_errors.image_errors`: per-pixel relative error as a
multiple of Mitsuba's own noise floor, 8x8 block means, blocks of the directly lit floor); at
1920x1080 (the camera's intrinsics scaled per axis, the same field of view) only the times, as
there is no reference. Mitsuba's spot is a point light: rows with the bundle's light box (2 cm)
differ from it only in penumbrae; the row "point" uses a point light.

    .venv/bin/python bench/forward_view.py [--patch-size-m 0.5] [--seed 0] [--no-hd]

Timings are wall seconds on this machine (2 cores, shared with other work: CPU seconds say
how much work a render is).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from relight.core.cameras import load_cameras  # noqa: E402
from relight.core.imageio import read_image  # noqa: E402
from relight.core.light import Light  # noqa: E402
from relight.core.mesh_io import load_polygon_mesh  # noqa: E402
from relight.transport.form_factor_sampling import form_factors  # noqa: E402
from relight.transport.forward_solution import reflectance_per_patch, solve_forward  # noqa: E402
from relight.transport.image_errors import image_errors  # noqa: E402
from relight.transport.patch_split import make_patches  # noqa: E402
from relight.transport.raycast import RayCaster  # noqa: E402
from relight.transport.render_view import render_view  # noqa: E402

ROOM = REPO.parent / "shared" / "data" / "scenes" / "example-room"
HD = (1920, 1080)

# (label, render_view keywords); "extent": False renders a point light
SETTINGS = [
    ("paper: vertex interpolation", {"indirect": "vertex"}),
    ("patch constant", {"indirect": "constant"}),
    ("gather 4x4", {"gather_strata": 4}),
    ("gather 6x6 (default)", {}),
    ("gather 8x8", {"gather_strata": 8}),
    ("gather 6x6, no pooling", {"gather_radius": 0}),
    ("gather 6x6, point light", {"extent": False, "shadow_rays": 1}),
    ("gather 6x6, 4 shadow rays", {"shadow_rays": 4}),
    ("gather 6x6, 64 shadow rays", {"shadow_rays": 64}),
    ("gather 6x6, supersample 2", {"supersample": 2}),
]
HD_SETTINGS = ["paper: vertex interpolation", "gather 4x4", "gather 6x6 (default)"]


def spot_intensity(truth: dict):
    """The truth light I(dir_in_world): Mitsuba's spot (1 inside beam, linear to cutoff)."""
    axis = np.asarray(truth["light_axis"], float)
    axis /= np.linalg.norm(axis)
    rgb = np.asarray(truth["light_rgb_on_axis"], float)
    beam, cutoff = np.radians(truth["beam_deg"]), np.radians(truth["cutoff_deg"])

    def intensity(d: np.ndarray) -> np.ndarray:
        theta = np.arccos(np.clip(d @ axis, -1.0, 1.0))
        return np.clip((cutoff - theta) / (cutoff - beam), 0.0, 1.0)[:, None] * rgb

    return intensity


class TruthSpot:
    """The truth's spot as a light's intensity table (world directions; no frame)."""

    def __init__(self, truth: dict) -> None:
        self.intensity = spot_intensity(truth)

    def intensity_world(self, dir_in_world: np.ndarray, luminaire_from_world) -> np.ndarray:
        return self.intensity(dir_in_world)


def scaled_camera(cam, width: int, height: int):
    """The same view at another resolution: intrinsics scaled per axis (PINHOLE only)."""
    if cam.model != "PINHOLE":
        raise SystemExit(f"scaling needs a PINHOLE camera, got {cam.model}")
    sx, sy = width / cam.width, height / cam.height
    fx, fy, cx, cy = cam.params
    return replace(
        cam, width=width, height=height, params=np.array([fx * sx, fy * sy, cx * sx, cy * sy])
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--patch-size-m", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-hd", action="store_true", help="skip the 1920x1080 renders")
    args = ap.parse_args()
    if not ROOM.is_dir():
        raise SystemExit(f"the example room is not at {ROOM}")

    # Solve the room's radiosity once, with the true light and reflectances
    bundle = ROOM / "bundle"
    manifest = json.loads((bundle / "scene.json").read_text())
    truth = json.loads((ROOM / "truth.json").read_text())
    view = manifest["views"][0]
    cam = load_cameras(bundle / manifest["cameras"])[view["name"]]
    mesh = load_polygon_mesh(bundle / manifest["geometry"])
    caster = RayCaster(mesh.vertices, mesh.faces)
    rho = np.array([truth["reflectances"][n] for n in mesh.polygon_names], float)
    x_L = np.asarray(truth["light_position"], float)
    point_light = Light.make(x_L, None, TruthSpot(truth))
    box_light = Light.make(x_L, manifest["light"]["extent"], point_light.goniometric)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    patches = make_patches(mesh, args.patch_size_m)
    pc = RayCaster(patches.vertices, patches.triangles)
    ff = form_factors(patches.vertices[patches.triangles], pc, rng=rng, normals=patches.normals)
    rho_p = reflectance_per_patch(patches, mesh.polygon_names, rho)
    fs = solve_forward(patches, ff.F, rho_p, point_light, caster, rng=rng)
    print(
        f"radiosity: {len(patches)} patches of {args.patch_size_m} m, "
        f"{time.perf_counter() - t0:.1f} s (form factors {ff.seconds:.1f} s, max row stderr "
        f"{ff.row_stderr.max():.1e}; solve error bound {fs.report.relative_error_bound.max():.1e})"
    )

    photo = read_image(bundle / view["hdr"], rgb=True)
    floor = image_errors(read_image(ROOM / "truth_photo_second_seed.exr", rgb=True), photo)
    floor_id = mesh.polygon_names.index("floor")
    print(f"Mitsuba's noise floor: per-pixel {floor.pixel:.4f}, 8x8 blocks {floor.block:.4f}")

    def render(label: str, camera, kw: dict):
        kw = dict(kw)
        light = point_light if kw.pop("extent", True) is False else box_light
        t_wall, t_cpu = time.perf_counter(), time.process_time()
        r = render_view(
            camera,
            mesh,
            caster,
            rho,
            light,
            fs.solution,
            rng=np.random.default_rng(args.seed),
            **{"shadow_rays": 16, **kw},
        )
        return r, time.perf_counter() - t_wall, time.process_time() - t_cpu

    print(f"\n{cam.width}x{cam.height} (errors against Mitsuba)")
    print(
        f"{'setting':30s} {'wall s':>7s} {'cpu s':>7s} {'rays M':>7s}  {'pixel':>6s} "
        f"{'x floor':>7s} {'blocks':>7s} {'max':>7s} {'lit floor':>9s} {'stderr':>7s}"
    )
    for label, kw in SETTINGS:
        r, wall, cpu = render(label, cam, kw)
        lit = (
            (r.per_pixel(r.polygon) == floor_id).all(axis=2)
            & (r.per_pixel(r.visibility) > 0.999).all(axis=2)
            & (r.per_pixel(r.E_direct[..., 1]) > 0).all(axis=2)
        )
        e = image_errors(r.radiance, photo, valid=r.covered, mask=lit)
        rays = sum(r.rays.values()) / 1e6
        se = float(np.median(r.radiance_stderr / np.maximum(r.radiance, e.floor)))
        print(
            f"{label:30s} {wall:7.2f} {cpu:7.2f} {rays:7.2f}  {e.pixel:6.4f} "
            f"{e.pixel / floor.pixel:7.2f} {e.block:7.4f} {e.block_max:7.4f} "
            f"{e.masked_block:9.4f} {se:7.4f}",
            flush=True,
        )

    if not args.no_hd:
        hd = scaled_camera(cam, *HD)
        print(f"\n{HD[0]}x{HD[1]} (times only)")
        print(f"{'setting':30s} {'wall s':>7s} {'cpu s':>7s} {'rays M':>7s}  phases (s)")
        for label, kw in SETTINGS:
            if label not in HD_SETTINGS:
                continue
            r, wall, cpu = render(label, hd, kw)
            phases = ", ".join(f"{k} {v:.1f}" for k, v in r.seconds.items() if k != "total")
            print(
                f"{label:30s} {wall:7.2f} {cpu:7.2f} {sum(r.rays.values()) / 1e6:7.1f}  {phases}",
                flush=True,
            )


if __name__ == "__main__":
    main()
