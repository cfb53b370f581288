"""Bodies of the ``patch_radiosity`` and ``inverse_radiosity`` stages, and the readers of the
``light`` and ``materials`` artifacts they write (for the forward stages).

Artifacts written (Grosch, Müller, Kresse 2003, sections 2.2-2.3):

================================  ===========================================================
``patch_radiosity/``              :func:`stages.patch_radiosity.save_patch_radiosity`
``light/light.json``              the spec's ``light.json`` (position, fit, samples, frame) plus
                                  ``extent``, per-sample ``stderr`` and ``patch``, ``summary``
``light/light.ies``               the goniometric, LM-63-2019 type C, luminance Y in the frame
``light/goniometric.npz``         the RGB table (``gamma_deg``, ``phi_deg``, ``rgb``,
                                  ``nearest_sample_deg``, ``coverage_deg``), ``frame``,
                                  ``position``, ``extent``: reload with :func:`load_light`
``materials/materials.json``      ``{polygon: [r, g, b]}`` for every polygon (assumed values for
                                  the unseen) plus ``uncertain: {polygon: reason}``
``materials/materials_errors.json``  per polygon: status, standard error, direct share
================================  ===========================================================

The ``form_factors`` artifact is read as ``F.npy`` (P, P) and, if present, ``row_stderr.npy``
(P,), or as ``form_factors.npz`` with the same keys.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.stage import StageContext, StageFailure

logger = logging.getLogger(__name__)

HDR_SUFFIXES = (".exr", ".hdr", ".tif", ".tiff", ".pfm")


def _read_json(path: Path, what: str):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise StageFailure(f"{what}: cannot read {Path(path).name}: {exc}") from None


def _hdr_file(tree: Path, view: str) -> Path:
    for suffix in HDR_SUFFIXES:
        path = tree / f"{view}{suffix}"
        if path.is_file():
            return path
    names = sorted(p.name for p in tree.iterdir())
    raise StageFailure(f"hdr: no HDR photograph of view {view!r} (the artifact holds {names})")


def run_patch_radiosity(ctx: StageContext) -> None:
    """Mean HDR radiance of every patch over every view that sees it (primary rays)."""
    from stages.cameras import CameraModelError, load_cameras
    from stages.imageio import ImageReadError, read_image
    from stages.patch_radiosity import (
        PatchRadiosityError,
        ViewImage,
        measure_patch_radiosity,
        save_patch_radiosity,
    )
    from stages.patches import load_patches

    prm = ctx.params
    patches = load_patches(ctx.input("patches"))
    try:
        cameras = load_cameras(ctx.input("cameras"))
    except CameraModelError as exc:
        raise StageFailure(f"cameras: {exc}") from None
    view_names = [
        v["name"] for v in _read_json(ctx.input("views") / "views.json", "scene.views")["views"]
    ]
    views = []
    for i, name in enumerate(view_names):
        if name not in cameras:
            raise StageFailure(f"views[{i}]: view {name!r} is not in the camera model")
        try:
            radiance = read_image(_hdr_file(ctx.input("hdr"), name), rgb=True)
        except ImageReadError as exc:
            raise StageFailure(f"hdr: {exc}") from None
        views.append(ViewImage(name, cameras[name], radiance))
        ctx.progress((i + 0.5) / (len(view_names) + 1), f"read {name}")
    try:
        result = measure_patch_radiosity(
            patches,
            views,
            min_pixels=prm.min_pixels,
            edge_margin_px=prm.edge_margin_px,
            min_view_cos=prm.min_view_cos,
            max_points=prm.max_points,
        )
    except PatchRadiosityError as exc:
        raise StageFailure(f"patch_radiosity: {exc}") from None
    save_patch_radiosity(result, ctx.output("patch_radiosity"))
    fig = dict(result.figures)
    for key in ("seen_polygons", "unseen_polygons"):
        fig[key] = list(fig[key])
    ctx.figures.update(fig)


# --- inverse radiosity -----------------------------------------------------------------------


def load_form_factors(tree: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """F (P, P) float32 and its row standard errors (P,) or None, from a form_factors tree."""
    npz = tree / "form_factors.npz"
    try:
        if npz.is_file():
            with np.load(npz, allow_pickle=False) as data:
                return data["F"], (data["row_stderr"] if "row_stderr" in data else None)
        F = np.load(tree / "F.npy", mmap_mode="r", allow_pickle=False)
        err = tree / "row_stderr.npy"
        return F, (np.load(err, allow_pickle=False) if err.is_file() else None)
    except (OSError, ValueError, KeyError) as exc:
        names = sorted(p.name for p in tree.iterdir())
        raise StageFailure(
            f"form_factors: expected F.npy (+ row_stderr.npy) or form_factors.npz with F; "
            f"the artifact holds {names} ({exc})"
        ) from None


def _known_polygon(known: dict, mesh, cameras_tree: Path | None) -> int:
    """Index of the polygon of known reflectance: named, or the one most pixels inside the
    given image polygon see."""
    if known.get("polygon") is not None:
        try:
            return mesh.polygon_index(known["polygon"])
        except KeyError as exc:
            raise StageFailure(f"known_reflectance.polygon: {exc.args[0]}") from None
    from stages.cameras import load_cameras
    from stages.raycast import RayCaster

    if cameras_tree is None:
        raise StageFailure("known_reflectance.pixels needs the cameras artifact")
    cam = load_cameras(cameras_tree).get(known["view"])
    if cam is None:
        raise StageFailure(f"known_reflectance.view: no view {known['view']!r} in the cameras")
    poly = np.asarray(known["pixels"], dtype=np.float64)
    centers = cam.pixel_centers()
    # Even-odd test of every pixel centre against the image polygon
    inside = np.zeros(len(centers), bool)
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        crosses = (a[1] > centers[:, 1]) != (b[1] > centers[:, 1])
        t = (centers[:, 1] - a[1]) / np.where(b[1] != a[1], b[1] - a[1], 1.0)
        inside ^= crosses & (centers[:, 0] < a[0] + t * (b[0] - a[0]))
    if not inside.any():
        raise StageFailure("known_reflectance.pixels: the image polygon contains no pixel centre")
    hits = RayCaster(mesh.vertices, mesh.faces).intersect(*cam.pixel_rays(centers[inside]))
    faces = hits.prim_id[hits.hit]
    if faces.size == 0:
        raise StageFailure("known_reflectance.pixels: no pixel inside sees the geometry")
    votes = np.bincount(mesh.face_polygon[faces], minlength=len(mesh.polygon_names))
    k = int(np.argmax(votes))
    if votes[k] < 0.8 * faces.size:
        logger.warning(
            "known_reflectance.pixels: only %.0f%% of the pixels see polygon %r",
            100 * votes[k] / faces.size,
            mesh.polygon_names[k],
        )
    return k


def run_inverse_radiosity(ctx: StageContext) -> None:
    """The goniometric and every polygon's reflectance from one known reflectance."""
    from stages.inverse_radiosity import (
        InverseOptions,
        InverseRadiosityError,
        light_geometry,
        reconstruct,
    )
    from stages.patch_radiosity import load_patch_radiosity
    from stages.patches import load_patches
    from stages.raycast import RayCaster
    from stages.steps.scene_impl import load_geometry

    prm = ctx.params
    t0 = time.perf_counter()
    patches = load_patches(ctx.input("patches"))
    measured = load_patch_radiosity(ctx.input("patch_radiosity"))
    F, row_err = load_form_factors(ctx.input("form_factors"))
    if measured.B.shape[0] != len(patches) or F.shape != (len(patches), len(patches)):
        raise StageFailure(
            f"patches ({len(patches)}), patch_radiosity ({measured.B.shape[0]}) and "
            f"form_factors {F.shape} disagree: were they made from the same patches?"
        )
    light_pos = _read_json(ctx.input("light_position") / "light_position.json", "light.position")
    known = _read_json(ctx.input("known") / "known_reflectance.json", "known_reflectance")
    mesh = load_geometry(ctx.input("geometry"))
    cameras = ctx.input("cameras") if ctx.has_input("cameras") else None
    k_known = _known_polygon(known, mesh, cameras)
    position = np.asarray(light_pos["position"], dtype=np.float64)
    extent = None if light_pos.get("extent") is None else np.asarray(light_pos["extent"], float)

    # Trace the light's geometric term over every patch's pixel footprints
    rng = np.random.default_rng(prm.seed)
    caster = RayCaster(patches.vertices, patches.triangles)
    geo = light_geometry(
        patches, caster, position, measured.point_offsets, measured.points, rng=rng, extent=extent
    )
    ctx.progress(0.3, "light geometry")
    options = InverseOptions(
        min_lit_fraction=prm.min_lit_fraction,
        max_reflectance=prm.max_reflectance,
        joint=prm.joint_refinement,
        outer_iterations=prm.outer_iterations,
        unseen_reflectance=prm.unseen_reflectance,
    )
    try:
        rec = reconstruct(
            patches,
            measured.B,
            math.pi * measured.L_stderr,
            measured.seen,
            np.asarray(F),
            geo,
            k_known,
            np.asarray(known["rgb"], dtype=np.float64),
            options,
            F_row_stderr=row_err,
        )
    except InverseRadiosityError as exc:
        raise StageFailure(f"inverse_radiosity: {exc}") from None
    ctx.progress(0.9, "write light and materials")
    write_light(
        ctx.output("light"),
        rec,
        patches,
        position,
        extent,
        light_pos.get("fit"),
        position_uncertainty(light_pos),
    )
    write_materials(ctx.output("materials"), rec, patches.polygon_names)
    names = patches.polygon_names
    ctx.figures.update(
        samples=int(len(rec.sample_patch)),
        polygons_direct=[names[k] for k, s in enumerate(rec.status) if s in ("known", "direct")],
        polygons_indirect=[names[k] for k, s in enumerate(rec.status) if s == "indirect"],
        polygons_unseen=[names[k] for k, s in enumerate(rec.status) if s == "unseen"],
        propagation_order=list(rec.order),
        clamped=rec.clamped,
        joint_roughness=rec.roughness,
        outer_iterations=rec.iterations,
        last_reflectance_change=rec.rho_change,
        goniometric_fit_rms_relative=float(rec.goniometric.fit.rms_relative),
        covered_solid_angle_sr=float(rec.goniometric.fit.covered_solid_angle_sr),
        median_sample_relative_stderr=float(
            np.median(rec.sample_stderr / np.maximum(rec.sample_intensity, 1e-30))
        ),
        seconds_inverse=time.perf_counter() - t0,
    )


