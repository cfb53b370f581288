"""Benchmark: error of every reconstruction result against the time it took, per patch size.

On the Mitsuba example room (``../shared/data/scenes/example-room``, truth in ``truth.json``)
with its true light position and its one known reflectance, for each patch size: the time of
patch meshing, patch radiosities from the photo, form factors, the light's geometric term and
the inverse radiosity (Grosch, Müller, Kresse 2003, sections 2.2-2.3), next to

* the worst and mean relative reflectance error of the directly lit polygons (joint refinement,
  and the propagation alone),
* the intensity samples inside the beam: median and 90th percentile of |dI| / |I| (RGB norm)
  and the per-channel median bias,
* with ``--rerender``: the re-render's per-pixel mean relative error against the photo, next to
  Mitsuba's noise floor (the same measure against ``truth_photo_second_seed.exr``).

With ``--light``, instead: the ``light_position`` stage's steps on a scene folder (default
the example room; ``--scene examples/demo-room`` or a rendered preset), each timed, with its
error against ``truth.json`` and its reported std: the 3D fit of the annotations (paper section
2.4), its maximum-likelihood polish in the image, the photometric refinement; then an
annotation-noise Monte Carlo (``--draws``, ``annotation_noise_px`` redrawn around the true
pixels): RMS error and mean squared Mahalanobis error (3 when the covariance is honest) of the
3D and the image fit.

Run ``.venv/bin/python bench/reconstruct.py [--sizes 0.6 0.5 0.35 0.25] [--rerender]`` or
``.venv/bin/python bench/reconstruct.py --light [--scene DIR] [--draws 200]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relight.core.cameras import load_cameras  # noqa: E402
from relight.core.imageio import read_image  # noqa: E402
from relight.core.light import Light  # noqa: E402
from relight.core.mesh_io import load_polygon_mesh  # noqa: E402
from relight.inverse.inversion import reconstruct  # noqa: E402
from relight.inverse.light_geometry import free_fraction, light_geometry  # noqa: E402
from relight.inverse.patch_measurement import ViewImage, measure_patch_radiosity  # noqa: E402
from relight.transport.form_factor_sampling import form_factors  # noqa: E402
from relight.transport.patch_split import make_patches  # noqa: E402
from relight.transport.raycast import RayCaster  # noqa: E402

SCENE = ROOT.parent / "shared" / "data" / "scenes" / "example-room"
MIN_SHARE = 0.02  # polygons counted as directly lit: some direct light in their samples


def spot(truth: dict, dirs: np.ndarray) -> np.ndarray:
    """The true intensity: on-axis RGB x (1 inside beam_deg, linear to 0 at cutoff_deg)."""
    axis = np.asarray(truth["light_axis"], float)
    axis /= np.linalg.norm(axis)
    ang = np.degrees(np.arccos(np.clip(dirs @ axis, -1, 1)))
    f = np.clip((truth["cutoff_deg"] - ang) / (truth["cutoff_deg"] - truth["beam_deg"]), 0, 1)
    return f[:, None] * np.asarray(truth["light_rgb_on_axis"], float), ang


def rerender_error(mesh, patches, F, rec, geo, cam, photo, position, extent) -> float:
    """Per-pixel mean relative error of a forward render with the recovered light/materials."""
    from relight.transport.image_errors import image_errors
    from relight.transport.indirect import patch_solution
    from relight.transport.radiosity_solver import solve_radiosity
    from relight.transport.render_view import render_view

    rho_patch = rec.rho[patches.polygon]
    E = rec.goniometric.intensity_world(geo.direction, rec.luminaire_from_world) * geo.G[:, None]
    B = solve_radiosity(F, np.minimum(rho_patch, 0.999), E).B
    solution = patch_solution(patches, B, F, rho_patch)
    caster = RayCaster(mesh.vertices, mesh.faces)
    render = render_view(
        cam,
        mesh,
        caster,
        rec.rho,
        Light.make(position, extent, rec.goniometric, rec.luminaire_from_world),
        solution,
        rng=np.random.default_rng(0),
        shadow_rays=16,
    )
    return image_errors(render.radiance, photo).pixel


def main(sizes: list[float], rerender: bool) -> None:
    if not SCENE.is_dir():
        print(f"example room not found at {SCENE}")
        return
    truth = json.loads((SCENE / "truth.json").read_text())
    scene = json.loads((SCENE / "bundle/scene.json").read_text())
    mesh = load_polygon_mesh(SCENE / "bundle/geometry/scene.obj")
    cam = load_cameras(SCENE / "bundle/cameras")["view0"]
    photo = read_image(SCENE / "bundle/photos/view0.exr", rgb=True)
    known = scene["known_reflectance"]
    extent = scene["light"].get("extent") or [0.0, 0.0, 0.0]
    ref = {n: np.asarray(v, float) for n, v in truth["reflectances"].items()}
    floor = None
    if rerender:
        from relight.transport.image_errors import image_errors

        second = read_image(SCENE / "truth_photo_second_seed.exr", rgb=True)
        floor = image_errors(second, photo).pixel
    header = (
        f"{'patch m':>7} {'P':>5} {'t_pr':>5} {'t_F':>6} {'t_geo':>5} {'t_inv':>5} "
        f"{'rho max':>7} {'rho mean':>8} {'prop max':>8} {'I med':>6} {'I p90':>6} "
        f"{'I bias R/G/B':>20}" + (f" {'rerender':>8} {'floor':>6}" if rerender else "")
    )
    print(header)
    for size in sizes:
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        patches = make_patches(mesh, size)
        caster = RayCaster(patches.vertices, patches.triangles)
        measured = measure_patch_radiosity(patches, [ViewImage("view0", cam, photo)], caster=caster)
        t_pr = time.perf_counter() - t0
        t0 = time.perf_counter()
        ff = form_factors(
            patches.vertices[patches.triangles], caster, rng=rng, normals=patches.normals
        )
        t_F = time.perf_counter() - t0
        t0 = time.perf_counter()
        geo = light_geometry(
            patches,
            caster,
            truth["light_position"],
            measured.point_offsets,
            measured.points,
            rng=rng,
            extent_m=extent,
        )
        free = free_fraction(patches, caster, rng=rng)
        t_geo = time.perf_counter() - t0
        t0 = time.perf_counter()
        rec = reconstruct(
            patches,
            measured.B,
            math.pi * measured.L_stderr,
            measured.seen,
            ff.F,
            geo,
            patches.polygon_names.index(known["polygon"]),
            np.asarray(known["rgb"], float),
            F_row_stderr=ff.row_stderr,
            free=free,
        )
        t_inv = time.perf_counter() - t0
        lit = [
            k for k, s in enumerate(rec.status) if s == "direct" and rec.direct_share[k] > MIN_SHARE
        ]
        names = patches.polygon_names
        err = [float(np.abs(rec.rho[k] / ref[names[k]] - 1).max()) for k in lit]
        prop = [float(np.abs(rec.propagation_rho[k] / ref[names[k]] - 1).max()) for k in lit]
        It, ang = spot(truth, rec.sample_direction)
        inside = ang <= truth["beam_deg"]
        rel = np.linalg.norm(rec.sample_intensity - It, axis=1) / np.maximum(
            np.linalg.norm(It, axis=1), 1e-30
        )
        bias = np.median(rec.sample_intensity[inside] / It[inside] - 1, axis=0)
        line = (
            f"{size:7.2f} {len(patches):5d} {t_pr:5.1f} {t_F:6.1f} {t_geo:5.1f} {t_inv:5.1f} "
            f"{max(err):7.4f} {np.mean(err):8.4f} {max(prop):8.4f} "
            f"{np.median(rel[inside]):6.4f} {np.percentile(rel[inside], 90):6.4f} "
            f"{'/'.join(f'{b:+.4f}' for b in bias):>20}"
        )
        if rerender:
            try:
                e = rerender_error(
                    mesh, patches, ff.F, rec, geo, cam, photo, truth["light_position"], extent
                )
                line += f" {e:8.4f} {floor:6.4f}"
            except Exception as exc:  # the renderer is another module, still changing
                line += f" rerender failed: {exc}"
        print(line, flush=True)
    print(
        "rho: max / mean relative error (worst channel) of the directly lit polygons "
        f"({', '.join(names[k] for k in lit)}); prop: the propagation alone; I: intensity "
        "samples inside the beam, |dI|/|I|; times in seconds"
    )


def _clean_annotations(light: dict, picked, n_lines: int, truth: np.ndarray) -> dict:
    """The annotations with their noise taken out: each pixel moved to where the true light
    puts it (shadow corners), or onto the true shadow edge's image (shadow edges)."""
    import copy

    from relight.light.image_fit import predicted_pixels

    corners, edges = predicted_pixels(
        [c.image for c in picked[:n_lines]], [c.image for c in picked[n_lines:]], truth
    )
    clean = copy.deepcopy(light)
    for entry, pixel in zip(clean["shadow_lines"], corners, strict=True):
        entry["shadow_pixel"] = pixel.tolist()
    for entry, pixels in zip(clean["shadow_planes"], edges, strict=True):
        entry["shadow_pixels"] = pixels.tolist()
    return clean


