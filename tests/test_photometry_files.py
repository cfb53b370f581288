"""IES LM-63 and EULUMDAT: vendor files, malformed files, round trips, another tool's reader."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from relight.core.goniometric import Goniometric, dir_from_angles
from relight.core.photometry import PhotometricTable
from relight.core.photometry_ies import IESFormatError, parse_ies, read_ies, write_ies
from relight.core.photometry_ldt import LDTFormatError, parse_ldt, read_ldt, write_ldt

PHOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "photometry"
LUMENS_TOL = 0.005  # relative: the brief's 0.5 % against the listed reference lumens
LDT_LUMENS_TOL = 0.01  # relative: table lumens vs lamp flux x LOR of real LDT files
EXACT = 1e-12

# ies_summary.md, "lumen(linear)" column
RAB_LUMENS = {
    "1.IES": 9217.18,
    "2.IES": 5834.2,
    "3.IES": 13359.57,
    "4.IES": 5821.76,
    "5.IES": 753.8,
    "6.IES": 9230.16,
    "7.IES": 531.98,
    "8.IES": 828.32,
}
# Real EULUMDAT files whose lamp flux x LORL is given (projector.ldt and the wiki-* / ACME
# files are left out: their declared LORL disagrees with their own table by 2 % or more)
REAL_LDT = [
    *(p.name for p in sorted((PHOT / "eulumdat_rs_holg" / "ldt").glob("4058075*.ldt"))),
    "demo_two_lamp_sets.ldt",
    "floor_uplight.ldt",
    "fluorescent_luminaire.ldt",
]


def ies_files(*dirs: str) -> list[Path]:
    out: list[Path] = []
    for d in dirs:
        out += sorted(p for p in (PHOT / d).glob("*") if p.suffix.lower() == ".ies")
    return out


GOOD_IES = ies_files(
    "ies_rab_echowuzangye",
    "eulumdat_rs_holg/ies",
    "eulumdat_rs_holg/edge_cases",
    "photometric_viewer_dlippok/ies95",
)
ALL_LDT = sorted((PHOT / "eulumdat_rs_holg" / "ldt").glob("*.ldt")) + sorted(
    (PHOT / "photometric_viewer_dlippok" / "ldt").glob("*.ldt")
)


@pytest.fixture
def phot(shared_data: Path) -> Path:
    return shared_data / "photometry"


def ids(paths):
    return [p.name for p in paths]


def spot_gonio(step: float = 2.5) -> Goniometric:
    g, p = np.linspace(0, 180, int(180 / step) + 1), np.arange(0, 360, step)
    gg, pp = np.meshgrid(g, p, indexing="ij")
    f = np.clip((70 - gg) / 35, 0, 1) * (1 + 0.3 * np.cos(np.radians(pp)) ** 2)
    return Goniometric.from_table(g, p, f[:, :, None] * np.array([9.0, 10.0, 11.0]))


# --- IES: vendor files -------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(RAB_LUMENS))
def test_rab_lumens_match_reference(phot, name):
    table = read_ies(phot / "ies_rab_echowuzangye" / name)
    flux = table.luminous_flux()
    assert flux.value == pytest.approx(RAB_LUMENS[name], rel=LUMENS_TOL)
    assert flux.quadrature_error < LUMENS_TOL * flux.value


@pytest.mark.parametrize("path", GOOD_IES, ids=ids(GOOD_IES))
def test_vendor_ies_parse(shared_data, path):
    table = read_ies(path)
    assert table.candela.shape == (table.gamma_deg.size, table.phi_deg.size)
    assert np.all(np.isfinite(table.candela)) and table.candela.max() > 0
    assert table.luminous_flux().value > 0
    gon = table.to_goniometric()
    assert gon.flux().value[0] == pytest.approx(table.luminous_flux().value, rel=1e-3)


def test_ies_symmetries_and_multipliers(phot):
    rab = phot / "ies_rab_echowuzangye"
    assert [read_ies(rab / n).symmetry for n in ("1.IES", "2.IES", "3.IES", "7.IES")] == [
        "quadrant",
        "bilateral_0_180",
        "full",
        "rotational",
    ]
    v = phot / "photometric_viewer_dlippok" / "ies95"
    plain = read_ies(v / "absolute_photometry.ies")
    mult = read_ies(v / "absolute_photometry_with_multiplier.ies")
    np.testing.assert_allclose(mult.candela, 1.5 * plain.candela, rtol=EXACT)
    assert plain.declared_lumens is None
    assert read_ies(v / "relative_photometry.ies").declared_lumens == 500.0
    imperial = read_ies(v / "imperial_units.ies")
    assert imperial.metadata["width_m"] == pytest.approx(0.12 * 0.3048)
    one = read_ies(rab / "1.IES")
    assert one.keywords["_ABSOLUTELUMENS"] == "9217"
    assert one.keywords["LUMINAIRE"].count("\n") == 3  # three [MORE] lines


def test_tilt_include_is_read(phot):
    table = read_ies(phot / "eulumdat_rs_holg" / "edge_cases" / "TILT_TEST_SYNTHETIC.ies")
    assert table.metadata["tilt"] == {
        "lamp_to_luminaire_geometry": 1,
        "angles_deg": [0.0, 45.0, 90.0, 180.0],
        "factors": [1.0, 0.9, 0.8, 1.0],
    }
    np.testing.assert_allclose(table.candela[:, 0], [1000, 900, 700, 400, 100])


def test_type_b_is_converted_preserving_flux(phot):
    table = read_ies(phot / "ies_rab_echowuzangye" / "flood_2.1.IES")
    assert table.metadata["photometric_type"] == "B" and table.symmetry == "full"
    b = table.metadata["type_b"]
    h, v, c = b["horizontal_deg"], b["vertical_deg"], b["candela"]
    h_full, c_full = np.concatenate([-h[:0:-1], h]), np.vstack([c[:0:-1], c])  # I(-H) = I(H)
    # Native type B flux: H is a latitude about the B polar axis, so d omega = cos H dH dV
    hh, vv = np.meshgrid(np.linspace(-90, 90, 1801), np.linspace(-90, 90, 1801), indexing="ij")
    f = RegularGridInterpolator((h_full, v), c_full)(np.stack([hh.ravel(), vv.ravel()], 1))
    f = f.reshape(hh.shape) * np.cos(np.radians(hh))
    native = np.trapezoid(np.trapezoid(f, np.radians(vv[0]), axis=1), np.radians(hh[:, 0]))
    assert table.luminous_flux().value == pytest.approx(native, rel=1e-3)
    # The beam axis (H = V = 0) is nadir; H = 30 is C = 90, V = 30 is C = 0
    gon = table.to_goniometric()
    at = gon.intensity(dir_from_angles(np.array([0.0, 30.0, 30.0]), np.array([0.0, 90.0, 0.0])))
    ref = RegularGridInterpolator((h_full, v), c_full)([[0.0, 0.0], [30.0, 0.0], [0.0, 30.0]])
    np.testing.assert_allclose(at[:, 0], ref, rtol=1e-6)


# --- IES: malformed files ----------------------------------------------------------------------


def test_malformed_missing_plane_names_line(phot):
    with pytest.raises(IESFormatError) as exc:
        read_ies(phot / "appleseed_iesparser_tests" / "test_iesparser_4.ies")
    assert exc.value.line == 205  # the last line holding data (206 is blank)
    assert "2190 candela values" in str(exc.value) and "29 complete rows" in str(exc.value)
    assert "test_iesparser_4.ies, line 205" in str(exc.value)


def test_malformed_type_b_angles_name_line(phot):
    with pytest.raises(IESFormatError) as exc:
        read_ies(phot / "appleseed_iesparser_tests" / "test_iesparser_5.ies")
    assert exc.value.line == 27 and "type B horizontal angles" in str(exc.value)


def minimal_ies(ptype: int = 1, tilt: str = "NONE", cand: str = "100 50 0") -> str:
    return (
        f"IESNA:LM-63-2002\n[TEST] x\nTILT={tilt}\n1 -1 1 3 1 {ptype} 2 0 0 0\n1 1 10\n"
        f"0 45 90\n0\n{cand}\n"
    )


@pytest.mark.parametrize(
    "text, line, match",
    [
        (minimal_ies(ptype=3), 4, "type A"),
        (minimal_ies(tilt="lamp.tlt"), 3, "separate tilt file"),
        (minimal_ies(cand="100 x 0"), 8, "got 'x'"),
        (minimal_ies(cand="100 50"), 8, "file ends after 2 of the 3 candela"),
        (minimal_ies().replace("0 45 90", "0 90 45"), 6, "ascending"),
        (minimal_ies().replace("0 45 90", "10 45 90"), 6, "vertical angles must start"),
        ("IESNA:LM-63-2002\n[TEST] no tilt line\n", 2, "no TILT"),
    ],
)
def test_malformed_ies_rejected_with_line(text, line, match):
    with pytest.raises(IESFormatError, match=match) as exc:
        parse_ies(text, "bad.ies")
    assert exc.value.line == line and str(exc.value).startswith(f"bad.ies, line {line}")


# --- IES: writing ------------------------------------------------------------------------------


@pytest.mark.parametrize("path", GOOD_IES, ids=ids(GOOD_IES))
def test_ies_table_round_trip_is_exact(shared_data, tmp_path, path):
    table = read_ies(path)
    write_ies(table, tmp_path / "out.ies")
    back = read_ies(tmp_path / "out.ies")
    assert back.metadata["version"] == "LM-63-2019" and back.symmetry == table.symmetry
    for name in ("gamma_deg", "phi_deg", "candela"):
        np.testing.assert_array_equal(getattr(back, name), getattr(table, name))
    assert back.metadata["tilt"] == table.metadata["tilt"]
    assert back.declared_lumens == table.declared_lumens


def test_goniometric_rgb_round_trip(tmp_path):
    gon = spot_gonio()
    written = write_ies(
        gon, tmp_path / "light.ies", units_per_candela=0.01, issue_date="2026-01-01"
    )
    text = (tmp_path / "light.ies").read_text()
    assert text.startswith("IES:LM-63-2019\n") and "[_RELIGHT_CHANNEL] Y\n" in text
    for key in ("[TEST]", "[TESTLAB]", "[ISSUEDATE] 2026-01-01", "[MANUFAC]"):
        assert key in text  # the keywords LM-63-2019 requires
    back = read_ies(tmp_path / "light.ies")
    np.testing.assert_allclose(back.candela, written.candela, rtol=EXACT)
    assert float(back.keywords["_RELIGHT_RGB_SPREAD"]) < 1e-9  # one colour everywhere
    again = back.to_goniometric()
    np.testing.assert_allclose(again.rgb, gon.rgb, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(again.flux().value, gon.flux().value, rtol=1e-8)
    np.testing.assert_allclose(
        written.luminous_flux().value * 0.01, gon.flux().value @ [0.2126, 0.7152, 0.0722]
    )


@pytest.mark.parametrize("symmetry", ["quadrant", "bilateral_0_180", "bilateral_90_270"])
def test_symmetric_write_reads_back(tmp_path, symmetry):
    gon = spot_gonio(step=5.0)  # cos^2(phi) modulation: symmetric about both planes
    write_ies(gon, tmp_path / "s.ies", symmetry=symmetry)
    back = read_ies(tmp_path / "s.ies")
    assert back.symmetry == symmetry
    assert float(back.keywords["_RELIGHT_ASYMMETRY"]) < 1e-9
    rng = np.random.default_rng(7)
    d = rng.normal(size=(300, 3))
    np.testing.assert_allclose(back.to_goniometric().intensity(d), gon.intensity(d), rtol=1e-8)


def test_rotational_write_has_one_plane(tmp_path):
    g = np.linspace(0, 180, 73)
    gon = Goniometric.from_table(
        g, np.arange(0, 360, 10.0), np.ones((73, 36, 3)) * g[:, None, None]
    )
    write_ies(gon, tmp_path / "r.ies", symmetry="rotational")
    back = read_ies(tmp_path / "r.ies")
    assert back.symmetry == "rotational" and back.phi_deg.size == 1
    np.testing.assert_allclose(back.candela[:, 0], g, rtol=EXACT)


def test_written_ies_loads_in_eulumdat_ies(tmp_path, shared_data):
    """Cross-check with an independent reader (PyPI ``eulumdat-ies``; type C, TILT=NONE)."""
    eulumdat_ies = pytest.importorskip("eulumdat_ies", reason="eulumdat-ies not installed")
    for source in (spot_gonio(), read_ies(PHOT / "ies_rab_echowuzangye" / "3.IES")):
        written = write_ies(source, tmp_path / "x.ies")
        with warnings.catch_warnings():  # it warns that lumens -1 cannot be normalized
            warnings.simplefilter("ignore", UserWarning)
            other = eulumdat_ies.ies_to_ldt(tmp_path / "x.ies")
        p_full, c_full = written.expanded()
        np.testing.assert_allclose(other.header.g_angles, written.gamma_deg)
        np.testing.assert_allclose(other.header.c_angles, p_full)
        np.testing.assert_allclose(np.array(other.intensities).T, c_full, rtol=EXACT)


# --- EULUMDAT ----------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ALL_LDT, ids=ids(ALL_LDT))
def test_vendor_ldt_parse_and_round_trip(shared_data, tmp_path, path):
    table = read_ldt(path)
    assert table.candela.shape == (table.gamma_deg.size, table.phi_deg.size)
    assert np.all(np.isfinite(table.candela))
    write_ldt(table, tmp_path / "out.ldt")
    back = read_ldt(tmp_path / "out.ldt")
    assert back.symmetry == table.symmetry
    np.testing.assert_allclose(back.candela, table.candela, rtol=EXACT)
    np.testing.assert_array_equal(back.phi_deg, table.phi_deg)


def test_ldt_covers_every_isym(phot):
    d = phot / "photometric_viewer_dlippok" / "ldt"
    names = {
        "no_symmetry.ldt": ("full", 24),
        "symmetry_about_vertical_axis.ldt": ("rotational", 1),
        "symmetry_to_c0c180.ldt": ("bilateral_0_180", 19),
        "symmetry_to_c90c270.ldt": ("bilateral_90_270", 19),
        "symmetry_to_c0c90c180c270.ldt": ("quadrant", 10),
    }
    for name, (sym, planes) in names.items():
        t = read_ldt(d / name)
        assert (t.symmetry, t.phi_deg.size) == (sym, planes)
    t = read_ldt(d / "symmetry_to_c90c270.ldt")
    assert (t.phi_deg[0], t.phi_deg[-1]) == (90.0, 270.0)


@pytest.mark.parametrize("name", REAL_LDT)
def test_real_ldt_lumens_match_lamp_flux_times_lor(phot, name):
    t = read_ldt(phot / "eulumdat_rs_holg" / "ldt" / name)
    expected = t.declared_lumens * t.metadata["lor"]
    assert t.luminous_flux().value == pytest.approx(expected, rel=LDT_LUMENS_TOL)


def test_ldt_lamp_sets(phot):
    path = phot / "eulumdat_rs_holg" / "ldt" / "demo_two_lamp_sets.ldt"
    first, second = read_ldt(path), read_ldt(path, lamp_set=1)
    assert [s.flux_lm for s in first.metadata["lamp_sets"]] == [9408.0, 10080.0]
    np.testing.assert_allclose(second.candela, first.candela * 10080.0 / 9408.0, rtol=EXACT)
    three = read_ldt(phot / "photometric_viewer_dlippok" / "ldt" / "multiple_lamp_sets.ldt")
    assert len(three.metadata["lamp_sets"]) == 3
    with pytest.raises(LDTFormatError, match="lamp_set 5"):
        read_ldt(path, lamp_set=5)


def test_ldt_agrees_with_pyldt(phot):
    """Cross-check with an independent reader (PyPI ``eulumdat-py``, module ``pyldt``)."""
    pyldt = pytest.importorskip("pyldt", reason="eulumdat-py not installed")
    for path in ALL_LDT:
        ours = read_ldt(path)
        other = pyldt.LdtReader.read(path)
        h = other.header
        cd = np.array(other.intensities) * h.conv_factor * h.lamp_flux[0] / 1000.0
        p_full, c_full = ours.expanded()
        rows = [int(np.argmin(np.abs(np.array(h.c_angles) - a))) for a in p_full]
        np.testing.assert_allclose(cd[rows].T, c_full, rtol=EXACT, err_msg=path.name)


def test_written_ldt_loads_in_pyldt(tmp_path):
    pyldt = pytest.importorskip("pyldt", reason="eulumdat-py not installed")
    gon = spot_gonio()
    written = write_ldt(gon, tmp_path / "x.ldt")
    other = pyldt.LdtReader.read(tmp_path / "x.ldt")
    h = other.header
    cd = np.array(other.intensities) * h.conv_factor * h.lamp_flux[0] / 1000.0
    p_full, c_full = written.expanded()
    np.testing.assert_allclose(cd.T, c_full, rtol=1e-9)
    assert h.lamp_flux[0] == pytest.approx(written.luminous_flux().value, rel=EXACT)
    assert h.dff == pytest.approx(100.0)  # all light below the horizontal


def test_ldt_and_ies_give_the_same_goniometric(phot, tmp_path):
    for path in (phot / "eulumdat_rs_holg" / "ldt" / "road_luminaire.ldt", *ALL_LDT[:3]):
        ldt = read_ldt(path)
        write_ies(ldt, tmp_path / "x.ies")
        ies = read_ies(tmp_path / "x.ies")
        d = np.random.default_rng(8).normal(size=(200, 3))
        np.testing.assert_allclose(
            ies.to_goniometric().intensity(d), ldt.to_goniometric().intensity(d), rtol=1e-9
        )
    ies = read_ies(phot / "ies_rab_echowuzangye" / "2.IES")
    write_ldt(ies, tmp_path / "y.ldt")
    back = read_ldt(tmp_path / "y.ldt")
    assert back.symmetry == "bilateral_0_180"
    np.testing.assert_allclose(back.expanded()[1], ies.expanded()[1], rtol=1e-9)
    assert back.keywords["company"] == "RAB LIGHTING INC."


def test_malformed_ldt_rejected_with_line(phot):
    text = (phot / "photometric_viewer_dlippok" / "ldt" / "symmetry_to_c0c180.ldt").read_text(
        encoding="latin-1"
    )
    lines = text.replace("\r\n", "\n").split("\n")
    with pytest.raises(LDTFormatError, match="intensities") as exc:
        parse_ldt("\n".join(lines[:-20]), "cut.ldt")
    assert exc.value.line is not None and str(exc.value).startswith("cut.ldt, line")
    bad = list(lines)
    bad[2] = "7"
    with pytest.raises(LDTFormatError, match="Isym must be 0..4") as exc:
        parse_ldt("\n".join(bad), "isym.ldt")
    assert exc.value.line == 3
    bad = list(lines)
    bad[22] = "eighty"
    with pytest.raises(LDTFormatError, match="lorl_percent") as exc:
        parse_ldt("\n".join(bad), "lor.ldt")
    assert exc.value.line == 23


def test_photometric_table_is_the_shared_type(phot):
    a = read_ies(phot / "ies_rab_echowuzangye" / "7.IES")
    b = read_ldt(phot / "photometric_viewer_dlippok" / "ldt" / "relative.ldt")
    assert isinstance(a, PhotometricTable) and isinstance(b, PhotometricTable)
