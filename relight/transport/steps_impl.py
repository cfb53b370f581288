"""Bodies of the ``radiosity`` and ``rerender_check`` stages (declared in
:mod:`relight.transport.steps`), and the forward solution they share with tests and benchmarks.

Grosch, Müller, Kresse 2003, section 2.1: the forward radiosity solution B = rho (E + F B) with
the recovered light and reflectances, then every view re-rendered from it
(:mod:`relight.transport.render_view`) and compared with its photograph pixel by pixel: the check
of the
whole reconstruction.

Artifacts written
-----------------
==================================  ========================================================
``radiosity/B.npy``                 float64 (P, 3) radiosity per patch (pi x radiance)
``radiosity/E_direct.npy``          float64 (P, 3) patch-averaged direct irradiance, and
``radiosity/E_direct_stderr.npy``   its standard error over the patch's points
``radiosity/E_indirect.npy``        float64 (P, 3) ``F @ B``, what each patch receives
``radiosity/reflectance.npy``       float64 (P, 3) albedo per patch
``radiosity/radiosity.json``        solver report: method, residual, error bound, q,
                                    iterations, matvecs, converged, tolerance
``rerender/<view>.exr``             the re-rendered view, linear, photo units (float32)
``rerender/<view>_error.exr``       per-pixel relative error against the photo (0 = not compared)
``rerender/<view>.png``             tone-mapped preview of the re-render
``rerender/errors.json``            per view: pixel / block errors (:func:`image_errors`), seconds
==================================  ========================================================

Read: ``patches`` (:func:`relight.transport.patch_split.load_patches`), ``form_factors``, ``light``
and
``materials`` (the readers of :mod:`relight.inverse.steps_impl`), ``light.position``
(``light_position.json``: ``position``, ``extent``), ``cameras`` (a COLMAP model), ``hdr``
(``<view><ext>``), ``scene.views`` (``views.json``).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relight.pipeline.stage import StageContext, StageFailure

logger = logging.getLogger(__name__)

PATCH_STRATA = 4
"""m: m x m stratified points per patch average its direct irradiance."""

FORMAT = "relight-radiosity/1"
HDR_SUFFIXES = (".exr", ".hdr", ".tif", ".tiff", ".pfm")


def patch_direct_irradiance(
    patches,
    intensity_fn: Callable[[np.ndarray], np.ndarray],
    light_position: np.ndarray,
    light_extent: np.ndarray | None,
    caster,
    *,
    rng: np.random.Generator,
    strata: int = PATCH_STRATA,
    shadow_rays: int = 4,
    ray_offset_m: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Direct irradiance averaged over each patch, the ``E`` of B = rho (E + F B).

    Parameters
    ----------
    patches : stages.patches.Patches (P patches)
    intensity_fn : ``I(dir_in_world (N, 3)) -> (N, 3)`` from the light, photo units x m^2
    light_position : float (3,) metres; light_extent : (3,) box size or None (a point)
    caster : the scene's ray caster (occluders)
    rng : numpy Generator (points on the patches, the light's precomputed points)
    strata : m >= 2, m x m stratified points per patch
    shadow_rays : shadow rays per point for an extended light (a point light takes one)
    ray_offset_m : metres

    Returns
    -------
    E float64 (P, 3), and its standard error (P, 3) over the points (the spread of the
    direct light over the patch, i.i.d. formula: conservative for strata).
    """
    from relight.core.sampling import LightSampler
    from relight.transport.direct_light import direct_irradiance
    from relight.transport.form_factor_sampling import stratified_triangle_points

    m = int(strata)
    if m < 2:
        raise ValueError(f"strata must be >= 2 to estimate an error, got {strata}")
    n = m * m
    tri = patches.vertices[patches.triangles]
    points = stratified_triangle_points(tri, m, rng).reshape(-1, 3)
    normals = np.repeat(patches.normals, n, axis=0)
    levels = max(1, int(np.ceil(np.log2(max(int(shadow_rays), 2)))))
    sampler = LightSampler(
        np.asarray(light_position, dtype=np.float64), light_extent, levels, 8, rng
    )
    d = direct_irradiance(
        points,
        normals,
        intensity_fn,
        sampler,
        caster,
        max(int(shadow_rays), 2),
        ray_offset_m=ray_offset_m,
    )
    per_point = d.E.reshape(len(patches), n, 3)
    return per_point.mean(axis=1), per_point.std(axis=1, ddof=1) / np.sqrt(n)