def light_main(scene_dir: Path, draws: int) -> None:
    """The light_position stage's steps on one scene, timed, and the annotation Monte Carlo."""
    import copy

    from relight.light.annotation_fit import fit_annotations, fit_best_combination
    from relight.light.refine import refine_light_position
    from relight.light.shadow_annotations import AnnotationScene, constraint_candidates

    noise_px = 0.5
    bundle = scene_dir / "bundle"
    spec = json.loads((bundle / "scene.json").read_text())
    truth = np.asarray(json.loads((scene_dir / "truth.json").read_text())["light_position"])
    scene = AnnotationScene(
        load_polygon_mesh(bundle / spec["geometry"]), load_cameras(bundle / "cameras")
    )
    light = spec["light"]

    def row(name, seconds, position, cov):
        e = np.asarray(position) - truth
        std = np.sqrt(np.diag(cov))
        print(f"{name:<22} {seconds:6.2f} s  error {np.linalg.norm(e) * 100:6.2f} cm  "
              f"xyz {np.round(e * 100, 2).tolist()} cm  std {np.round(std * 100, 2).tolist()} cm  "
              f"Mahalanobis² {float(e @ np.linalg.solve(cov, e)):.2f}")  # fmt: skip

    t0 = time.perf_counter()
    options = constraint_candidates(light, scene, noise_px)
    found = fit_annotations(*options, "huber", noise_px)
    t_fit = time.perf_counter() - t0
    print(f"{scene_dir.name}: {found.fit.lines} shadow lines, {found.fit.planes} planes, "
          f"{found.behind} shadow points behind an occluder")  # fmt: skip
    row("3D fit (paper)", t_fit, found.fit.position, found.fit.covariance)
    if found.image is not None:
        row("  then image fit (ML)", 0.0, found.image.position, found.image.covariance)
    views, windows = [], []
    for view in spec["views"]:
        views.append((scene.cameras[view["name"]], read_image(bundle / view["hdr"], rgb=True)))
        mine = [e for e in light["shadow_lines"] + light["shadow_planes"]
                if e["view"] == view["name"]]  # fmt: skip
        windows.append([np.array(e.get("shadow_pixels", [e.get("shadow_pixel")])) for e in mine])
    t0 = time.perf_counter()
    refined = refine_light_position(
        found.position, found.covariance, views, scene.caster, scene.mesh,
        light.get("extent"), windows, np.random.default_rng(0),
    )  # fmt: skip
    row("photometric refinement", time.perf_counter() - t0, refined.position, refined.covariance)
    print(f"  {refined.why}; weak directions {np.round(refined.weak_directions, 3).tolist()}")

    if draws <= 0:
        return
    _, _, _, picked = fit_best_combination(*options, "huber")
    clean = _clean_annotations(light, picked, len(options[0]), truth)
    rng = np.random.default_rng(1)
    out = {"3D fit": [], "image fit": []}
    for _ in range(draws):
        noisy = copy.deepcopy(clean)
        for e in noisy["shadow_lines"]:
            e["shadow_pixel"] = (
                np.asarray(e["shadow_pixel"]) + rng.normal(0, noise_px, 2)
            ).tolist()
        for e in noisy["shadow_planes"]:
            p = np.asarray(e["shadow_pixels"])
            e["shadow_pixels"] = (p + rng.normal(0, noise_px, p.shape)).tolist()
        f = fit_annotations(*constraint_candidates(noisy, scene, noise_px), "huber", noise_px)
        for name, x, cov in (("3D fit", f.fit.position, f.fit.covariance),
                             ("image fit", f.position, f.covariance)):  # fmt: skip
            e = x - truth
            out[name].append((float(np.linalg.norm(e)), float(e @ np.linalg.solve(cov, e))))
    for name, v in out.items():
        v = np.asarray(v)
        rms, median = np.sqrt(np.mean(v[:, 0] ** 2)) * 100, np.median(v[:, 0]) * 100
        print(f"Monte Carlo {draws} x {noise_px} px, {name:<9}: RMS error {rms:5.1f} cm, "
              f"median {median:5.1f} cm, mean Mahalanobis² {v[:, 1].mean():.2f}")  # fmt: skip


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=float, nargs="+", default=[0.6, 0.5, 0.35, 0.25])
    parser.add_argument("--rerender", action="store_true", help="also re-render the view")
    parser.add_argument("--light", action="store_true", help="the light_position stage instead")
    parser.add_argument("--scene", type=Path, default=SCENE, help="scene folder for --light")
    parser.add_argument("--draws", type=int, default=200, help="annotation Monte Carlo draws")
    args = parser.parse_args()
    if args.light:
        light_main(args.scene, args.draws)
    else:
        main(args.sizes, args.rerender)
