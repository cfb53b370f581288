"""Tests of stages.light_fit: the light position from shadow lines and planes (paper 2.4).

A synthetic room (3.6 x 4.2 x 2.6 m, four boxes) with a light at a known position casts the
boxes' top corners (shadow lines) and top edges (shadow planes) onto the floor and walls.
Annotation noise of ``noise_px`` pixels is modelled as isotropic 3D noise of the shadow point
of sigma = noise_px x DEPTH_M / FOCAL_PX. Numbers are logged: run with ``-s --log-cli-level=INFO``.
"""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from relight.light.shadow_constraints import LightFitError, PositionPrior, ShadowLine, ShadowPlane
from relight.light.shadow_fit import LightFit, fit_light_position

logger = logging.getLogger(__name__)

FOCAL_PX = 250.0  # pixel noise -> metres: sigma_m = noise_px * DEPTH_M / FOCAL_PX
DEPTH_M = 3.0
EXACT_TOL_M = 1e-9  # exact data: position error
LINEARITY_TOL = 0.3  # error(2 noise) / error(noise) within 2 +- this
MORE_IS_BETTER = 0.9  # doubling the constraints shrinks the mean error to at most this
ROBUST_FACTOR = 1.5  # one bad line of five: robust error <= this x noise-only error
LINEAR_WORSE = 3.0  # ... and the linear fit's error >= this x noise-only error
DIRECTION_TOL_DEG = 3.0  # undetermined direction named by the error
COV_FACTOR = 2.0  # predicted vs empirical standard deviation, per principal axis
CHI2_3_999 = 16.27  # 99.9 % quantile of chi-square, 3 dof: error vs its covariance

ROOM_PLANES = [(2, 0.0), (2, 2.6), (0, 0.0), (0, 3.6), (1, 0.0), (1, 4.2)]  # (axis, value)
ROOM_MAX = np.array([3.6, 4.2, 2.6])
BOXES = [  # (min corner, max corner), metres
    (np.array([2.0, 2.4, 0.0]), np.array([2.5, 2.9, 0.5])),
    (np.array([0.5, 0.6, 0.0]), np.array([0.9, 1.0, 0.7])),
    (np.array([2.7, 0.5, 0.0]), np.array([3.1, 1.1, 0.9])),
    (np.array([0.4, 3.0, 0.0]), np.array([0.8, 3.5, 1.1])),
]
LIGHT = np.array([1.6, 1.9, 2.45])


def pixel_sigma(noise_px: float) -> float:
    return noise_px * DEPTH_M / FOCAL_PX


def cast_to_room(light: np.ndarray, through: np.ndarray) -> np.ndarray:
    """Where the ray from the light through a point first meets a room wall beyond it."""
    d = through - light
    best = np.inf
    for axis, value in ROOM_PLANES:
        if abs(d[axis]) < 1e-12:
            continue
        t = (value - light[axis]) / d[axis]
        hit = light + t * d
        inside = np.all(hit >= -1e-9) and np.all(hit <= ROOM_MAX + 1e-9)
        if t > 1.0 and inside:
            best = min(best, t)
    assert np.isfinite(best)
    return light + best * d


def top_corners(lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    return [
        np.array([x, y, hi[2]]) for x, y in ((lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]))
    ] + [np.array([lo[0], hi[1], hi[2]])]


# One corner of each box first, so that any prefix spreads over the room
CORNERS = [c for k in range(4) for c in (top_corners(*b)[k] for b in BOXES)]
EDGES = [  # edge directions alternate between x and y; EDGES[0] does not touch CORNERS[0]
    (c[(k + b) % 4], c[(k + b + 1) % 4])
    for k in range(4)
    for b, c in enumerate(top_corners(*box) for box in BOXES[1:] + BOXES[:1])
]


def make_lines(light, vertices, noise_px, rng, with_sigma=True) -> list[ShadowLine]:
    sigma = pixel_sigma(noise_px)
    out = []
    for v in vertices:
        s = cast_to_room(light, v) + rng.normal(0.0, sigma, 3) * (noise_px > 0)
        out.append(ShadowLine(s, v, sigma_m=sigma if with_sigma and sigma > 0 else None))
    return out


def make_planes(light, edges, noise_px, rng, with_sigma=True) -> list[ShadowPlane]:
    sigma = pixel_sigma(noise_px)
    out = []
    for e0, e1 in edges:
        pts = [cast_to_room(light, e0 + f * (e1 - e0)) for f in (0.25, 0.75)]
        pts = np.asarray(pts) + rng.normal(0.0, sigma, (2, 3)) * (noise_px > 0)
        out.append(
            ShadowPlane(
                np.array([e0, e1]), pts, sigma_m=sigma if with_sigma and sigma > 0 else None
            )
        )
    return out


