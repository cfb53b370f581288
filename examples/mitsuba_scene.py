"""Generate a scene bundle with known answers, rendered by Mitsuba 3 (CLI and library).

    python -m examples.mitsuba_scene --out DIR --preset NAME [--spp N] [--variant V]

writes, from a :class:`~examples.scene_description.SceneDescription` (see
:mod:`examples.presets`), a scene in the layout of the shared ``example-room``:

==================================  =========================================================
file                                content
==================================  =========================================================
``bundle/scene.json``               manifest, ``shared/spec/scene-bundle.md`` (validated
                                    against :class:`relight.pipeline.manifest.Manifest`)
``bundle/photos/view0.exr``         Mitsuba's HDR render, linear RGB, half float, zip
``bundle/photos/view0_bracket*.png``  LDR brackets (made-up response + noise), with times
``bundle/cameras/*.txt``            COLMAP text model: PINHOLE, cam_from_world, no points
``bundle/geometry/scene.obj``       one ``g`` group per polygon
``bundle/objects/sphere.obj``       the icosphere the ``render`` section inserts
``truth.json``                      what the pipeline should recover (keys of the shared
                                    example's truth.json, plus the exact light profile,
                                    camera checks, the direct-light check, clean annotations)
``truth_with_object.exr``           optional: Mitsuba's render with the sphere in the room
``truth_photo_second_seed.exr``     optional: the photo again with another seed (noise floor)
==================================  =========================================================

The light's luminous intensity in the bundle's convention L = ρ/π (I cos θ / r² + E_indirect)
is exactly Mitsuba's ``intensity`` x texture x falloff (:mod:`examples.spot_profile`, checked
here on every scene by :func:`examples.mitsuba_render.direct_light_check`); use
:func:`true_intensity` to evaluate it from ``truth.json``. Everything is deterministic for a
given Mitsuba variant (render seeds, bracket and annotation noise seeds are in the
description). Part of relight's test data for Grosch, Müller, Kresse 2003.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from examples import bundle_files, mitsuba_render
from examples.geometry import pinhole_model, qvec_from_rotation, shadow_annotations
from examples.presets import PRESETS, preset
from examples.scene_description import SceneDescription, SceneDescriptionError
from examples.spot_profile import SpotGeometry, true_intensity
from relight.core.imageio import write_exr, write_png
from relight.pipeline.manifest import Manifest

log = logging.getLogger(__name__)

__all__ = ["generate_scene", "true_intensity", "camera_response", "main"]

camera_response = bundle_files.camera_response

DIRECT_LIGHT_TOLERANCE = 0.01
"""The direct-light check must agree to 1% (it does to ~1e-5) or generation fails."""

CAMERA_TOLERANCE_PX = 0.05
"""Mitsuba's camera must match the COLMAP model to this (it does to ~1e-3 px)."""


class SceneCheckError(RuntimeError):
    """A generated scene failed one of its self-checks (camera, profile, annotations)."""


def _profile_text(spot: SpotGeometry) -> str:
    text = "mitsuba-spot: 1 inside beam, linear in angle to 0 at cutoff"
    if spot.texture is not None:
        text += (
            "; times the projected texture, bilinear, clamped, at u = 0.5 + 0.5 x/(z "
            "tan cutoff), v = 0.5 + 0.5 y/(z tan cutoff) in light_frame_rows"
        )
    return text


