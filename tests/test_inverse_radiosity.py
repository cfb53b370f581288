"""Tests of stages.inverse_radiosity (paper sections 2.2-2.3) and the inverse stage body.

1. Closed forms of EQ1 / EQ2 and their clamps.
2. A forward model made with the shared modules (form factors, ``direct_light``, the radiosity
   solver): a room with a box lit by a spot; measured radiosities = the solution (+ noise).
   Round trip, a stiff closed room of albedo 0.95, a light 5 cm from a wall, the known
   reflectance on a polygon the light barely grazes, an unlit known polygon, unseen polygons.
3. The shared Mitsuba example room with its true light position (the "Done when" numbers:
   directly lit reflectances within 3 %, intensity samples in the beam 3 % median, 8 % p90),
   and a Mitsuba scene rendered here by ``examples.mitsuba_scene`` (an independent check).
4. The stage body writes light.json / light.ies / materials.json as the spec says.

Numbers are logged: run with ``-s --log-cli-level=INFO``. Patch sizes are coarse for speed
(0.5 m in the example room: the reflectances lose ~0.5 % against 0.35 m, see bench/).
"""

from __future__ import annotations

import json
import logging
import math
import types
from pathlib import Path

import numpy as np
import pytest

from relight.core.goniometric import dir_from_angles
from relight.core.sampling import LightSampler, stratified_triangle_points
from relight.inverse.definitions import ClampCounter, InverseOptions, InverseRadiosityError
from relight.inverse.inversion import reconstruct
from relight.inverse.light_geometry import free_fraction, light_geometry
from relight.inverse.propagation import eq1_intensity, eq2_reflectance
from relight.transport.direct_light import direct_irradiance
from relight.transport.form_factor_sampling import form_factors
from relight.transport.patch_split import make_patches
from relight.transport.radiosity_solver import solve_radiosity
from relight.transport.raycast import RayCaster
from tests.test_patch_radiosity import room_mesh

logger = logging.getLogger(__name__)

ROUND_TRIP_RTOL = 0.02  # forward model -> inverse, 0.2 % noise, 0.6 m patches (the inverse
# takes I constant over a patch, the forward model averages I cos / r^2 over 16 points)
STIFF_RTOL = 0.03  # albedo 0.95 closed room: reflectances
REFLECTANCE_RTOL = 0.03  # Mitsuba example room, directly lit polygons (issue 4)
INTENSITY_MEDIAN_RTOL = 0.03  # ... intensity samples inside the beam, median
INTENSITY_P90_RTOL = 0.08  # ... and 90th percentile
STRONG_SHARE = 0.3  # direct share of a "mostly directly lit" polygon
UNSEEN_WEAK_RTOL = 0.15  # any directly lit polygon next to hidden ones with a 0.7 prior
MITSUBA_RTOL = 0.1  # small-room rendered here: 160 x 120 px, 32 spp, 8 bounces (1.5 % of the
# light missing), 5 of 11 polygons unseen (the 0.7 prior for them is 0.6-0.8 in truth)
EXAMPLE_PATCH_M = 0.5
SYNTH_PATCH_M = 0.6
NOISE = 0.002  # relative noise of the synthetic "measured" radiosities


# --- a spot light and a forward model ----------------------------------------------------------