def mean_error(n_lines, n_planes, noise_px, seeds, loss="huber", light=LIGHT) -> float:
    errors = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        lines = make_lines(light, CORNERS[:n_lines], noise_px, rng)
        planes = make_planes(light, EDGES[:n_planes], noise_px, rng)
        fit = fit_light_position(lines, planes, loss=loss)
        errors.append(np.linalg.norm(fit.position - light))
    return float(np.mean(errors))


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two axes (sign ignored), degrees."""
    c = abs(float(a @ b)) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(min(1.0, c))))


# ----------------------------------------------------------------------------- exact data


@pytest.mark.parametrize("loss", ["linear", "huber", "cauchy"])
@pytest.mark.parametrize("n_lines,n_planes", [(2, 0), (0, 3), (1, 1), (6, 0), (0, 8), (5, 5)])
def test_exact_data_recovers_light(n_lines, n_planes, loss):
    rng = np.random.default_rng(0)
    lines = make_lines(LIGHT, CORNERS[:n_lines], 0.0, rng)
    planes = make_planes(LIGHT, EDGES[:n_planes], 0.0, rng)
    fit = fit_light_position(lines, planes, loss=loss)
    err = np.linalg.norm(fit.position - LIGHT)
    logger.info("exact %d lines %d planes %s: error %.2e m", n_lines, n_planes, loss, err)
    assert err < EXACT_TOL_M
    assert fit.rms_distance_m < EXACT_TOL_M
    assert fit.inlier.all()
    assert fit.residuals_m.shape == (n_lines + n_planes,)
    assert (fit.lines, fit.planes) == (n_lines, n_planes)
    assert np.isfinite(fit.condition_number) and fit.condition_number >= 1.0
    assert not any("not physical" in w for w in fit.warnings)


def test_coplanar_lines_are_fine():
    """All lines in the vertical plane y = LIGHT_y: coplanar, still one intersection."""
    verts = [
        np.array([x, LIGHT[1], z]) for x, z in ((2.4, 0.5), (2.9, 0.8), (0.6, 0.4), (0.9, 1.0))
    ]
    lines = make_lines(LIGHT, verts, 0.0, np.random.default_rng(0))
    fit = fit_light_position(lines)
    assert np.linalg.norm(fit.position - LIGHT) < EXACT_TOL_M
    noisy = make_lines(LIGHT, verts, 1.0, np.random.default_rng(1))
    fit = fit_light_position(noisy)
    err = np.linalg.norm(fit.position - LIGHT)
    logger.info("coplanar lines, 1 px: error %.4f m, cond %.1f", err, fit.condition_number)
    assert err < 5 * np.linalg.norm(fit.std_m)


def test_reversed_lines_fit_but_are_flagged():
    """Vertex and shadow swapped (the light would be behind the vertices): same lines, same
    intersection, and each is flagged as not physical."""
    good = make_lines(LIGHT, CORNERS[:4], 0.0, np.random.default_rng(0))
    swapped = [ShadowLine(c.vertex, c.shadow_point) for c in good]
    fit = fit_light_position(swapped)
    assert np.linalg.norm(fit.position - LIGHT) < EXACT_TOL_M
    flagged = [w for w in fit.warnings if "not physical" in w]
    assert len(flagged) == 4 and "shadow line 0" in flagged[0]
    assert not fit_light_position(good).warnings


def test_plane_with_one_or_three_shadow_points():
    rng = np.random.default_rng(0)
    lines = make_lines(LIGHT, CORNERS[:1], 0.0, rng)
    planes = []
    for e0, e1 in EDGES[:3]:
        fractions = (0.5,) if not planes else (0.1, 0.5, 0.9)
        pts = np.array([cast_to_room(LIGHT, e0 + f * (e1 - e0)) for f in fractions])
        planes.append(ShadowPlane(np.array([e0, e1]), pts))
    fit = fit_light_position(lines, planes)
    assert np.linalg.norm(fit.position - LIGHT) < EXACT_TOL_M


def test_user_weights_and_fixed_scale():
    """A wrong line weighted 1e-8 barely moves the linear fit; weighted 1 it does."""
    lines = make_lines(LIGHT, CORNERS[:5], 0.0, np.random.default_rng(0), with_sigma=False)
    wrong = top_corners(*BOXES[2])[1]
    errs = {}
    for w in (1e-8, 1.0):
        bad = [*lines[:2], ShadowLine(lines[2].shadow_point, wrong, weight=w), *lines[3:]]
        errs[w] = np.linalg.norm(fit_light_position(bad, loss="linear").position - LIGHT)
    logger.info("linear fit, wrong line weighted 1e-8 / 1: errors %.2e / %.3f m", *errs.values())
    assert errs[1e-8] < 1e-6 < 0.1 < errs[1.0]
    noisy = make_lines(LIGHT, CORNERS[:5], 1.0, np.random.default_rng(1))
    fit = fit_light_position(noisy, scale_m=0.02)
    assert fit.scale_m == pytest.approx(0.02)


# ----------------------------------------------------------------------------- noise


def test_error_grows_linearly_with_noise():
    levels = [0.0, 0.5, 1.0, 2.0]
    errs = [mean_error(4, 2, px, range(1000 * i, 1000 * i + 150)) for i, px in enumerate(levels)]
    for px, e in zip(levels, errs, strict=True):
        logger.info(
            "noise %.1f px (sigma %.4f m): mean position error %.4f m", px, pixel_sigma(px), e
        )
    assert errs[0] < EXACT_TOL_M
    assert abs(errs[2] / errs[1] - 2.0) < LINEARITY_TOL
    assert abs(errs[3] / errs[2] - 2.0) < LINEARITY_TOL


def test_more_constraints_smaller_error():
    seeds = range(120)
    line_errs = {n: mean_error(n, 0, 1.0, seeds) for n in (2, 4, 8, 16)}
    plane_errs = {n: mean_error(0, n, 1.0, seeds) for n in (4, 8, 16)}
    logger.info("1 px, lines only: %s", {n: round(e, 4) for n, e in line_errs.items()})
    logger.info("1 px, planes only: %s", {n: round(e, 4) for n, e in plane_errs.items()})
    for errs in (line_errs, plane_errs):
        values = list(errs.values())
        for a, b in zip(values, values[1:], strict=False):
            assert b < MORE_IS_BETTER * a


def test_one_bad_correspondence_among_five():
    """Line 2's shadow corner is paired with the neighbouring corner of its box."""
    noise_px = 1.0
    clean, robust, cauchy, linear, flagged = [], [], [], [], 0
    for seed in range(100):
        lines = make_lines(LIGHT, CORNERS[:5], noise_px, np.random.default_rng(seed))
        clean.append(np.linalg.norm(fit_light_position(lines, loss="linear").position - LIGHT))
        wrong = top_corners(*BOXES[2])[1]  # CORNERS[2] is corner 0 of box 2
        lines[2] = ShadowLine(lines[2].shadow_point, wrong, sigma_m=lines[2].sigma_m)
        fit = fit_light_position(lines, loss="huber")
        robust.append(np.linalg.norm(fit.position - LIGHT))
        flagged += int(not fit.inlier[2] and fit.inlier.sum() == 4)
        cauchy.append(np.linalg.norm(fit_light_position(lines, loss="cauchy").position - LIGHT))
        linear.append(np.linalg.norm(fit_light_position(lines, loss="linear").position - LIGHT))
    c, r, rc, li = (float(np.mean(x)) for x in (clean, robust, cauchy, linear))
    logger.info(
        "one bad line of 5 at 1 px: noise-only %.4f m, huber %.4f m, cauchy %.4f m, "
        "linear %.4f m; bad line flagged in %d/100",
        c,
        r,
        rc,
        li,
        flagged,
    )
    assert r < ROBUST_FACTOR * c
    assert rc < ROBUST_FACTOR * c
    assert li > LINEAR_WORSE * c
    assert flagged >= 95