def _truth(
    desc: SceneDescription, checks: dict, notes: dict, bracket_times: list[float], files: dict
) -> dict:
    spot = SpotGeometry.from_light(desc.light)
    model = pinhole_model(desc.camera)
    sphere = desc.sphere
    texture = None
    if spot.texture is not None:
        texture = {
            "rgb": np.asarray(spot.texture, float).tolist(),
            "filter": "bilinear",
            "wrap": "clamp",
            "layout": "rows x cols x rgb; row 0 = v near 0 (local -y)",
        }
    import mitsuba as mi

    return {
        # The keys of the shared example-room's truth.json
        "light_position": list(desc.light.position),
        "light_axis": spot.frame_rows[2].tolist(),
        "light_rgb_on_axis": spot.on_axis_rgb().tolist(),
        "cutoff_deg": desc.light.cutoff_deg,
        "beam_deg": desc.light.beam_deg,
        "profile": _profile_text(spot),
        "reflectances": {q.name: list(q.rgb) for q in desc.quads()},
        "camera_check_px": checks["camera"]["camera_check_px"],
        "spp": desc.render.spp,
        "size": [desc.camera.width, desc.camera.height],
        "sphere": None
        if sphere is None
        else {"center": list(sphere.center), "radius": sphere.radius, "rgb": list(sphere.rgb)},
        # The exact light, for true_intensity()
        "light_intensity_param": list(desc.light.rgb),
        "light_frame_rows": spot.frame_rows.tolist(),
        "light_texture": texture,
        "light_extent": list(desc.light.extent),
        "intensity_convention": "L = rho/pi * (I(w) cos(theta) / r^2 + E_indirect), "
        "I(w) = light_intensity_param * texture(u, v) * falloff(w)",
        # How it was made and checked
        "scene": desc.name,
        "mitsuba": {
            "version": mi.__version__,
            "variant": mitsuba_render.variant_name(),
            "integrator": "path",
            "max_depth": desc.render.max_depth,
            "seed": desc.render.seed,
            "second_seed": desc.render.second_seed,
            "spp_per_pass": desc.render.spp_per_pass,
        },
        "camera": {
            "fx": model.fx,
            "fy": model.fy,
            "cx": model.cx,
            "cy": model.cy,
            "qvec": qvec_from_rotation(model.R).tolist(),
            "tvec": model.t.tolist(),
            **{k: v for k, v in checks["camera"].items() if k != "camera_check_px"},
        },
        "direct_light_check": checks["direct"],
        "annotations": {
            "noise_px": desc.annotations.noise_px,
            "seed": desc.annotations.seed,
            **notes["clean"],
        },
        "brackets": None
        if desc.brackets is None
        else {
            "times_s": bracket_times,
            "response": "code = round(255 * (2X/(X+1))^(1/2.2)), "
            "X = clip(radiance * t * (1 + rel n1) + abs n2, 0, 1)",
            "relative_noise": desc.brackets.relative_noise,
            "absolute_noise": desc.brackets.absolute_noise,
            "seed": desc.brackets.seed,
        },
        "files": files,
        "description": desc.to_dict(),
    }


def run_checks(desc: SceneDescription, variant: str | None = None) -> dict:
    """Camera and direct-light checks (see :mod:`examples.mitsuba_render`); raises
    :class:`SceneCheckError` beyond :data:`CAMERA_TOLERANCE_PX` / :data:`DIRECT_LIGHT_TOLERANCE`."""
    camera = mitsuba_render.camera_check(desc, variant)
    direct = mitsuba_render.direct_light_check(desc, variant)
    worst_corner = camera["corner_check_px"] or 0.0
    if max(camera["camera_check_px"], worst_corner) > CAMERA_TOLERANCE_PX:
        raise SceneCheckError(
            f"{desc.name}: Mitsuba camera differs from the COLMAP model: {camera}"
        )
    if direct["max_rel_err"] > DIRECT_LIGHT_TOLERANCE:
        raise SceneCheckError(
            f"{desc.name}: direct light differs from L = rho/pi I cos/r^2: {direct}"
        )
    return {"camera": camera, "direct": direct}


