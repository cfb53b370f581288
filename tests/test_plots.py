"""Plots a person reads: valid PNG files whose drawn data is the goniometric's own table and
the re-render error map; the ``plot_results`` stage writes them for a run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relight.core.export.plots import error_map_plot, goniometric_plot
from relight.core.goniometric import LUMA_709, Goniometric

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def fitted_gonio() -> Goniometric:
    """A table as a fit leaves it: samples only below gamma 60 (coverage 10 deg)."""
    g, p = np.linspace(0, 180, 73), np.arange(0, 360, 5.0)
    gg, pp = np.meshgrid(g, p, indexing="ij")
    f = np.clip((90 - gg) / 50, 0, 1) * (1 + 0.5 * np.sin(np.radians(gg)) * np.cos(np.radians(pp)))
    near = np.maximum(gg - 60.0, 0.0)
    return Goniometric.from_table(
        g, p, f[:, :, None] * np.array([1.0, 1.1, 1.2]), nearest_sample_deg=near, coverage_deg=10.0
    )


def _png_shape(path: Path) -> tuple[int, ...]:
    import matplotlib.image

    assert path.read_bytes()[:8] == PNG_MAGIC
    return matplotlib.image.imread(path).shape


def test_goniometric_plot_draws_the_table(tmp_path: Path):
    gonio = fitted_gonio()
    curves = goniometric_plot(gonio, tmp_path / "goniometric.png")
    h, w, _ = _png_shape(tmp_path / "goniometric.png")
    assert w > 500 and h > 300
    assert {c.c_deg for c in curves} == {0, 45, 90, 135, 180, 225, 270, 315}
    lum = gonio.luminance()
    for c in curves:
        j = int(np.flatnonzero(gonio.phi_deg == c.c_deg)[0])  # a node plane of the table
        nodes = np.isin(gonio.gamma_deg, c.gamma_deg)
        at = np.isin(c.gamma_deg, gonio.gamma_deg)
        np.testing.assert_allclose(c.luminance[at], lum[nodes, j], rtol=1e-9, atol=1e-12)
        # measured where within 10 deg of a sample: gamma <= 70 here
        np.testing.assert_array_equal(c.measured, c.gamma_deg <= 70.0 + 1e-9)
    peak = max(float(c.luminance.max()) for c in curves)
    assert peak == np.max(gonio.rgb @ LUMA_709)


def test_error_map_plot(tmp_path: Path):
    rng = np.random.default_rng(0)
    error = np.abs(rng.normal(0, 0.05, size=(60, 80, 1)))
    error[:10] = 0.0  # not compared
    drawn = error_map_plot(error, tmp_path / "view0_error.png", "view0")
    np.testing.assert_array_equal(drawn, error[:, :, 0])
    assert len(_png_shape(tmp_path / "view0_error.png")) == 3


def test_plot_results_stage_writes_the_pictures(tmp_path: Path):
    from relight.core.imageio import write_exr
    from relight.core.plot_results import plot_results
    from relight.pipeline.stage import StageContext, registered_stages

    gonio = fitted_gonio()
    light, rerender, out = tmp_path / "light", tmp_path / "rerender", tmp_path / "plots"
    for d in (light, rerender, out):
        d.mkdir()
    np.savez(
        light / "goniometric.npz", gamma_deg=gonio.gamma_deg, phi_deg=gonio.phi_deg,
        rgb=gonio.rgb, nearest_sample_deg=gonio.nearest_sample_deg, coverage_deg=np.float64(10),
        frame=np.eye(3), position=np.zeros(3), extent=np.zeros(3),
    )  # fmt: skip
    write_exr(rerender / "view0_error.exr", np.full((24, 32, 3), 0.05, np.float32))
    spec = registered_stages()["plot_results"]
    ctx = StageContext(spec, spec.params(), {"light": light, "rerender": rerender}, {"plots": out})
    plot_results(ctx)
    assert _png_shape(out / "goniometric.png")[0] > 300
    assert _png_shape(out / "view0_error.png")[0] > 100
    assert ctx.figures["plotted_views"] == 1
    assert 0.3 < ctx.figures["measured_share_of_plotted"] < 0.5  # gamma 0..70 of 0..180
