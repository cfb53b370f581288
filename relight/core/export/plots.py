"""Plots a person reads: the goniometric as polar curves in its C-planes, and a view's
re-render error map (matplotlib, Agg backend: no display needed).

``goniometric_plot`` draws the luminance Y (photo units x m^2) against gamma in the planes
C0-C180, C90-C270 and C45-C225, C135-C315 (a full circle per pair: gamma runs from nadir
down the C plane on the right and the opposite plane on the left). Each point is solid where
it lies within the fit's ``coverage_deg`` of a recovered sample (measured), hollow and
dashed where it is extrapolated (``nearest_sample_deg`` beyond it). It returns the data it
drew, so the picture can be checked against the table.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relight.core.goniometric import LUMA_709, Goniometric, dir_from_angles

PLANE_PAIRS_DEG = ((0.0, 180.0), (90.0, 270.0), (45.0, 225.0), (135.0, 315.0))
GAMMA_STEP_DEG = 2.5


@dataclass(frozen=True)
class PlaneCurve:
    """One C-plane's curve: gamma (deg), luminance Y and whether each point was measured."""

    c_deg: float
    gamma_deg: np.ndarray
    luminance: np.ndarray
    measured: np.ndarray


def plane_curves(gonio: Goniometric, step_deg: float = GAMMA_STEP_DEG) -> list[PlaneCurve]:
    """The luminance and coverage along every plotted C-plane, from the table itself."""
    gamma = np.arange(0.0, 180.0 + step_deg / 2, step_deg)
    curves = []
    for pair in PLANE_PAIRS_DEG:
        for c in pair:
            d = dir_from_angles(gamma, np.full_like(gamma, c))
            lum = gonio.intensity(d) @ LUMA_709
            near = gonio.nearest_sample_deg_at(d)
            if near is None or gonio.coverage_deg is None:
                measured = np.ones(gamma.size, bool)  # a measured table, not a fit
            else:
                measured = near <= gonio.coverage_deg
            curves.append(PlaneCurve(c, gamma, lum, measured))
    return curves


def goniometric_plot(gonio: Goniometric, path: Path, title: str = "") -> list[PlaneCurve]:
    """Polar curves of the goniometric's C-planes as a PNG at ``path``; returns the data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = plane_curves(gonio)
    fig, axes = plt.subplots(1, 2, subplot_kw={"projection": "polar"}, figsize=(10, 5.2))
    for ax, pairs in zip(axes, (PLANE_PAIRS_DEG[:2], PLANE_PAIRS_DEG[2:]), strict=True):
        ax.set_theta_zero_location("S")  # nadir (gamma 0) down, as photometric reports draw it
        ticks = np.arange(0, 360, 30)
        ax.set_xticks(np.radians(ticks), [f"{min(t, 360 - t)}°" for t in ticks])
        for (right, left), colour in zip(pairs, ("tab:blue", "tab:red"), strict=True):
            for c, sign in ((right, 1.0), (left, -1.0)):
                cv = next(k for k in curves if k.c_deg == c)
                theta = sign * np.radians(cv.gamma_deg)
                ax.plot(theta, cv.luminance, color=colour, lw=1, ls="--", alpha=0.6)
                ax.plot(theta[cv.measured], cv.luminance[cv.measured], "o", color=colour, ms=3)
                ext = ~cv.measured
                ax.plot(theta[ext], cv.luminance[ext], "o", mfc="none", color=colour, ms=3)
            ax.plot([], [], color=colour, label=f"C{right:g}-C{left:g}")
        ax.plot([], [], "ok", ms=3, label="measured")
        ax.plot([], [], "ok", mfc="none", ms=3, label="extrapolated")
        ax.legend(loc="upper right", fontsize=7, bbox_to_anchor=(1.25, 1.1))
        ax.set_title("luminance Y (photo units x m²) vs gamma", fontsize=9)
    fig.suptitle(title or "light goniometric (luminaire frame, nadir down)")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return curves


def error_map_plot(error: np.ndarray, path: Path, title: str, vmax: float = 0.2) -> np.ndarray:
    """A view's per-pixel relative error (H, W), or (H, W, C) of which the first channel, as a
    PNG with a colour bar (0, not compared, is shown grey); returns the (H, W) array drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = np.asarray(error, float)
    e = e[:, :, 0] if e.ndim == 3 else e  # the error EXR's one channel
    shown = np.ma.masked_where(e == 0, e)
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * e.shape[0] / e.shape[1] + 0.6))
    cmap = matplotlib.colormaps["magma"].with_extremes(bad="0.6")
    im = ax.imshow(shown, cmap=cmap, vmin=0.0, vmax=vmax)
    fig.colorbar(im, ax=ax, label="relative error |re-render - photo| / photo")
    ax.set_title(title, fontsize=9)
    ax.set_axis_off()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return e