def test_bad_plane_among_planes_and_lines():
    rng = np.random.default_rng(7)
    lines = make_lines(LIGHT, CORNERS[:3], 1.0, rng)
    planes = make_planes(LIGHT, EDGES[:4], 1.0, rng)
    e = planes[1].edge
    planes[1] = ShadowPlane(
        e + np.array([0.0, 0.0, 0.4]), planes[1].shadow_points, sigma_m=planes[1].sigma_m
    )
    fit = fit_light_position(lines, planes)
    clean = fit_light_position(lines, [p for i, p in enumerate(planes) if i != 1])
    logger.info(
        "bad plane: robust error %.4f m, without it %.4f m",
        np.linalg.norm(fit.position - LIGHT),
        np.linalg.norm(clean.position - LIGHT),
    )
    assert list(fit.inlier) == [True] * 3 + [True, False, True, True]
    assert np.linalg.norm(fit.position - clean.position) < 1e-6
    assert fit.to_json()["outliers"] == {"lines": [], "planes": [1]}


def test_covariance_matches_scatter():
    errors, covs = [], []
    for seed in range(300):
        rng = np.random.default_rng(seed)
        fit = fit_light_position(
            make_lines(LIGHT, CORNERS[:6], 1.0, rng), make_planes(LIGHT, EDGES[:3], 1.0, rng)
        )
        errors.append(fit.position - LIGHT)
        covs.append(fit.covariance)
    errors = np.asarray(errors)
    predicted = np.mean(covs, axis=0)
    lam, axes = np.linalg.eigh(predicted)
    empirical_std = np.std(errors @ axes, axis=0)
    ratio = empirical_std / np.sqrt(lam)
    maha = np.mean(np.einsum("si,ij,sj->s", errors, np.linalg.inv(predicted), errors))
    logger.info(
        "covariance: predicted std %s m, empirical %s m, ratio %s, mean Mahalanobis² %.2f",
        np.round(np.sqrt(lam), 4),
        np.round(empirical_std, 4),
        np.round(ratio, 2),
        maha,
    )
    assert np.all(ratio < COV_FACTOR) and np.all(ratio > 1.0 / COV_FACTOR)
    assert 3.0 / COV_FACTOR**2 < maha < 3.0 * COV_FACTOR**2


