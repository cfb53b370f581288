"""Goniometric light: closed-form fluxes, frame mapping, continuity, fitting from samples."""

from __future__ import annotations

import numpy as np
import pytest

from relight.core.goniometric import (
    Goniometric,
    GoniometricError,
    angles_from_dir,
    dir_from_angles,
)
from relight.core.goniometric_fit import beam_aligned_luminaire_from_world, fit_samples

EXACT = 1e-12  # relative: sums of a few hundred float64 terms
CONTINUITY = 1e-6  # relative: values just either side of the seam / at the poles (the brief's)
SPOT_AWAY = 0.025  # of peak: fit error farther than 2 bandwidths from the spot's kinks
SPOT_ANY = 0.08  # of peak: fit error anywhere covered (the kinks are smoothed by the kernel)

BEAM_DEG, CUTOFF_DEG, SPOT_RGB = 35.0, 70.0, np.array([9.0, 10.0, 11.0])  # example-room truth


def grid(step: float) -> tuple[np.ndarray, np.ndarray]:
    return np.linspace(0, 180, int(180 / step) + 1), np.arange(0, 360, step)


def table_of(fn, gamma, phi) -> np.ndarray:
    gg, pp = np.meshgrid(gamma, phi, indexing="ij")
    return fn(dir_from_angles(gg, pp).reshape(-1, 3)).reshape(gamma.size, phi.size, 3)


def smooth(d: np.ndarray) -> np.ndarray:
    """A smooth, asymmetric, positive RGB function of direction."""
    base = 2.0 + 0.6 * d[:, 0] - 0.4 * d[:, 1] + 0.5 * d[:, 2] ** 2 + 0.3 * d[:, 0] * d[:, 1]
    return base[:, None] * np.array([1.0, 0.8, 1.2])


def spot(d: np.ndarray) -> np.ndarray:
    """Mitsuba's spot about nadir (-z): 1 inside BEAM_DEG, linear in angle to 0 at CUTOFF_DEG."""
    ang = np.degrees(np.arccos(np.clip(-d[:, 2], -1, 1)))
    return np.clip((CUTOFF_DEG - ang) / (CUTOFF_DEG - BEAM_DEG), 0, 1)[:, None] * SPOT_RGB


def spot_flux() -> np.ndarray:
    """Closed form: 2 pi [ int_0^b sin + int_b^c (c - t)/(c - b) sin ] per channel."""
    b, c = np.radians(BEAM_DEG), np.radians(CUTOFF_DEG)
    ramp = np.cos(b) - (np.sin(c) - np.sin(b)) / (c - b)  # int_b^c (c - t) sin t dt / (c - b)
    return 2 * np.pi * ((1 - np.cos(b)) + ramp) * SPOT_RGB


# --- closed forms ---------------------------------------------------------------------------


def test_isotropic_flux_is_4pi_i():
    g, p = grid(5.0)
    intensity = np.array([1.0, 2.5, 4.0])
    gon = Goniometric.from_table(g, p, np.ones((g.size, p.size, 1)) * intensity)
    flux = gon.flux()
    np.testing.assert_allclose(flux.value, 4 * np.pi * intensity, rtol=EXACT)
    assert np.all(flux.quadrature_error < EXACT * flux.value)


def test_cosine_lobe_flux_is_pi_i():
    g, p = grid(1.0)
    lobe = np.clip(np.cos(np.radians(g)), 0, None)[:, None, None] * np.ones((1, p.size, 3)) * 3.0
    flux = Goniometric.from_table(g, p, lobe).flux()
    err = np.abs(flux.value - np.pi * 3.0)
    assert np.all(err < 1e-4 * np.pi * 3.0)  # bilinear in gamma: O(step^2) = 1e-4 at 1 degree
    # The reported quadrature error is of the size of the real one
    assert np.all(flux.quadrature_error > 0.2 * err) and np.all(flux.quadrature_error < 5 * err)


def test_spot_flux_matches_closed_form():
    g, p = grid(0.5)
    flux = Goniometric.from_table(g, p, table_of(spot, g, p)).flux()
    np.testing.assert_allclose(flux.value, spot_flux(), rtol=1e-4)


# --- frame and interpolation ------------------------------------------------------------------


def test_type_c_frame_mapping():
    d = dir_from_angles(np.array([0.0, 90.0, 90.0, 180.0, 90.0]), np.array([37, 0, 90, 5, 270]))
    expected = [[0, 0, -1], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, -1, 0]]
    np.testing.assert_allclose(d, expected, atol=1e-15)
    rng = np.random.default_rng(1)
    v = rng.normal(size=(200, 3))
    gamma, phi = angles_from_dir(v)
    np.testing.assert_allclose(
        dir_from_angles(gamma, phi), v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-12
    )
    assert gamma.min() >= 0 and gamma.max() <= 180 and phi.min() >= 0 and phi.max() < 360