@dataclass(frozen=True)
class ForwardSolution:
    """The forward radiosity of a scene.

    Attributes
    ----------
    solution : stages.indirect.PatchSolution (B, E_indirect, reflectance per patch)
    E_direct, E_direct_stderr : float64 (P, 3), patch-averaged direct irradiance
    report : stages.radiosity.RadiositySolution (residual, error bound, iterations)
    seconds : float, wall time
    """

    solution: object
    E_direct: np.ndarray
    E_direct_stderr: np.ndarray
    report: object
    seconds: float


def reflectance_per_patch(patches, polygon_names, reflectance_per_polygon) -> np.ndarray:
    """(P, 3) albedo of each patch from per-polygon values of a mesh's ``polygon_names``."""
    rho = np.asarray(reflectance_per_polygon, dtype=np.float64)
    index = {name: k for k, name in enumerate(polygon_names)}
    missing = [n for n in patches.polygon_names if n not in index]
    if missing:
        raise ValueError(f"no reflectance for the patches' polygons {missing}")
    per_polygon = rho[[index[n] for n in patches.polygon_names]]
    return per_polygon[patches.polygon]


def solve_forward(
    patches,
    F: np.ndarray,
    rho_patch: np.ndarray,
    intensity_fn: Callable[[np.ndarray], np.ndarray],
    light_position: np.ndarray,
    light_extent: np.ndarray | None,
    caster,
    *,
    rng: np.random.Generator,
    tol: float = 1e-6,
    direct_max_patches: int | None = None,
    strata: int = PATCH_STRATA,
    shadow_rays: int = 4,
    raise_on_failure: bool = True,
) -> ForwardSolution:
    """Direct light per patch, then B = rho (E + F B) by
    :func:`relight.transport.radiosity_solver.solve_radiosity`.

    Parameters
    ----------
    patches : Patches (P); F : (P, P) form factors; rho_patch : (P, 3) albedo in [0, 1)
    intensity_fn, light_position, light_extent, caster : the light and the occluders
    rng : numpy Generator
    tol : relative error bound of the solve
    direct_max_patches : LU up to this size, GMRES beyond (None: the solver's default)
    strata, shadow_rays : see :func:`patch_direct_irradiance`
    raise_on_failure : raise :class:`relight.transport.radiosity_solver.RadiositySolverError` if
    not converged

    Returns
    -------
    ForwardSolution
    """
    from relight.transport.indirect import patch_solution
    from relight.transport.radiosity_solver import solve_radiosity

    t0 = time.perf_counter()
    E, E_se = patch_direct_irradiance(
        patches,
        intensity_fn,
        light_position,
        light_extent,
        caster,
        rng=rng,
        strata=strata,
        shadow_rays=shadow_rays,
    )
    kw = {} if direct_max_patches is None else {"direct_max_patches": int(direct_max_patches)}
    report = solve_radiosity(
        F,
        rho_patch,
        E,
        tol=tol,
        polygon_of_patch=patches.polygon,
        polygon_names=patches.polygon_names,
        raise_on_failure=raise_on_failure,
        **kw,
    )
    solution = patch_solution(patches, report.B, F, rho_patch)
    return ForwardSolution(solution, E, E_se, report, time.perf_counter() - t0)