def spot_fn(axis, on_axis_rgb, beam_deg, cutoff_deg):
    """Mitsuba's spot profile: 1 inside beam_deg, linear in angle to 0 at cutoff_deg."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)

    def intensity(dirs):
        d = np.asarray(dirs, float)
        ang = np.degrees(np.arccos(np.clip(d @ axis / np.linalg.norm(d, axis=1), -1, 1)))
        f = np.clip((cutoff_deg - ang) / (cutoff_deg - beam_deg), 0.0, 1.0)
        return f[:, None] * np.asarray(on_axis_rgb, float)

    return intensity


def forward(mesh, rho_poly, light, I, *, rng, seen=None, noise=NOISE, patch_m=SYNTH_PATCH_M):
    """Patches, F, the light geometry and 'measured' radiosities of a forward solution.

    E per patch is the mean of ``direct_irradiance`` over 16 stratified points, which also
    serve as the pixel footprints the inverse averages its geometric term over."""
    patches = make_patches(mesh, patch_m)
    caster = RayCaster(patches.vertices, patches.triangles)
    ff = form_factors(
        patches.vertices[patches.triangles],
        caster,
        rng=rng,
        normals=patches.normals,
        samples_near=16,
    )
    pts = stratified_triangle_points(patches.vertices[patches.triangles], 4, rng)
    P = len(patches)
    sampler = LightSampler(np.asarray(light, float), None, 0, 1, rng)
    d = direct_irradiance(
        pts.reshape(-1, 3), np.repeat(patches.normals, 16, axis=0), I, sampler, caster, 1
    )
    E = d.E.reshape(P, 16, 3).mean(axis=1)
    rho = np.asarray(rho_poly, float)[patches.polygon]
    B_true = solve_radiosity(ff.F, rho, E).B
    B = B_true * (1 + noise * rng.standard_normal(B_true.shape))
    seen = np.ones(P, bool) if seen is None else seen(patches)
    geo = light_geometry(patches, caster, light, np.arange(P + 1) * 16, pts.reshape(-1, 3), rng=rng)
    return types.SimpleNamespace(
        patches=patches,
        F=ff.F,
        row_stderr=ff.row_stderr,
        B=np.where(seen[:, None], B, 0.0),
        B_err=noise * B,
        seen=seen,
        geo=geo,
        caster=caster,
        B_true=B_true,
        free=free_fraction(patches, caster, rng=rng),
    )


def run(fw, known: str, rho_known, **opts):
    k = fw.patches.polygon_names.index(known)
    return reconstruct(
        fw.patches,
        fw.B,
        fw.B_err,
        fw.seen,
        fw.F,
        fw.geo,
        k,
        np.asarray(rho_known, float),
        InverseOptions(**opts),
        F_row_stderr=fw.row_stderr,
        free=fw.free,
    )


ROOM = (2.5, 3.0, 2.4)
BOX = ("box", (1.0, 1.4, 0.0), (1.5, 1.9, 0.5))
RHO = {
    "floor": (0.3, 0.3, 0.32),
    "ceiling": (0.8, 0.78, 0.75),
    "left_wall": (0.7, 0.7, 0.7),
    "right_wall": (0.55, 0.6, 0.45),
    "front_wall": (0.6, 0.55, 0.5),
    "back_wall": (0.4, 0.45, 0.65),
    "box": (0.65, 0.4, 0.3),
}


def rho_of(mesh, table=RHO):
    return np.array(
        [table[n] if n in table else table[n.split("_")[0]] for n in mesh.polygon_names]
    )


MIN_SHARE = 0.02  # polygons "directly lit" in the tests: some direct light in their samples


def directly_lit(rec) -> list[int]:
    return [
        k for k, s in enumerate(rec.status) if s == "direct" and rec.direct_share[k] > MIN_SHARE
    ]


def rel_err(rec, truth, polys) -> dict:
    return {rec_name: float(np.abs(rec.rho[k] / truth[k] - 1).max()) for rec_name, k in polys}


# --- 1. closed forms -------------------------------------------------------------------------


def test_eq1_eq2_are_inverse_and_clamp():
    B, H, G = np.array([[0.6, 0.5, 0.4]]), np.array([[0.2, 0.2, 0.2]]), np.array([0.1])
    rho = np.array([0.5, 0.5, 0.5])
    I = eq1_intensity(B, rho, H, G)
    np.testing.assert_allclose(I, (B / rho - H) / 0.1)
    np.testing.assert_allclose(eq2_reflectance(B, I, G, H, 0.98), rho[None], rtol=1e-12)
    c = ClampCounter()
    assert eq1_intensity(B, rho, H * 10, G, c).min() == 0.0 and c["eq1_negative"] == 3
    assert eq2_reflectance(B * 10, I, G, H, 0.98, c).max() == 0.98
    assert c["reflectance_above_max"] == 3
    zero = eq2_reflectance(B, 0 * I, np.zeros(1), 0 * H, 0.98, c)
    assert np.isfinite(zero).all()


# --- 2. forward model ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def room():
    return room_mesh(ROOM, boxes=[BOX])


def test_round_trip_of_a_forward_solution(room):
    rng = np.random.default_rng(1)
    I = spot_fn((0.3, 0.2, -1.0), (9.0, 10.0, 11.0), 35.0, 70.0)
    fw = forward(room, rho_of(room), (1.0, 1.2, 2.2), I, rng=rng)
    rec = run(fw, "right_wall", RHO["right_wall"])
    truth = rho_of(room)
    lit = directly_lit(rec)
    errs = {room.polygon_names[k]: float(np.abs(rec.rho[k] / truth[k] - 1).max()) for k in lit}
    logger.info("round trip: %s; order %s; clamped %s", errs, rec.order, rec.clamped)
    assert {"floor", "back_wall", "box_top"} <= set(errs)
    assert max(errs.values()) < ROUND_TRIP_RTOL
    It = I(rec.sample_direction)
    inside = It.min(axis=1) > 0.5 * It.max()
    rel = np.linalg.norm(rec.sample_intensity - It, axis=1) / np.maximum(
        np.linalg.norm(It, axis=1), 1e-30
    )
    assert np.median(rel[inside]) < ROUND_TRIP_RTOL
    # Errors are reported and finite where recovered
    assert np.isfinite(rec.rho_stderr[lit]).all() and np.isfinite(rec.sample_stderr).all()
    assert rec.goniometric.fit.rms_relative < 0.2


def test_stiff_closed_room_of_albedo_095(room):
    rng = np.random.default_rng(2)
    table = {n: (0.95, 0.95, 0.95) for n in RHO}
    I = spot_fn((0.0, 0.0, -1.0), (5.0, 5.0, 5.0), 40.0, 80.0)
    fw = forward(room, rho_of(room, table), (1.25, 1.0, 2.2), I, rng=rng)
    rec = run(fw, "left_wall", table["left_wall"])
    truth = rho_of(room, table)
    lit = directly_lit(rec)
    errs = {room.polygon_names[k]: float(np.abs(rec.rho[k] / truth[k] - 1).max()) for k in lit}
    logger.info(
        "albedo 0.95: %s; direct shares %s; clamped %s",
        errs,
        np.round(rec.direct_share, 3).tolist(),
        rec.clamped,
    )
    assert len(lit) >= 3
    assert max(errs.values()) < STIFF_RTOL
    assert np.isfinite(rec.rho).all() and rec.rho.max() <= 0.98


def test_light_5cm_from_a_wall_is_bounded(room):
    rng = np.random.default_rng(3)
    I = spot_fn((0.0, 0.3, -1.0), (3.0, 3.0, 3.0), 50.0, 85.0)
    light = (ROOM[0] - 0.05, 1.5, 1.6)  # 5 cm from the right wall
    fw = forward(room, rho_of(room), light, I, rng=rng)
    rec = run(fw, "floor", RHO["floor"])
    truth = rho_of(room)
    lit = directly_lit(rec)
    errs = {room.polygon_names[k]: float(np.abs(rec.rho[k] / truth[k] - 1).max()) for k in lit}
    logger.info(
        "light 5 cm from a wall: %s; uncertain %s; clamped %s", errs, rec.uncertain, rec.clamped
    )
    assert np.isfinite(rec.rho).all() and (rec.rho >= 0).all() and rec.rho.max() <= 0.98
    assert np.isfinite(rec.sample_intensity).all() and (rec.sample_intensity >= 0).all()
    assert "right_wall" in [room.polygon_names[k] for k in lit]
    assert max(errs.values()) < 0.1  # bounded, and still close


def test_known_polygon_barely_grazed_is_flagged_and_bounded(room):
    rng = np.random.default_rng(4)
    I = spot_fn((1.0, 0.3, -0.4), (8.0, 8.0, 8.0), 60.0, 89.0)
    light = (0.2, 1.3, BOX[2][2] + 0.005)  # 5 mm above the box top's plane, 0.8 m away
    fw = forward(room, rho_of(room), light, I, rng=rng)
    rec = run(fw, "box_top", RHO["box"])
    logger.info(
        "grazing known polygon: rho %s; shares %s; uncertain %s; clamped %s",
        np.round(rec.rho, 3).tolist(),
        np.round(rec.direct_share, 3).tolist(),
        rec.uncertain,
        rec.clamped,
    )
    assert "box_top" in rec.uncertain and "barely lit" in rec.uncertain["box_top"]
    assert np.isfinite(rec.rho).all() and (rec.rho >= 0).all() and rec.rho.max() <= 0.98
    assert np.isfinite(rec.sample_intensity).all() and np.isfinite(rec.sample_stderr).all()


def test_unlit_or_unseen_known_polygon_is_an_error(room):
    rng = np.random.default_rng(5)
    I = spot_fn((0.0, 0.0, -1.0), (5.0, 5.0, 5.0), 30.0, 60.0)
    fw = forward(room, rho_of(room), (1.25, 1.5, 2.2), I, rng=rng)
    with pytest.raises(InverseRadiosityError, match="'box_right' has .* seen patches but the"):
        run(fw, "box_right", RHO["box"])  # it faces away from the light
    fw.seen[fw.patches.polygon == fw.patches.polygon_names.index("floor")] = False
    with pytest.raises(InverseRadiosityError, match="'floor' is seen in no view"):
        run(fw, "floor", RHO["floor"])


def test_unseen_polygons_are_flagged_and_filled(room):
    rng = np.random.default_rng(6)
    I = spot_fn((0.3, 0.2, -1.0), (9.0, 10.0, 11.0), 35.0, 70.0)
    hide = ("ceiling", "front_wall")
    fw = forward(
        room,
        rho_of(room),
        (1.0, 1.2, 2.2),
        I,
        rng=rng,
        seen=lambda p: ~np.isin(p.polygon, [p.polygon_names.index(n) for n in hide]),
    )
    rec = run(fw, "right_wall", RHO["right_wall"])
    truth = rho_of(room)
    for n in hide:
        k = room.polygon_names.index(n)
        assert rec.status[k] == "unseen" and "seen in no view" in rec.uncertain[n]
        assert np.all(rec.rho[k] == rec.unseen_rho) and np.isinf(rec.rho_stderr[k]).all()
    lit = directly_lit(rec)
    errs = {room.polygon_names[k]: float(np.abs(rec.rho[k] / truth[k] - 1).max()) for k in lit}
    shares = {room.polygon_names[k]: round(float(rec.direct_share[k]), 3) for k in lit}
    logger.info("unseen ceiling and front wall: %s; direct shares %s", errs, shares)
    # Mostly directly lit polygons hardly feel the assumed reflectance; one lit at a grazing
    # angle, facing the hidden front wall (true 0.6/0.55/0.5 against the 0.7 assumed), does
    strong = [n for n in errs if shares[n] >= STRONG_SHARE]
    assert len(strong) >= 3 and max(errs[n] for n in strong) < REFLECTANCE_RTOL
    assert max(errs.values()) < UNSEEN_WEAK_RTOL
    # The fill is a forward solve: unseen radiosities of the right order, never zero or NaN
    unseen = ~fw.seen
    ratio = rec.B_filled[unseen].sum() / fw.B_true[unseen].sum()
    assert 0.5 < ratio < 1.5


# --- 3. Mitsuba renders ------------------------------------------------------------------------


def mitsuba_inputs(root: Path, patch_m: float, rng, samples_near: int = 64):
    from relight.core.cameras import load_cameras
    from relight.core.imageio import read_image
    from relight.core.mesh_io import load_polygon_mesh
    from relight.inverse.patch_measurement import ViewImage, measure_patch_radiosity

    mesh = load_polygon_mesh(root / "bundle/geometry/scene.obj")
    cam = load_cameras(root / "bundle/cameras")["view0"]
    img = read_image(root / "bundle/photos/view0.exr", rgb=True)
    patches = make_patches(mesh, patch_m)
    caster = RayCaster(patches.vertices, patches.triangles)
    ff = form_factors(
        patches.vertices[patches.triangles],
        caster,
        rng=rng,
        normals=patches.normals,
        samples_near=samples_near,
    )
    measured = measure_patch_radiosity(patches, [ViewImage("view0", cam, img)], caster=caster)
    return mesh, patches, caster, ff, measured


def invert(patches, caster, ff, measured, position, extent, known, rho_known, rng):
    geo = light_geometry(
        patches,
        caster,
        position,
        measured.point_offsets,
        measured.points,
        rng=rng,
        extent_m=extent,
    )
    return reconstruct(
        patches,
        measured.B,
        math.pi * measured.L_stderr,
        measured.seen,
        ff.F,
        geo,
        patches.polygon_names.index(known),
        np.asarray(rho_known, float),
        F_row_stderr=ff.row_stderr,
        free=free_fraction(patches, caster, rng=rng),
    )


def spot_truth(truth: dict):
    return spot_fn(
        truth["light_axis"], truth["light_rgb_on_axis"], truth["beam_deg"], truth["cutoff_deg"]
    )


def check_against_truth(rec, patches, truth, label):
    """(max relative reflectance error over directly lit polygons, intensity errors)."""
    ref = {n: np.asarray(v, float) for n, v in truth["reflectances"].items()}
    lit = directly_lit(rec)
    errs = {
        patches.polygon_names[k]: float(
            np.abs(rec.rho[k] / ref[patches.polygon_names[k]] - 1).max()
        )
        for k in lit
    }
    axis = np.asarray(truth["light_axis"], float)
    axis /= np.linalg.norm(axis)
    It = spot_truth(truth)(rec.sample_direction)
    inside = np.degrees(np.arccos(np.clip(rec.sample_direction @ axis, -1, 1))) <= truth["beam_deg"]
    rel = np.linalg.norm(rec.sample_intensity - It, axis=1) / np.maximum(
        np.linalg.norm(It, axis=1), 1e-30
    )
    per_channel = np.median(rec.sample_intensity[inside] / It[inside] - 1, axis=0)
    worst = np.abs(rec.sample_intensity[inside] / It[inside] - 1).max(axis=1)
    logger.info(
        "%s: reflectance errors %s (propagation only: %s); %d samples in the beam: |dI|/|I| "
        "median %.4f, p90 %.4f; per channel median %s; worst channel median %.4f; uncertain %s;"
        " clamped %s",
        label,
        {k: round(v, 4) for k, v in errs.items()},
        {
            patches.polygon_names[k]: round(
                float(np.abs(rec.propagation_rho[k] / ref[patches.polygon_names[k]] - 1).max()), 4
            )
            for k in lit
        },
        int(inside.sum()),
        np.median(rel[inside]),
        np.percentile(rel[inside], 90),
        np.round(per_channel, 4),
        np.median(worst),
        rec.uncertain,
        rec.clamped,
    )
    return errs, rel[inside]


def test_example_room_with_true_light(example_room: Path):
    truth = json.loads((example_room / "truth.json").read_text())
    scene = json.loads((example_room / "bundle/scene.json").read_text())
    rng = np.random.default_rng(0)
    mesh, patches, caster, ff, measured = mitsuba_inputs(example_room, EXAMPLE_PATCH_M, rng)
    known = scene["known_reflectance"]
    rec = invert(
        patches,
        caster,
        ff,
        measured,
        truth["light_position"],
        scene["light"]["extent"],
        known["polygon"],
        known["rgb"],
        rng,
    )
    errs, rel = check_against_truth(rec, patches, truth, "example room")
    assert {"floor", "back_wall", "box_top", "box_left"} <= set(errs)
    assert max(errs.values()) < REFLECTANCE_RTOL
    assert np.median(rel) < INTENSITY_MEDIAN_RTOL
    assert np.percentile(rel, 90) < INTENSITY_P90_RTOL
    # box_front lies in the plane of the light: lit only indirectly, or flagged
    assert "box_front" in rec.uncertain
    assert {"ceiling", "left_wall", "front_wall"} <= {
        n for n, why in rec.uncertain.items() if "seen in no view" in why
    }


@pytest.fixture(scope="module")
def small_room(tmp_path_factory):
    pytest.importorskip("mitsuba")
    from examples.mitsuba_scene import generate_scene
    from examples.presets import preset

    out = tmp_path_factory.mktemp("small-room")
    generate_scene(
        preset("small-room"),
        out,
        brackets=False,
        with_object=False,
        second_seed=False,
        include_light_position=True,
    )
    return out


def test_mitsuba_small_room_rendered_here(small_room: Path):
    """An independent render (its own camera, light, reflectances). Its known polygon (the
    left wall) is behind its camera, so the right wall's true reflectance is given instead."""
    truth = json.loads((small_room / "truth.json").read_text())
    rng = np.random.default_rng(1)
    mesh, patches, caster, ff, measured = mitsuba_inputs(small_room, EXAMPLE_PATCH_M, rng)
    rec = invert(
        patches,
        caster,
        ff,
        measured,
        truth["light_position"],
        truth["light_extent"],
        "right_wall",
        truth["reflectances"]["right_wall"],
        rng,
    )
    errs, rel = check_against_truth(rec, patches, truth, "small room (32 spp)")
    assert len(errs) >= 2
    assert max(errs.values()) < MITSUBA_RTOL
    assert np.isfinite(rec.rho).all()


