"""The recovered light's photometric files (``light.ies``, ``light.ldt``) as lighting software
reads them: loaded with independent readers (PyPI ``eulumdat-ies`` for IES, ``eulumdat-py``
for EULUMDAT), the flux they give times the photographs' scale written in the file equals the
goniometric's within 0.5 %, they say that the photometry is relative (the bundle has no
calibration key), and their symmetry is what the goniometric table is."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from relight.core.artifacts.light import write_photometric_files
from relight.core.goniometric import Goniometric
from relight.core.photometry_ies import read_ies

PHOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "photometry"
FLUX_RTOL = 0.005  # the 0.5 %


def asymmetric_fitted_gonio() -> Goniometric:
    """An RGB light, brighter towards +x than -x and tilted (no symmetry), in photo units."""
    g, p = np.linspace(0, 180, 73), np.arange(0, 360, 5.0)
    gg, pp = np.meshgrid(g, p, indexing="ij")
    f = np.clip((100 - gg) / 60, 0, 1) * (
        1 + 0.6 * np.sin(np.radians(gg)) * np.cos(np.radians(pp - 30))
    )
    nearest = np.where(gg < 80, 1.0, 25.0)
    return Goniometric.from_table(
        g, p, 0.02 * f[:, :, None] * np.array([0.9, 1.0, 1.2]), nearest_sample_deg=nearest,
        coverage_deg=10.0,
    )  # fmt: skip


def vendor_gonio() -> Goniometric:
    """A real asymmetric luminaire (RAB 3.IES, full 0..360 table) as a goniometric."""
    return read_ies(PHOT / "ies_rab_echowuzangye" / "3.IES").to_goniometric(units_per_candela=1e-3)


def fine_flux(gamma_deg, c_deg, cand_c_by_g) -> float:
    """Flux of a C x gamma candela table (C in [0, 360)): the bilinear interpolant resampled
    on a fine grid, midpoint rule in (cos gamma, C); zero beyond the last gamma."""
    g, c = np.asarray(gamma_deg, float), np.asarray(c_deg, float)
    table = np.asarray(cand_c_by_g, float)
    if c.size == 1:
        c, table = np.array([0.0, 360.0]), np.vstack([table, table])
    else:
        c, table = np.concatenate([c, [360.0]]), np.vstack([table, table[:1]])
    interp = RegularGridInterpolator((c, g), table)
    mu_edges = np.linspace(-1.0, 1.0, 2001)  # mu = -cos(gamma): gamma 0 at mu = -1
    mu = 0.5 * (mu_edges[1:] + mu_edges[:-1])
    gm = np.degrees(np.arccos(-mu))
    cm = (np.arange(720) + 0.5) * 0.5
    cc, gg = np.meshgrid(cm, gm, indexing="ij")
    inside = gg <= g[-1]
    vals = np.zeros(cc.shape)
    vals[inside] = interp(np.stack([cc[inside], gg[inside]], axis=1))
    return float(vals.sum() * (2.0 / mu.size) * np.radians(0.5))


@pytest.mark.parametrize("make", [asymmetric_fitted_gonio, vendor_gonio], ids=["fitted", "vendor"])
def test_files_load_in_independent_readers_with_the_same_flux(tmp_path, shared_data, make):
    eulumdat_ies = pytest.importorskip("eulumdat_ies", reason="eulumdat-ies not installed")
    pyldt = pytest.importorskip("pyldt", reason="eulumdat-py not installed")
    gonio = make()
    write_photometric_files(tmp_path, gonio)
    ours = float(gonio.luminous_flux().value)
    text = (tmp_path / "light.ies").read_text()
    assert "[_RELIGHT_PHOTOMETRY] relative" in text and "[OTHER] relative photometry" in text
    units = float(text.split("[_RELIGHT_UNITS] ")[1].split()[0])

    # IES: lamp lumens 1000 (relative), candela per 1000 lm; C 0..360 as the table is
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # lumens -1 would warn: must not happen
        ies = eulumdat_ies.ies_to_ldt(tmp_path / "light.ies")
    assert ies.header.lamp_flux == [1000.0]
    assert ies.header.c_angles[0] == 0 and ies.header.c_angles[-1] > 270  # full, not folded
    flux_ies = fine_flux(ies.header.g_angles, ies.header.c_angles, ies.intensities)
    assert abs(flux_ies - 1000.0) < FLUX_RTOL * 1000.0
    assert abs(flux_ies * units - ours) < FLUX_RTOL * ours, (flux_ies * units, ours)

    # EULUMDAT: Isym 0 (no symmetry claimed), cd/klm of a 1000 lm relative lamp set
    ldt = pyldt.LdtReader.read(tmp_path / "light.ldt")
    h = ldt.header
    assert h.isym == 0 and h.mc == len(h.c_angles) == gonio.phi_deg.size
    assert h.lamp_types[0].startswith("relative") and h.num_lamps[0] > 0
    ldt_units = float(h.date_user.split(": ")[1].split()[0])
    cd = np.asarray(ldt.intensities) * h.conv_factor * h.lamp_flux[0] / 1000.0
    flux_ldt = fine_flux(h.g_angles, h.c_angles, cd)
    assert abs(flux_ldt * ldt_units - ours) < FLUX_RTOL * ours, (flux_ldt * ldt_units, ours)
    assert ldt_units == pytest.approx(units, rel=1e-9)


def test_rotational_table_is_written_as_such(tmp_path):
    g = np.linspace(0, 180, 37)
    gonio = Goniometric.from_table(g, [0.0], np.cos(np.radians(g / 2))[:, None] ** 2)
    write_photometric_files(tmp_path, gonio)
    pyldt = pytest.importorskip("pyldt", reason="eulumdat-py not installed")
    assert pyldt.LdtReader.read(tmp_path / "light.ldt").header.isym == 1
    back = read_ies(tmp_path / "light.ies")
    assert back.symmetry == "rotational" and back.declared_lumens == 1000.0
    # Our own reader gives the photographs' intensities back from the relative file
    np.testing.assert_allclose(back.to_goniometric().rgb, gonio.rgb, rtol=1e-8, atol=1e-12)


def test_calibrated_photographs_give_absolute_files(tmp_path):
    gonio = vendor_gonio()
    write_photometric_files(tmp_path, gonio, candela_per_unit=1e3)
    back = read_ies(tmp_path / "light.ies")
    assert back.declared_lumens is None  # lumens -1: absolute photometry
    assert back.luminous_flux().value == pytest.approx(
        1e3 * float(gonio.luminous_flux().value), rel=1e-9
    )
    assert "-1\n" in (tmp_path / "light.ldt").read_text().replace("\r\n", "\n")