def save_radiosity(fs: ForwardSolution, directory: Path) -> None:
    """Write a forward solution as the ``radiosity`` artifact (see the module docstring)."""
    directory = Path(directory)
    sol, rep = fs.solution, fs.report
    np.save(directory / "B.npy", sol.B)
    np.save(directory / "E_direct.npy", fs.E_direct)
    np.save(directory / "E_direct_stderr.npy", fs.E_direct_stderr)
    np.save(directory / "E_indirect.npy", sol.E_indirect)
    np.save(directory / "reflectance.npy", sol.reflectance)
    doc = {
        "format": FORMAT,
        "patches": int(sol.B.shape[0]),
        "method": rep.method,
        "tolerance": rep.tol,
        "converged": bool(rep.converged),
        "residual": rep.residual.tolist(),
        "error_bound": rep.error_bound.tolist(),
        "relative_error_bound": rep.relative_error_bound.tolist(),
        "q": rep.q.tolist(),
        "iterations": rep.iterations.tolist(),
        "matvecs": rep.matvecs.tolist(),
        "seconds": fs.seconds,
    }
    (directory / "radiosity.json").write_text(json.dumps(doc, indent=1))


def load_radiosity(tree: Path, patches):
    """The :class:`relight.transport.indirect.PatchSolution` of a ``radiosity`` artifact over
    ``patches``."""
    from relight.transport.indirect import IndirectError, PatchSolution

    tree = Path(tree)
    try:
        doc = json.loads((tree / "radiosity.json").read_text())
        arrays = {
            n: np.load(tree / f"{n}.npy", allow_pickle=False)
            for n in ("B", "E_indirect", "reflectance")
        }
    except (OSError, ValueError) as exc:
        raise StageFailure(f"radiosity: cannot read the artifact: {exc}") from None
    if doc.get("format") != FORMAT or doc.get("patches") != len(patches):
        raise StageFailure(
            f"radiosity: format {doc.get('format')!r} with {doc.get('patches')} patches, "
            f"expected {FORMAT!r} with {len(patches)} (made from other patches?)"
        )
    try:
        return PatchSolution(patches, arrays["B"], arrays["E_indirect"], arrays["reflectance"])
    except IndirectError as exc:
        raise StageFailure(f"radiosity: {exc}") from None