# --- 4. the stage body -----------------------------------------------------------------------


def test_stage_body_writes_the_spec_files(example_room: Path, tmp_path: Path):
    from relight.core.artifacts import light as light_impl
    from relight.core.artifacts.patches import save_patches
    from relight.core.mesh_io import write_polygon_ply
    from relight.core.photometry_ies import read_ies
    from relight.inverse.inverse_radiosity import inverse_radiosity
    from relight.inverse.patch_measurement import save_patch_radiosity
    from relight.pipeline.stage import StageContext, registered_stages

    truth = json.loads((example_room / "truth.json").read_text())
    rng = np.random.default_rng(0)
    mesh, patches, caster, ff, measured = mitsuba_inputs(example_room, 0.75, rng)
    dirs = {n: tmp_path / n for n in ("patches", "pr", "ff", "lp", "known", "geometry")}
    for d in dirs.values():
        d.mkdir()
    save_patches(patches, dirs["patches"])
    save_patch_radiosity(measured, dirs["pr"])
    np.save(dirs["ff"] / "F.npy", ff.F)
    np.save(dirs["ff"] / "row_stderr.npy", ff.row_stderr)
    fit = {"rms_distance_m": 0.004, "condition_number": 12.0, "lines": 3, "planes": 2}
    (dirs["lp"] / "light_position.json").write_text(
        json.dumps(
            {
                "position": truth["light_position"],
                "extent": [0.02] * 3,
                "fit": fit,
                "source": "fit+photometric",
                "std_m": [0.01, 0.002, 0.03],
                "covariance_m2": np.diag([1e-4, 4e-6, 9e-4]).tolist(),
                "refinement": {"determined_directions": 2},
            }
        )
    )
    (dirs["known"] / "known_reflectance.json").write_text(
        json.dumps({"polygon": "right_wall", "rgb": [0.7, 0.7, 0.7]})
    )
    write_polygon_ply(mesh, dirs["geometry"] / "geometry.ply")
    out = {"light": tmp_path / "light", "materials": tmp_path / "materials"}
    for d in out.values():
        d.mkdir()
    spec = registered_stages()["inverse_radiosity"]
    params = spec.params()
    inputs = {
        "patches": dirs["patches"],
        "patch_radiosity": dirs["pr"],
        "form_factors": dirs["ff"],
        "light_position": dirs["lp"],
        "known": dirs["known"],
        "geometry": dirs["geometry"],
    }
    ctx = StageContext(spec, params, inputs, out)
    inverse_radiosity(ctx)

    light = json.loads((out["light"] / "light.json").read_text())
    assert light["position"] == truth["light_position"]
    assert light["fit"]["condition_number"] == 12.0 and light["fit"]["lines"] == 3
    assert light["position_uncertainty"] == {
        "std_m": [0.01, 0.002, 0.03],
        "covariance_m2": np.diag([1e-4, 4e-6, 9e-4]).tolist(),
        "source": "fit+photometric",
        "determined_directions": 2,
    }
    frame = np.asarray(light["frame"])
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-9)
    assert len(light["samples"]) == ctx.figures["samples"] > 10
    s0 = light["samples"][0]
    assert set(s0) >= {"direction", "intensity", "polygon"}
    assert abs(np.linalg.norm(s0["direction"]) - 1) < 1e-9 and s0["polygon"] in mesh.polygon_names
    materials = json.loads((out["materials"] / "materials.json").read_text())
    assert set(materials) == set(mesh.polygon_names) | {"uncertain"}
    assert "ceiling" in materials["uncertain"]
    # Every direction labelled, the prior and its test stated (light.json and the IES file)
    ex = light["extrapolation"]
    assert ex["prior"] == params.extrapolation
    labels = ex["directions"]["labels_per_phi"]
    assert len(labels) == len(ex["directions"]["phi_deg"])
    assert {len(r) for r in labels} == {len(ex["directions"]["gamma_deg"])}
    letters = set("".join(labels))
    assert "M" in letters and "A" in letters and letters <= {"M", "S", "A"}
    assert abs(sum(ex["solid_angle_sr"].values()) - 4 * np.pi) < 1e-6
    if ex["symmetry"] is not None:
        assert ex["symmetry"]["symmetry"] in ex["symmetry"]["tests"]
    # The IES file reads back and the reloadable goniometric gives the samples' intensities
    table = read_ies(out["light"] / "light.ies")
    assert table.candela.max() > 0
    coverage = table.keywords["_RELIGHT_COVERAGE"].split("\n")
    assert coverage[0].startswith("sr measured=") and len(coverage) == 2 + len(labels)
    assert coverage[2] == f"C0 {labels[0]}"
    assert table.keywords["_RELIGHT_PRIOR"].startswith(params.extrapolation)
    model = light_impl.load_light(out["light"])
    d = np.asarray([s["direction"] for s in light["samples"]])
    I = np.asarray([s["intensity"] for s in light["samples"]])
    got = model.intensity_world(d)
    assert np.median(np.abs(got - I).sum(1) / I.sum(1)) < 0.1
    assert model.goniometric.label is not None and model.goniometric.rgb_stderr is not None
    rho = light_impl.load_materials(out["materials"], mesh.polygon_names)
    assert rho.shape == (len(mesh.polygon_names), 3) and np.isfinite(rho).all()
    logger.info("stage figures: %s", ctx.figures)