def test_covariance_without_sigma_from_residuals():
    """No sigma_m: the covariance comes from the residual variance and still fits the scatter
    within a factor of two along the best- and worst-determined axes."""
    errors, covs = [], []
    for seed in range(300):
        rng = np.random.default_rng(seed)
        fit = fit_light_position(make_lines(LIGHT, CORNERS[:8], 1.0, rng, with_sigma=False))
        errors.append(fit.position - LIGHT)
        covs.append(fit.covariance)
    lam, axes = np.linalg.eigh(np.mean(covs, axis=0))
    ratio = np.std(np.asarray(errors) @ axes, axis=0) / np.sqrt(lam)
    logger.info("no sigma: empirical / predicted std per axis %s", np.round(ratio, 2))
    assert np.all(ratio < COV_FACTOR) and np.all(ratio > 1.0 / COV_FACTOR)


def test_far_light_honest_covariance():
    """A light 30 m up: lines nearly parallel but still determined; the covariance is long
    along the direction to the light and covers the actual errors."""
    far = np.array([1.8, 2.1, 30.0])
    maha, fits = [], []
    for seed in range(60):
        rng = np.random.default_rng(seed)
        fit = fit_light_position(make_lines(far, CORNERS[:12], 0.5, rng))
        d = fit.position - far
        maha.append(float(d @ np.linalg.solve(fit.covariance, d)))
        fits.append(fit)
    lam, axes = np.linalg.eigh(fits[0].covariance)
    toward = far - np.mean(CORNERS[:12], axis=0)
    logger.info(
        "far light: cond %.0f, std along major axis %.2f m, minor %.3f m, major-axis angle to "
        "the light %.1f deg, mean Mahalanobis² %.2f",
        fits[0].condition_number,
        np.sqrt(lam[2]),
        np.sqrt(lam[0]),
        angle_deg(axes[:, 2], toward),
        np.mean(maha),
    )
    assert angle_deg(axes[:, 2], toward) < 5.0
    assert np.sqrt(lam[2]) > 5 * np.sqrt(lam[1])
    assert 3.0 / COV_FACTOR**2 < np.mean(maha) < 3.0 * COV_FACTOR**2


# ----------------------------------------------------------------------------- degenerate


def test_near_parallel_lines_name_the_direction():
    centre = np.array([2.2, 2.0, 0.8])
    verts = [centre + o for o in np.array([[0.004, 0, 0], [0, 0.004, 0], [-0.003, -0.003, 0.002]])]
    lines = make_lines(LIGHT, verts, 0.0, np.random.default_rng(0))
    with pytest.raises(LightFitError) as info:
        fit_light_position(lines)
    err = info.value
    truth = LIGHT - centre
    logger.info("near-parallel: %s", err)
    assert angle_deg(err.direction, truth) < DIRECTION_TOL_DEG
    assert err.condition_number > 1e4
    assert (err.lines, err.planes) == (3, 0)
    assert (
        "direction" in str(err) and "condition number" in str(err) and "3 shadow line" in str(err)
    )


def test_distant_light_is_undetermined_along_its_direction():
    far = np.array([1.8, 2.1, 2000.0])
    lines = make_lines(far, CORNERS[:8], 0.0, np.random.default_rng(0))
    with pytest.raises(LightFitError) as info:
        fit_light_position(lines)
    assert angle_deg(info.value.direction, far - np.mean(CORNERS[:8], axis=0)) < DIRECTION_TOL_DEG


def test_too_few_constraints():
    rng = np.random.default_rng(0)
    line = make_lines(LIGHT, CORNERS[:1], 0.0, rng)
    two_planes = make_planes(LIGHT, EDGES[:2], 0.0, rng)
    with pytest.raises(LightFitError, match="too few") as info:
        fit_light_position(line)
    assert angle_deg(info.value.direction, LIGHT - CORNERS[0]) < 1e-6
    with pytest.raises(LightFitError, match="0 shadow line.*2 shadow plane") as info:
        fit_light_position([], two_planes)
    n0, n1 = (np.cross(p.edge[1] - p.edge[0], p.shadow_points[0] - p.edge[0]) for p in two_planes)
    assert angle_deg(info.value.direction, np.cross(n0, n1)) < 1e-6
    with pytest.raises(LightFitError, match="too few"):
        fit_light_position([], [])