def read_light_position(tree: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``light_position.json``: position (3,) and extent (3,) or None, world metres."""
    path = Path(tree) / "light_position.json"
    try:
        doc = json.loads(path.read_text())
        position = np.asarray(doc["position"], dtype=np.float64).reshape(3)
    except (OSError, json.JSONDecodeError, KeyError, ValueError, TypeError) as exc:
        raise StageFailure(f"light.position: cannot read {path.name}: {exc}") from None
    extent = doc.get("extent")
    return position, None if extent is None else np.asarray(extent, dtype=np.float64).reshape(3)


def forward_inputs(ctx: StageContext):
    """Mesh, caster, patches, light model, position, extent and per-polygon reflectance
    (the inputs every stage rendering with the forward model reads)."""
    from relight.core.artifacts.light import load_light, load_materials
    from relight.transport.patch_split import PatchError, load_patches
    from relight.transport.raycast import RayCaster
    from relight.transport.steps_scene_impl import load_geometry

    mesh = load_geometry(ctx.input("geometry"))
    try:
        patches = load_patches(ctx.input("patches"), mmap=False)
    except PatchError as exc:
        raise StageFailure(f"patches: {exc}") from None
    light = load_light(ctx.input("light"))
    rho = load_materials(ctx.input("materials"), mesh.polygon_names)
    position, extent = read_light_position(ctx.input("light_position"))
    return mesh, RayCaster(mesh.vertices, mesh.faces), patches, light, position, extent, rho


def run_radiosity(ctx: StageContext) -> None:
    """Body of the ``radiosity`` stage."""
    from relight.core.artifacts.form_factors import load_form_factors
    from relight.transport.radiosity_solver import RadiosityInputError, RadiositySolverError

    prm = ctx.params
    mesh, caster, patches, light, position, extent, rho = forward_inputs(ctx)
    F, _ = load_form_factors(ctx.input("form_factors"))
    if F.shape != (len(patches), len(patches)):
        raise StageFailure(
            f"form_factors {F.shape} and patches ({len(patches)}) disagree: were they made "
            "from the same patches?"
        )
    try:
        rho_patch = reflectance_per_patch(patches, mesh.polygon_names, rho)
        fs = solve_forward(
            patches,
            np.asarray(F),
            rho_patch,
            light.intensity_world,
            position,
            extent,
            caster,
            rng=np.random.default_rng(prm.seed),
            tol=prm.tolerance,
            direct_max_patches=prm.direct_solve_max_patches,
            strata=prm.patch_strata,
            shadow_rays=prm.shadow_rays,
        )
    except (RadiosityInputError, RadiositySolverError, ValueError) as exc:
        # (ValueError: the direct light's errors, a polygon without reflectance)
        raise StageFailure(f"radiosity: {exc}") from None
    save_radiosity(fs, ctx.output("radiosity"))
    rep = fs.report
    ctx.figures.update(
        patches=len(patches),
        method=rep.method,
        relative_error_bound=float(rep.relative_error_bound.max()),
        iterations=int(rep.iterations.max()),
        q=float(rep.q.max()),
        seconds=fs.seconds,
    )


def _hdr_file(tree: Path, view: str) -> Path:
    for suffix in HDR_SUFFIXES:
        path = Path(tree) / f"{view}{suffix}"
        if path.is_file():
            return path
    raise StageFailure(f"hdr: no HDR photograph of view {view!r} in the artifact")


def run_rerender_check(ctx: StageContext) -> None:
    """Body of the ``rerender_check`` stage."""
    from relight.core.cameras import CameraModelError, load_cameras
    from relight.core.imageio import read_image, tonemap_preview, write_exr, write_png
    from relight.transport.render_view import image_errors, render_view

    prm = ctx.params
    mesh, caster, patches, light, position, extent, rho = forward_inputs(ctx)
    solution = load_radiosity(ctx.input("radiosity"), patches)
    try:
        cameras = load_cameras(ctx.input("cameras"))
    except CameraModelError as exc:
        raise StageFailure(f"cameras: {exc}") from None
    views = json.loads((ctx.input("views") / "views.json").read_text())["views"]
    out = ctx.output("rerender")
    rng = np.random.default_rng(prm.seed)
    report = {}
    for i, view in enumerate(views):
        name = view["name"]
        if name not in cameras:
            raise StageFailure(f"views[{i}]: {name!r} is not an image of the camera model")
        cam = cameras[name]
        photo = read_image(_hdr_file(ctx.input("hdr"), name), rgb=True)
        if photo.shape[:2] != (cam.height, cam.width):
            raise StageFailure(
                f"hdr: {name} is {photo.shape[1]}x{photo.shape[0]} but its camera "
                f"{cam.width}x{cam.height}"
            )
        ctx.progress(i / len(views), f"re-rendering {name}")
        try:
            r = render_view(
                cam,
                mesh,
                caster,
                rho,
                light.intensity_world,
                position,
                extent,
                solution,
                rng=rng,
                shadow_rays=prm.shadow_rays,
                supersample=prm.supersample,
                gather_strata=prm.gather_strata,
            )
            e = image_errors(r.radiance, photo, valid=r.covered)
        except ValueError as exc:  # RenderError, IndirectError, DirectLightError
            raise StageFailure(f"rerender_check: view {name!r}: {exc}") from None
        write_exr(out / f"{name}.exr", r.radiance)
        write_exr(out / f"{name}_error.exr", e.pixel_map)
        write_png(out / f"{name}.png", tonemap_preview(r.radiance))
        report[name] = {
            "pixel_relative_error": e.pixel,
            "block_relative_error": e.block,
            "block_signed": e.block_signed,
            "block_p90": e.block_p90,
            "block_max": e.block_max,
            "floor": e.floor,
            "pixels_compared": e.pixels,
            "median_relative_stderr": float(
                np.median(r.radiance_stderr / np.maximum(r.radiance, e.floor))
            ),
            "indirect": r.indirect_method,
            "seconds": r.seconds["total"],
        }
        logger.info(
            "re-rendered %s: per-pixel relative error %.4f, blocks %.4f", name, e.pixel, e.block
        )
    (out / "errors.json").write_text(json.dumps(report, indent=1))
    ctx.figures.update(
        views=len(report),
        pixel_relative_error={k: round(v["pixel_relative_error"], 5) for k, v in report.items()},
        block_relative_error={k: round(v["block_relative_error"], 5) for k, v in report.items()},
    )