def generate_scene(
    desc: SceneDescription,
    out_dir: str | Path,
    *,
    variant: str | None = None,
    brackets: bool = True,
    with_object: bool = True,
    second_seed: bool = True,
    include_light_position: bool = False,
) -> Path:
    """Render ``desc`` and write ``out_dir/bundle/`` and ``out_dir/truth*.{json,exr}``.

    Parameters
    ----------
    desc : the scene
    out_dir : created if missing; existing files of the same names are overwritten
    variant : Mitsuba variant, default :func:`examples.mitsuba_render.select_variant`'s choice
    brackets : write LDR brackets (if ``desc.brackets`` is not None)
    with_object, second_seed : also render ``truth_with_object.exr`` /
        ``truth_photo_second_seed.exr``
    include_light_position : write ``light.position`` into scene.json (default: the light must
        be fitted from the shadow annotations, as in the shared example)

    Returns
    -------
    ``out_dir`` as a Path.

    Raises
    ------
    SceneCheckError
        The camera or direct-light check failed, or too few shadow annotations were visible.
    """
    started = time.perf_counter()
    out = Path(out_dir)
    bundle = out / "bundle"
    mitsuba_render.select_variant(variant)
    model = pinhole_model(desc.camera)

    # Check the camera and the light profile against Mitsuba before writing anything
    checks = run_checks(desc, variant)

    # Annotate shadow lines and planes from the true light position
    notes = shadow_annotations(desc, np.random.default_rng(desc.annotations.seed))
    n_lines, n_planes = len(notes["shadow_lines"]), len(notes["shadow_planes"])
    if not include_light_position and not (n_lines >= 2 or (n_lines and n_planes) or n_planes >= 3):
        raise SceneCheckError(
            f"{desc.name}: only {n_lines} shadow lines and {n_planes} planes "
            "are visible: move the light, box or camera"
        )

    # Write geometry, cameras and the object to insert
    bundle_files.write_polygon_obj(bundle / "geometry" / "scene.obj", desc.quads())
    bundle_files.write_colmap_text(bundle / "cameras", model)
    object_obj = None
    if desc.sphere is not None:
        object_obj = bundle / "objects" / "sphere.obj"
        bundle_files.write_sphere_obj(object_obj, desc.sphere.radius, desc.sphere.subdivisions)

    # Render the photo and its brackets
    photo = mitsuba_render.render_photo(desc, seed=desc.render.seed, variant=variant)
    write_exr(bundle / "photos" / "view0.exr", photo, half=True)
    exposures, times = [], []
    if brackets and desc.brackets is not None:
        rng = np.random.default_rng(desc.brackets.seed)
        for i, (image, time_s) in enumerate(bundle_files.make_brackets(photo, desc.brackets, rng)):
            name = f"photos/view0_bracket{i}.png"
            write_png(bundle / name, image, exposure_time_s=time_s)
            exposures.append({"file": name, "exposure_time": time_s})
            times.append(time_s)

    # The manifest, validated against the project's own models
    manifest = bundle_files.manifest_dict(desc, notes, exposures, include_light_position)
    Manifest.model_validate(manifest)
    (bundle / "scene.json").write_text(json.dumps(manifest, indent=2) + "\n")

    # Truth renders
    files = {"with_object": None, "second_seed": None}
    if with_object and object_obj is not None:
        image = mitsuba_render.render_photo(
            desc, seed=desc.render.seed, object_obj=object_obj, variant=variant
        )
        write_exr(out / "truth_with_object.exr", image, half=True)
        files["with_object"] = "truth_with_object.exr"
    if second_seed:
        image = mitsuba_render.render_photo(desc, seed=desc.render.second_seed, variant=variant)
        write_exr(out / "truth_photo_second_seed.exr", image, half=True)
        files["second_seed"] = "truth_photo_second_seed.exr"
    truth = _truth(desc, checks, notes, times, files)
    (out / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    for path in [*bundle.rglob("*"), *out.glob("truth*")]:
        if path.is_file():
            path.chmod(0o644)  # the image writers create files 0600 (temp file + rename)
    log.info(
        "%s written to %s in %.1f s (%d lines, %d planes; camera %.2g px; direct light %.2g rel)",
        desc.name,
        out,
        time.perf_counter() - started,
        n_lines,
        n_planes,
        checks["camera"]["camera_check_px"],
        checks["direct"]["max_rel_err"],
    )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m examples.mitsuba_scene", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--preset", required=True, choices=sorted(PRESETS))
    parser.add_argument("--spp", type=int, help="samples per pixel (default: the preset's)")
    parser.add_argument("--variant", help="Mitsuba variant (default: llvm_ad_rgb, else scalar_rgb)")
    parser.add_argument("--no-brackets", action="store_true", help="no LDR brackets")
    parser.add_argument("--no-object", action="store_true", help="no truth_with_object.exr")
    parser.add_argument(
        "--no-second-seed", action="store_true", help="no truth_photo_second_seed.exr"
    )
    parser.add_argument(
        "--light-position", action="store_true", help="write light.position into scene.json"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    desc = preset(args.preset)
    if args.spp is not None:
        desc = desc.replace(spp=args.spp)
    try:
        generate_scene(
            desc,
            args.out,
            variant=args.variant,
            brackets=not args.no_brackets,
            with_object=not args.no_object,
            second_seed=not args.no_second_seed,
            include_light_position=args.light_position,
        )
    except (SceneCheckError, SceneDescriptionError) as exc:
        log.error("%s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