def test_interpolation_reproduces_nodes_and_linear_in_angle():
    g, p = grid(10.0)
    rng = np.random.default_rng(2)
    tab = rng.uniform(1, 2, size=(g.size, p.size, 3))
    tab[0] = tab[0, 0]
    tab[-1] = tab[-1, 0]
    gon = Goniometric.from_table(g, p, tab)
    gg, pp = np.meshgrid(g[3:6], p[4:7], indexing="ij")
    out = gon.intensity(dir_from_angles(gg.ravel(), pp.ravel()))
    np.testing.assert_allclose(out, tab[3:6, 4:7].reshape(-1, 3), rtol=EXACT)
    mid = gon.intensity(dir_from_angles(np.array([35.0]), np.array([45.0])))[0]
    np.testing.assert_allclose(mid, tab[3:5, 4:6].mean(axis=(0, 1)), rtol=EXACT)


def test_continuity_across_seam_and_poles():
    g, p = grid(2.5)
    gon = Goniometric.from_table(g, p[3:], table_of(smooth, g, p[3:]))  # phi grid 7.5..357.5
    eps = 1e-9
    gammas = np.array([1.0, 30.0, 90.0, 150.0, 179.0])
    below = gon.intensity(dir_from_angles(gammas, np.full(5, 360.0 - eps)))
    above = gon.intensity(dir_from_angles(gammas, np.full(5, eps)))
    np.testing.assert_allclose(below, above, rtol=CONTINUITY)
    phis = np.linspace(0, 360, 97)
    for pole in (0.0, 180.0):
        near = np.full(phis.size, abs(pole - 1e-7))
        ring = gon.intensity(dir_from_angles(near, phis))
        at = gon.intensity(dir_from_angles(np.array([pole]), np.array([0.0])))
        np.testing.assert_allclose(ring, np.broadcast_to(at, ring.shape), rtol=CONTINUITY)


def test_pole_rows_made_single_valued():
    g, p = grid(30.0)
    tab = np.ones((g.size, p.size, 3))
    tab[0, :, :] = np.linspace(1.0, 1.2, p.size)[:, None]
    gon = Goniometric.from_table(g, p, tab)
    assert gon.pole_spread > 0.05
    np.testing.assert_allclose(gon.rgb[0], np.broadcast_to(tab[0].mean(axis=0), (p.size, 3)))


def test_rotational_single_plane_ignores_phi():
    g = np.linspace(0, 180, 19)
    gon = Goniometric.from_table(g, [0.0], (1 + np.cos(np.radians(g)))[:, None])
    phis = np.array([0.0, 77.0, 200.0, 359.0])
    out = gon.intensity(dir_from_angles(np.full(4, 40.0), phis))
    np.testing.assert_allclose(out, np.broadcast_to(out[0], out.shape), rtol=EXACT)


def test_trailing_360_plane_is_dropped():
    g, p = grid(45.0)
    tab = np.ones((g.size, p.size + 1, 3))
    gon = Goniometric.from_table(g, np.append(p, 360.0), tab)
    assert gon.phi_deg.size == p.size


@pytest.mark.parametrize(
    "gamma, phi, table, match",
    [
        (np.linspace(0, 90, 10), [0.0], np.ones((10, 1, 3)), "0 to 180"),
        (np.linspace(0, 180, 10), [0.0, 90.0], np.ones((10, 3, 3)), "shape"),
        (np.linspace(0, 180, 10), [0.0], -np.ones((10, 1, 3)), "non-negative"),
        (np.linspace(0, 180, 10), [0.0], np.full((10, 1, 3), np.nan), "finite"),
        (np.linspace(0, 180, 10), [90.0, 0.0], np.ones((10, 2, 3)), "ascending"),
    ],
)
def test_from_table_rejects_bad_tables(gamma, phi, table, match):
    with pytest.raises(GoniometricError, match=match):
        Goniometric.from_table(gamma, phi, table)


# --- world frame --------------------------------------------------------------------------------


def test_beam_aligned_luminaire_from_world_and_intensity_world():
    rng = np.random.default_rng(3)
    axis = np.array([0.27387874606635865, 0.07825107030467397, -0.9585756112322554])
    d = axis + 0.3 * rng.normal(size=(500, 3))
    r = beam_aligned_luminaire_from_world(d)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    mean = (d / np.linalg.norm(d, axis=1, keepdims=True)).mean(axis=0)
    np.testing.assert_allclose(-r[2], mean / np.linalg.norm(mean), atol=1e-12)
    g, p = grid(2.5)
    gon = Goniometric.from_table(g, p, table_of(smooth, g, p))
    # The beam axis in world is nadir in the luminaire frame
    out = gon.intensity_world(-r[2][None], r)
    np.testing.assert_allclose(out, gon.intensity(np.array([[0.0, 0.0, -1.0]])), rtol=EXACT)
    w = rng.normal(size=(50, 3))
    np.testing.assert_allclose(gon.intensity_world(w, r), gon.intensity(w @ r.T), rtol=EXACT)
    with pytest.raises(GoniometricError, match="rotation"):
        gon.intensity_world(w, np.diag([1.0, 1.0, -1.0]))