def test_example_room_symmetry_prior_refines_the_axis_and_fills(example_room: Path):
    """The spot under the ``symmetry_taper`` prior: the symmetry test refines the luminaire
    axis (the samples' mean direction, the default frame, is pulled off it by the walls the
    camera sees), and the directions filled by symmetry match the spot. Measured (true light,
    0.7 unseen prior): axis 0.3 deg off (the beam-aligned frame: 17 deg); reflectances 3.8 %
    worst, samples 4.9 % median, worse than the fade's 2.6 % / 2.3 % because the unseen walls
    (true 0.5-0.6) are now lit and their 0.7 prior shows (inversion.py's docstring)."""
    truth = json.loads((example_room / "truth.json").read_text())
    scene = json.loads((example_room / "bundle/scene.json").read_text())
    rng = np.random.default_rng(0)
    mesh, patches, caster, ff, measured = mitsuba_inputs(example_room, EXAMPLE_PATCH_M, rng)
    known = scene["known_reflectance"]
    geo = light_geometry(
        patches, caster, truth["light_position"], measured.point_offsets, measured.points,
        rng=rng, extent_m=scene["light"]["extent"],
    )  # fmt: skip
    rec = reconstruct(
        patches, measured.B, math.pi * measured.L_stderr, measured.seen, ff.F, geo,
        patches.polygon_names.index(known["polygon"]), np.asarray(known["rgb"], float),
        InverseOptions(extrapolation="symmetry_taper"), F_row_stderr=ff.row_stderr,
        free=free_fraction(patches, caster, rng=rng),
    )  # fmt: skip
    axis = np.asarray(truth["light_axis"], float) / np.linalg.norm(truth["light_axis"])
    nadir = -rec.luminaire_from_world[2]
    assert np.degrees(np.arccos(np.clip(nadir @ axis, -1, 1))) < 1.0
    assert rec.extrapolation.symmetry.symmetry != "none"
    g = rec.goniometric
    gg, pp = np.meshgrid(g.gamma_deg, g.phi_deg, indexing="ij")
    world = dir_from_angles(gg, pp).reshape(-1, 3) @ rec.luminaire_from_world
    true = spot_truth(truth)(world)
    label = g.label.reshape(-1)
    beam = np.linalg.norm(true, axis=1) > 0.05 * np.linalg.norm(true, axis=1).max()
    filled = beam & (label == 1)
    assert filled.sum() > 50
    rel = np.linalg.norm(g.rgb.reshape(-1, 3) - true, axis=1) / np.maximum(
        np.linalg.norm(true, axis=1), 1e-30
    )
    logger.info(
        "symmetry_taper: %s, axis %.3f deg off; filled %d in-beam nodes, median %.4f",
        rec.extrapolation.symmetry.symmetry,
        float(np.degrees(np.arccos(np.clip(nadir @ axis, -1, 1)))),
        int(filled.sum()),
        float(np.median(rel[filled])),
    )
    assert np.median(rel[filled]) < 0.10
    errs, _ = check_against_truth(rec, patches, truth, "example room, symmetry_taper")
    assert max(errs.values()) < UNSEEN_WEAK_RTOL