def position_uncertainty(light_pos: dict) -> dict | None:
    """The final light position's error as ``light.json`` reports it (None if given).

    ``std_m`` and ``covariance_m2`` (world axes, metres) of the answer the light_position
    stage settled on, ``source`` (``fit`` or ``fit+photometric``) and, after the photometric
    refinement, how many of the three directions the shadows determined.
    """
    if light_pos.get("std_m") is None:
        return None
    refinement = light_pos.get("refinement") or {}
    out = {
        "std_m": light_pos["std_m"],
        "covariance_m2": light_pos.get("covariance_m2"),
        "source": light_pos.get("source"),
    }
    if "determined_directions" in refinement:
        out["determined_directions"] = refinement["determined_directions"]
    return out


def write_light(
    out: Path,
    rec,
    patches,
    position,
    extent,
    fit: dict | None,
    uncertainty: dict | None = None,
) -> None:
    """``light.json``, ``light.ies`` and ``goniometric.npz`` of a reconstruction."""
    from stages.photometry_ies import write_ies

    out = Path(out)
    g = rec.goniometric
    names = patches.polygon_names
    samples = [
        {
            "direction": [float(v) for v in d],
            "intensity": [float(v) for v in i],
            "polygon": names[int(patches.polygon[p])],
            "stderr": [float(v) for v in e],
            "patch": int(p),
        }
        for d, i, e, p in zip(
            rec.sample_direction,
            rec.sample_intensity,
            rec.sample_stderr,
            rec.sample_patch,
            strict=True,
        )
    ]
    fit_json = None
    if fit is not None:
        fit_json = {k: fit[k] for k in ("rms_distance_m", "condition_number", "lines", "planes")}
        fit_json.update({k: v for k, v in fit.items() if k not in fit_json})
    doc = {
        "position": [float(v) for v in position],
        "position_uncertainty": uncertainty,
        "extent": None if extent is None else [float(v) for v in extent],
        "fit": fit_json,
        "samples": samples,
        "frame": [[float(v) for v in row] for row in rec.luminaire_from_world],
        "summary": {
            "units": "photo radiance x m^2 per RGB channel",
            "goniometric_fit_rms_relative": float(g.fit.rms_relative),
            "goniometric_max_relative": float(g.fit.max_relative),
            "covered_solid_angle_sr": float(g.fit.covered_solid_angle_sr),
            "coverage_deg": float(g.coverage_deg),
            "flux": [float(v) for v in g.flux().value],
            "clamped": rec.clamped,
            "joint_roughness": float(rec.roughness),
        },
    }
    (out / "light.json").write_text(json.dumps(doc, indent=1))
    write_ies(g, out / "light.ies", keywords={"LUMINAIRE": "reconstructed by inverse radiosity"})
    np.savez(
        out / "goniometric.npz",
        gamma_deg=g.gamma_deg,
        phi_deg=g.phi_deg,
        rgb=g.rgb,
        nearest_sample_deg=g.nearest_sample_deg,
        coverage_deg=np.float64(g.coverage_deg),
        frame=rec.luminaire_from_world,
        position=np.asarray(position, np.float64),
        extent=np.zeros(3) if extent is None else np.asarray(extent, np.float64),
    )