def test_three_planes_through_one_line():
    """Three planes sharing the line through the light along t: t is undetermined."""
    t = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    u = np.cross(t, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    planes = []
    for ang in (0.0, 1.0, 2.2):
        w = np.cos(ang) * u + np.sin(ang) * np.cross(t, u)
        edge = np.array([LIGHT + w + 0.3 * t, LIGHT + w - 0.3 * t])
        planes.append(ShadowPlane(edge, LIGHT + 2.0 * (edge - LIGHT)))
    with pytest.raises(LightFitError) as info:
        fit_light_position([], planes)
    assert angle_deg(info.value.direction, t) < 1e-6


def test_degenerate_primitives_name_the_constraint():
    rng = np.random.default_rng(0)
    lines = make_lines(LIGHT, CORNERS[:3], 0.0, rng)
    planes = make_planes(LIGHT, EDGES[:2], 0.0, rng)
    v = lines[1].vertex
    bad = [lines[0], ShadowLine(v.copy(), v), lines[2]]
    with pytest.raises(LightFitError, match="shadow line 1.*coincide") as info:
        fit_light_position(bad, planes)
    assert info.value.constraint == ("line", 1)
    e = planes[1].edge
    collinear = ShadowPlane(e, np.array([e[0] + 2 * (e[1] - e[0]), e[0] - (e[1] - e[0])]))
    with pytest.raises(LightFitError, match="shadow plane 1.*collinear") as info:
        fit_light_position(lines, [planes[0], collinear])
    assert info.value.constraint == ("plane", 1)
    with pytest.raises(LightFitError, match="shadow plane 0.*coincide"):
        fit_light_position(lines, [ShadowPlane(np.array([e[0], e[0]]), planes[0].shadow_points)])


@pytest.mark.parametrize(
    "line,match",
    [
        (ShadowLine(np.zeros(2), np.ones(3)), "shape"),
        (ShadowLine(np.array([0.0, np.nan, 0.0]), np.ones(3)), "not finite"),
        (ShadowLine(np.zeros(3), np.ones(3), weight=0.0), "weight"),
        (ShadowLine(np.zeros(3), np.ones(3), sigma_m=-1.0), "sigma_m"),
    ],
)
def test_malformed_input(line, match):
    good = make_lines(LIGHT, CORNERS[:2], 0.0, np.random.default_rng(0))
    with pytest.raises(LightFitError, match=f"shadow line 2.*{match}"):
        fit_light_position([*good, line])


def test_bad_options():
    lines = make_lines(LIGHT, CORNERS[:3], 0.0, np.random.default_rng(0))
    with pytest.raises(LightFitError, match="loss"):
        fit_light_position(lines, loss="l1")
    with pytest.raises(LightFitError, match="scale_m"):
        fit_light_position(lines, scale_m=0.0)
    with pytest.raises(LightFitError, match="min_condition"):
        fit_light_position(lines, min_condition=2.0)


# ----------------------------------------------------------------------------- prior, output


def test_prior_fills_an_undetermined_direction():
    """Near-parallel lines at 1 px: the data leave the axis towards the light open, the prior
    (10 cm) sets it; across it the data rule."""
    centre = np.array([2.2, 2.0, 0.8])
    verts = [centre + o for o in np.array([[0.004, 0, 0], [0, 0.004, 0], [-0.003, -0.003, 0.002]])]
    lines = make_lines(LIGHT, verts, 1.0, np.random.default_rng(0))
    prior = PositionPrior(LIGHT + np.array([0.0, 0.0, 0.05]), np.eye(3) * 0.1**2)
    fit = fit_light_position(lines, prior=prior)
    weak = (LIGHT - centre) / np.linalg.norm(LIGHT - centre)
    std_weak = float(np.sqrt(weak @ fit.covariance @ weak))
    std_min = float(np.sqrt(np.linalg.eigvalsh(fit.covariance)[0]))
    err = np.linalg.norm(fit.position - LIGHT)
    logger.info(
        "prior: error %.4f m, std along the weak axis %.3f m, smallest %.4f m",
        err,
        std_weak,
        std_min,
    )
    assert err < 0.3
    assert 0.08 < std_weak <= 0.1 + 1e-9
    assert std_min < 0.05
    assert any("prior" in w for w in fit.warnings)


def test_to_json_and_determinism():
    rng = np.random.default_rng(3)
    lines = make_lines(LIGHT, CORNERS[:16], 1.0, rng)
    planes = make_planes(LIGHT, EDGES[:16], 1.0, rng)  # > MAX_SUBSETS minimal subsets: sampled
    a = fit_light_position(lines, planes, rng=np.random.default_rng(5))
    b = fit_light_position(lines, planes, rng=np.random.default_rng(5))
    assert np.array_equal(a.position, b.position) and np.array_equal(a.covariance, b.covariance)
    assert isinstance(a, LightFit)
    block = json.loads(json.dumps(a.to_json()))
    assert {"rms_distance_m", "condition_number", "lines", "planes"} <= block.keys()
    assert (block["lines"], block["planes"]) == (16, 16)
    assert len(block["residuals_m"]["lines"]) == 16 and len(block["residuals_m"]["planes"]) == 16
    assert np.allclose(block["covariance_m2"], a.covariance)
    assert np.linalg.norm(a.position - LIGHT) < 5 * np.linalg.norm(a.std_m)


# ----------------------------------------------------------------------------- example room


def quat_to_rotation(w: float, x: float, y: float, z: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


EXAMPLE_BOX = (np.array([2.0, 2.4, 0.0]), np.array([2.5, 2.9, 0.5]))


def cast_example(origin: np.ndarray, direction: np.ndarray, floor_only: bool) -> np.ndarray:
    """First hit of a ray with the example room's axis-aligned planes (room and box faces),
    or with the floor z = 0 alone (the surface the box's shadow falls on)."""
    lo, hi = EXAMPLE_BOX
    faces = [(a, v, np.zeros(3), ROOM_MAX) for a, v in ROOM_PLANES]
    faces += [(a, v, lo, hi) for a in range(3) for v in (lo[a], hi[a])]
    faces = faces[:1] if floor_only else faces
    best = np.inf
    for axis, value, bmin, bmax in faces:
        if abs(direction[axis]) < 1e-12:
            continue
        t = (value - origin[axis]) / direction[axis]
        hit = origin + t * direction
        if t > 1e-9 and np.all(hit >= bmin - 1e-9) and np.all(hit <= bmax + 1e-9):
            best = min(best, t)
    return origin + best * direction


def example_camera(example_room):
    """(cam_from_world (3, 3), t (3,), fx, fy, cx, cy) of view0 from the COLMAP text model."""
    cams = example_room / "bundle" / "cameras"
    rows = [
        ln.split() for ln in (cams / "cameras.txt").read_text().splitlines() if ln[:1].isdigit()
    ]
    assert rows[0][1] == "PINHOLE"
    fx, fy, cx, cy = map(float, rows[0][4:8])
    rows = [ln.split() for ln in (cams / "images.txt").read_text().splitlines() if ln[:1].isdigit()]
    return (
        quat_to_rotation(*map(float, rows[0][1:5])),
        np.array(rows[0][5:8], float),
        fx,
        fy,
        cx,
        cy,
    )


def example_constraints(light_json, camera, sigma_px, noise_px=0.0, rng=None, truth=None):
    """Shadow lines and planes of the bundle, pixels cast onto the floor z = 0.

    sigma_m = sigma_px x depth / fx, isotropic (the floor seen at grazing incidence stretches
    it along the view by 1 / cos(incidence) ~ 2.5: anisotropy the fit does not model).
    With ``truth``, the pixels are replaced by the projections of the true shadow points
    (plus ``noise_px`` Gaussian noise from ``rng``): a Monte Carlo of the same annotations.
    """
    R, t, fx, fy, cx, cy = camera
    centre = -R.T @ t

    def project(X):
        q = R @ X + t
        return np.array([fx * q[0] / q[2] + cx, fy * q[1] / q[2] + cy])

    def on_floor(v):  # the true shadow of vertex v on the floor
        return truth + (v - truth) * truth[2] / (truth[2] - v[2])

    def cast(uv):
        ray = R.T @ np.array([(uv[0] - cx) / fx, (uv[1] - cy) / fy, 1.0])
        point = cast_example(centre, ray, floor_only=True)
        return point, sigma_px * float((R @ point + t)[2]) / fx

    def pixel(uv, exact):
        return uv if truth is None else exact + rng.normal(0.0, noise_px, 2)

    lines, planes = [], []
    for entry in light_json["shadow_lines"]:
        v = np.array(entry["vertex"])
        point, sigma = cast(
            pixel(entry["shadow_pixel"], project(on_floor(v)) if truth is not None else None)
        )
        lines.append(ShadowLine(point, v, sigma_m=sigma))
    for entry in light_json["shadow_planes"]:
        edge = np.array(entry["edge"])
        exact = (
            [project(on_floor(edge[0] + f * (edge[1] - edge[0]))) for f in (0.0, 0.5)]
            if truth is not None
            else [None, None]
        )
        hits = [cast(pixel(uv, ex)) for uv, ex in zip(entry["shadow_pixels"], exact, strict=True)]
        points, sigmas = np.array([h[0] for h in hits]), [h[1] for h in hits]
        planes.append(ShadowPlane(edge, points, sigma_m=float(np.mean(sigmas))))
    return lines, planes


def test_example_room(example_room):
    """The bundle's 3 lines and 2 planes (0.5 px annotation noise), cast onto the floor.

    Found while writing this test: (1) the shadow corners of lines 1 and 2 and the shadow
    edge of plane 1 are hidden behind the box in view0 (their pixels show the box's faces), so
    casting to the first surface meets the box: the floor is cast here instead. (2) All five
    constraints come from one 0.5 m box with short shadows: the lever arm (light to vertex /
    vertex to shadow ~ 4) and the grazing floor amplify 0.5 px to ~0.15 m RMS at the light
    (Monte Carlo below), so the 2 cm target is out of reach of these annotations; the test
    checks that the fit is as good as its own covariance says.
    """
    scene = json.loads((example_room / "bundle" / "scene.json").read_text())
    truth = np.array(json.loads((example_room / "truth.json").read_text())["light_position"])
    camera = example_camera(example_room)
    noise_px = 0.5  # the bundle's annotation noise (data README)
    lines, planes = example_constraints(scene["light"], camera, noise_px)
    for loss in ("linear", "huber", "cauchy"):
        fit = fit_light_position(lines, planes, loss=loss)
        d = fit.position - truth
        maha2 = float(d @ np.linalg.solve(fit.covariance, d))
        logger.info(
            "example room (%s): position %s, error %.4f m, std %s m, Mahalanobis² %.2f, "
            "cond %.1f, rms %.4f m, inliers %s",
            loss,
            np.round(fit.position, 4),
            np.linalg.norm(d),
            np.round(fit.std_m, 4),
            maha2,
            fit.condition_number,
            fit.rms_distance_m,
            fit.inlier.astype(int).tolist(),
        )
        assert maha2 < CHI2_3_999
        assert fit.inlier.all() and not fit.warnings

    # Monte Carlo of the same annotations: exact at 0 px; at 0.5 px as scattered as predicted
    rng = np.random.default_rng(0)
    exact = fit_light_position(
        *example_constraints(scene["light"], camera, noise_px, 0.0, rng, truth)
    )
    assert np.linalg.norm(exact.position - truth) < EXACT_TOL_M
    errors, stds = [], []
    for _ in range(200):
        fit = fit_light_position(
            *example_constraints(scene["light"], camera, noise_px, noise_px, rng, truth)
        )
        errors.append(fit.position - truth)
        stds.append(np.sqrt(np.trace(fit.covariance)))
    rms = float(np.sqrt(np.mean(np.sum(np.square(errors), axis=1))))
    logger.info(
        "example room Monte Carlo at %.1f px: RMS error %.3f m, median %.3f m, predicted %.3f m",
        noise_px,
        rms,
        np.median(np.linalg.norm(errors, axis=1)),
        np.sqrt(np.mean(np.square(stds))),
    )
    assert 1 / COV_FACTOR < rms / np.sqrt(np.mean(np.square(stds))) < COV_FACTOR


# ---------------------------------------------------------------------------------------------
# The maximum-likelihood fit in the image (stages.light_image_fit)

IMAGE_NOISE_PX = 0.5
IMAGE_DRAWS = 150
IMAGE_BOX = (np.array([2.0, 2.4, 0.0]), np.array([2.5, 2.9, 0.5]))
IMAGE_LIGHT = np.array([1.2, 2.1, 2.45])
MAHAL_RANGE = (2.0, 3.6)
"""Mean squared Mahalanobis error of the image fit over the draws: 3 for an honest
covariance, less by the s0² >= 1 floor (9 dof), ±0.4 of Monte Carlo spread."""


def image_camera():
    """A 320 x 240 pinhole at (0.5, 0.3, 1.4) looking at the box (as in the example room)."""
    from relight.core.cameras import ViewCamera

    centre, target = np.array([0.5, 0.3, 1.4]), np.array([2.2, 2.6, 0.3])
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return ViewCamera("v", "PINHOLE", 320, 240, np.array([251.0, 251.0, 160.0, 120.0]), R,
                      -R @ centre)  # fmt: skip


def floor_shadow(light: np.ndarray, through: np.ndarray) -> np.ndarray:
    return light + (through - light) * light[2] / (light[2] - through[2])


def image_annotations(cam, noise_px: float, rng):
    """Shadow corners of the box's four top corners and shadow edges of two top edges (two
    pixels each) on the floor, as (ImageShadowLine list, ImageShadowPlane list) and as the
    3D constraints the stage makes of the same pixels (sigma: noise × depth / f / cos)."""
    from relight.light.image_fit import ImageShadowLine, ImageShadowPlane

    lo, hi = IMAGE_BOX
    top = [np.array([x, y, hi[2]]) for x, y in ((lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]),
                                                 (lo[0], hi[1]))]  # fmt: skip
    up = np.array([0.0, 0.0, 1.0])

    def observe(point):
        px = cam.project(point[None])[0][0] + rng.normal(0.0, noise_px, 2) * (noise_px > 0)
        o, d = cam.pixel_rays(px[None])
        hit = o[0] - d[0] * o[0][2] / d[0][2]
        sigma = noise_px * np.linalg.norm(hit - o[0]) / 251.0 / abs(d[0][2])
        return px, hit, sigma

    img_lines, img_planes, lines, planes = [], [], [], []
    for v in top:
        px, hit, sigma = observe(floor_shadow(IMAGE_LIGHT, v))
        img_lines.append(ImageShadowLine(cam, px, v, np.zeros(3), up))
        lines.append(ShadowLine(shadow_point=hit, vertex=v, sigma_m=max(sigma, 1e-6)))
    for a, b in ((top[1], top[2]), (top[2], top[3])):
        obs = [observe(floor_shadow(IMAGE_LIGHT, a + f * (b - a))) for f in (0.25, 0.75)]
        pixels, hits = np.array([o[0] for o in obs]), np.array([o[1] for o in obs])
        img_planes.append(ImageShadowPlane(cam, pixels, np.array([a, b]), np.zeros((2, 3)),
                                           np.tile(up, (2, 1))))  # fmt: skip
        sigma = max(max(o[2] for o in obs), 1e-6)
        planes.append(ShadowPlane(edge=np.array([a, b]), shadow_points=hits, sigma_m=sigma))
    return img_lines, img_planes, lines, planes


def test_image_fit_is_exact_without_noise():
    from relight.light.image_fit import fit_in_image

    cam = image_camera()
    lines, planes, _, _ = image_annotations(cam, 0.0, np.random.default_rng(0))
    fit = fit_in_image(lines, planes, IMAGE_NOISE_PX, IMAGE_LIGHT + [0.2, -0.1, 0.15])
    assert fit.converged
    assert np.linalg.norm(fit.position - IMAGE_LIGHT) < 1e-6
    assert fit.rms_px < 1e-6 and fit.s0_sq == 1.0 and fit.dof == 2 * 4 + 4 - 3
    assert np.all(np.linalg.eigvalsh(fit.covariance) > 0)
    assert json.loads(json.dumps(fit.to_json()))["dof"] == fit.dof


def test_image_fit_beats_the_3d_fit_and_its_covariance_is_honest():
    # Both fits of the same noisy pixels; the image fit weighs each pixel by its sensitivity
    from relight.light.image_fit import fit_in_image

    cam, rng = image_camera(), np.random.default_rng(5)
    err_3d, err_img, mahal = [], [], []
    for _ in range(IMAGE_DRAWS):
        img_lines, img_planes, lines, planes = image_annotations(cam, IMAGE_NOISE_PX, rng)
        fit3 = fit_light_position(lines, planes, loss="linear")
        fit = fit_in_image(img_lines, img_planes, IMAGE_NOISE_PX, fit3.position)
        d = fit.position - IMAGE_LIGHT
        err_3d.append(np.linalg.norm(fit3.position - IMAGE_LIGHT))
        err_img.append(np.linalg.norm(d))
        mahal.append(float(d @ np.linalg.solve(fit.covariance, d)))
    rms_3d, rms_img = (float(np.sqrt(np.mean(np.square(e)))) for e in (err_3d, err_img))
    logger.info("image fit: RMS %.4f m (3D fit %.4f m), mean Mahalanobis² %.2f",
                rms_img, rms_3d, np.mean(mahal))  # fmt: skip
    assert rms_img < 0.95 * rms_3d
    assert MAHAL_RANGE[0] < float(np.mean(mahal)) < MAHAL_RANGE[1]


def test_image_fit_bad_input_is_a_clear_error():
    from relight.light.image_fit import ImageFitError, fit_in_image

    cam = image_camera()
    lines, planes, _, _ = image_annotations(cam, 0.0, np.random.default_rng(0))
    with pytest.raises(ImageFitError, match="at least 3"):
        fit_in_image(lines[:1], [], IMAGE_NOISE_PX, IMAGE_LIGHT)
    with pytest.raises(ImageFitError, match="noise_px"):
        fit_in_image(lines, planes, 0.0, IMAGE_LIGHT)
    with pytest.raises(ImageFitError, match="start"):
        fit_in_image(lines, planes, IMAGE_NOISE_PX, [1.0, np.nan, 2.0])
    # A light at the height of the box top: the rays through the top corners never reach
    # the floor
    with pytest.raises(ImageFitError, match="undefined at the start"):
        fit_in_image(lines, planes, IMAGE_NOISE_PX, [1.2, 2.1, 0.5])
    # Two shadow corners of one vertex: the light is free along the line through it
    with pytest.raises(ImageFitError, match="do not determine"):
        fit_in_image([lines[0], lines[0]], [], IMAGE_NOISE_PX, IMAGE_LIGHT)


def test_image_fit_names_a_wrong_annotation():
    from relight.light.image_fit import ImageShadowLine, fit_in_image

    cam = image_camera()
    lines, planes, _, _ = image_annotations(cam, 0.0, np.random.default_rng(0))
    bad = lines[2]
    lines[2] = ImageShadowLine(cam, bad.pixel + [4.0, -3.0], bad.vertex, bad.surface_point,
                               bad.surface_normal)  # fmt: skip
    fit = fit_in_image(lines, planes, IMAGE_NOISE_PX, IMAGE_LIGHT)
    assert fit.s0_sq > 1.0  # the misfit widens the covariance
    assert any("line 2" in w for w in fit.warnings), fit.warnings