def test_beam_aligned_luminaire_from_world_rejects_no_axis():
    k = np.arange(2000) + 0.5  # Fibonacci sphere: directions all round, no mean direction
    z = 1 - 2 * k / 2000
    t = np.pi * (1 + 5**0.5) * k
    d = np.stack([np.sqrt(1 - z**2) * np.cos(t), np.sqrt(1 - z**2) * np.sin(t), z], axis=1)
    with pytest.raises(GoniometricError, match="no dominant axis"):
        beam_aligned_luminaire_from_world(d)


# --- fitting from scattered samples -------------------------------------------------------------


def spot_samples(n: int, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Directions uniform on the cap within ``max_deg`` of nadir."""
    cz = rng.uniform(np.cos(np.radians(max_deg)), 1, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    s = np.sqrt(1 - cz**2)
    return np.stack([s * np.cos(ph), s * np.sin(ph), -cz], axis=1)


def test_fit_samples_recovers_spot_where_sampled():
    rng = np.random.default_rng(4)
    d = spot_samples(1500, 80.0, rng)
    gon = fit_samples(d, spot(d))
    truth = table_of(spot, gon.gamma_deg, gon.phi_deg)
    err = np.abs(gon.rgb - truth).max(axis=2) / SPOT_RGB.max()
    gg = np.broadcast_to(gon.gamma_deg[:, None], err.shape)
    cov = gon.covered
    h = gon.fit.bandwidth_deg
    away = cov & (np.abs(gg - BEAM_DEG) > 2 * h) & (np.abs(gg - CUTOFF_DEG) > 2 * h)
    assert cov[gg <= 75].mean() > 0.97  # the sampled cap is covered (random holes aside)
    assert not cov[gg >= 100].any()  # nothing beyond it claims to be
    assert err[away].max() < SPOT_AWAY
    assert err[cov].max() < SPOT_ANY
    assert np.percentile(err[cov], 95) < 0.03 and np.median(err[cov]) < 0.002
    assert gon.fit.rms_relative < 0.02 and gon.fit.n_samples == 1500
    # Outside the samples: finite, bounded by them, here zero like the nearest samples
    assert np.all(np.isfinite(gon.rgb)) and gon.rgb.max() <= spot(d).max() + 1e-12
    assert gon.rgb[gg >= 100].max() < 1e-6
    np.testing.assert_allclose(gon.flux().value, spot_flux(), rtol=0.02)
    assert 0.8 * 2 * np.pi * (1 - np.cos(np.radians(80))) < gon.fit.covered_solid_angle_sr


def test_fit_samples_fill_is_smooth_and_bounded_across_a_gap():
    rng = np.random.default_rng(5)
    d = spot_samples(800, 60.0, rng)
    d = d[np.abs(np.degrees(np.arctan2(d[:, 1], d[:, 0]))) > 30]  # a 60-degree wedge unsampled
    y = smooth(d)
    gon = fit_samples(d, y)
    wedge = (np.abs(((gon.phi_deg + 180) % 360) - 180) < 20)[None, :] & (
        (gon.gamma_deg > 20) & (gon.gamma_deg < 55)
    )[:, None]
    assert not gon.covered[wedge].any()
    assert np.all(np.isfinite(gon.rgb))
    assert gon.rgb[wedge].min() >= y.min() - 1e-12 and gon.rgb[wedge].max() <= y.max() + 1e-12


def test_fit_samples_is_exact_for_linear_intensity():
    rng = np.random.default_rng(6)
    d = spot_samples(2000, 90.0, rng)
    lin = (2.0 + d[:, :1] + 0.5 * d[:, 1:2]) * np.ones((1, 3))
    gon = fit_samples(d, lin, grid=5.0)
    truth = table_of(
        lambda v: (2.0 + v[:, :1] + 0.5 * v[:, 1:2]) * np.ones((1, 3)), gon.gamma_deg, gon.phi_deg
    )
    inner = gon.covered & (gon.gamma_deg <= 80)[:, None]
    # locally linear regression is exact for linear data up to the tangent-plane curvature
    assert np.abs(gon.rgb - truth)[inner].max() < 0.01


@pytest.mark.parametrize(
    "dirs, rgb, weights, match",
    [
        (np.eye(3)[:2], np.ones((2, 3)), None, "at least 3"),
        (np.eye(3), np.full((3, 3), np.nan), None, "finite"),
        (np.zeros((3, 3)), np.ones((3, 3)), None, "zero"),
        (np.eye(3), np.ones((3, 3)), np.array([1.0, 0.0, 1.0]), "positive"),
    ],
)
def test_fit_samples_rejects_bad_input(dirs, rgb, weights, match):
    with pytest.raises(GoniometricError, match=match):
        fit_samples(dirs, rgb, weights=weights)