def write_materials(out: Path, rec, polygon_names) -> None:
    """``materials.json`` (every polygon + ``uncertain``) and ``materials_errors.json``."""
    out = Path(out)
    doc = {n: [float(v) for v in rec.rho[k]] for k, n in enumerate(polygon_names)}
    doc["uncertain"] = dict(rec.uncertain)
    (out / "materials.json").write_text(json.dumps(doc, indent=1))
    errors = {
        n: {
            "status": rec.status[k],
            "stderr": [float(v) if np.isfinite(v) else None for v in rec.rho_stderr[k]],
            "propagation": [float(v) for v in rec.propagation_rho[k]],
            "direct_share": float(rec.direct_share[k]),
        }
        for k, n in enumerate(polygon_names)
    }
    (out / "materials_errors.json").write_text(json.dumps(errors, indent=1))


@dataclass(frozen=True)
class LightModel:
    """The recovered light as the forward stages use it.

    position : (3,) world metres; extent : (3,) metres (zeros: a point light)
    goniometric : :class:`stages.goniometric.Goniometric` in the frame ``luminaire_from_world``
    """

    position: np.ndarray
    extent: np.ndarray
    goniometric: object
    luminaire_from_world: np.ndarray

    def intensity_world(self, dir_in_world: np.ndarray) -> np.ndarray:
        """RGB intensity (N, 3) toward world directions (N, 3) from the light."""
        return self.goniometric.intensity_world(dir_in_world, self.luminaire_from_world)


def load_light(tree: Path) -> LightModel:
    """The ``light`` artifact written by :func:`run_inverse_radiosity`."""
    from stages.goniometric import Goniometric

    path = Path(tree) / "goniometric.npz"
    try:
        with np.load(path, allow_pickle=False) as d:
            gonio = Goniometric.from_table(
                d["gamma_deg"],
                d["phi_deg"],
                d["rgb"],
                nearest_sample_deg=d["nearest_sample_deg"],
                coverage_deg=float(d["coverage_deg"]),
            )
            return LightModel(d["position"], d["extent"], gonio, d["frame"])
    except (OSError, KeyError, ValueError) as exc:
        raise StageFailure(f"light: cannot read {path.name}: {exc}") from None


def load_materials(tree: Path, polygon_names) -> np.ndarray:
    """Reflectance (K, 3) per polygon of ``polygon_names`` from a ``materials`` artifact."""
    doc = _read_json(Path(tree) / "materials.json", "materials")
    missing = [n for n in polygon_names if n not in doc]
    if missing:
        raise StageFailure(f"materials: no reflectance for polygons {missing}")
    return np.asarray([doc[n] for n in polygon_names], dtype=np.float64)
