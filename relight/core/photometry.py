"""Photometric files' common ground: the scalar candela table both formats hold, and the
helpers the IES (:mod:`relight.core.photometry_ies`) and EULUMDAT
(:mod:`relight.core.photometry_ldt`) readers and writers share.

A vendor's photometric file describes a light goniometric (Grosch, Mueller and Kresse 2003,
section 2.1) as one scalar candela table on type C angles, stored with a symmetry:
:class:`PhotometricTable` is that table as read, and
:meth:`PhotometricTable.to_goniometric` the RGB :class:`relight.core.goniometric.Goniometric`
the rest of the project uses. Both readers give the same table, so nothing else sees the file
format.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Literal

import numpy as np

from relight.core.goniometric import (
    ANGLE_TOL_DEG,
    LUMA_709,
    FluxEstimate,
    Goniometric,
    dir_from_angles,
    integrate_table,
)

log = logging.getLogger(__name__)

Symmetry = Literal["rotational", "quadrant", "bilateral_0_180", "bilateral_90_270", "full"]
POLE_PAD_DEG = 0.01
"""Width of the zero ramp added where a photometric table ends at gamma = 90 (LM-63: no light
beyond the last vertical angle)."""
LDT_TO_IES_KEYWORDS = {
    "company": "MANUFAC",
    "luminaire_name": "LUMINAIRE",
    "luminaire_number": "LUMCAT",
    "report_number": "TEST",
}
"""EULUMDAT text fields and the IES keywords that hold the same thing."""


class PhotometricFormatError(ValueError):
    """A malformed or unsupported photometric file; ``path`` and ``line`` (1-based) say where."""

    def __init__(self, message: str, path: str | Path = "<string>", line: int | None = None):
        self.path, self.line, self.reason = str(path), line, message
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


def read_text(path: str | Path, error: type[PhotometricFormatError]) -> str:
    """The text of a photometric file: UTF-8 (with or without BOM), else Latin-1."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise error(f"cannot read: {exc}", path) from exc
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def split_lines(text: str) -> list[str]:
    """The lines of a file's text, whichever line ends (LF, CRLF, CR) it uses."""
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def format_number(x: float) -> str:
    """The shortest decimal that reads back as the same float (no exponent, no trailing 0)."""
    return np.format_float_positional(float(x), unique=True, trim="-")


@dataclasses.dataclass(eq=False)
class PhotometricTable:
    """A scalar candela table as stored in a photometric file, symmetry not yet expanded.

    Attributes
    ----------
    gamma_deg : float64 (Ng,), type C vertical angles from nadir, ascending
    phi_deg : float64 (Np,), C-plane angles, ascending, covering the range of ``symmetry``
    candela : float64 (Ng, Np), cd, all multipliers applied
    symmetry : "rotational" (one plane), "quadrant" (0..90), "bilateral_0_180" (0..180),
        "bilateral_90_270" (90..270) or "full" (0..<360, a trailing 360 plane allowed)
    declared_lumens : lamp lumens the file declares (None for absolute photometry)
    keywords : file keywords / header fields, in file order
    metadata : format details (version, units, dimensions, factors, lamp sets, tilt, ...)
    """

    gamma_deg: np.ndarray
    phi_deg: np.ndarray
    candela: np.ndarray
    symmetry: Symmetry
    declared_lumens: float | None = None
    keywords: dict[str, str] = dataclasses.field(default_factory=dict)
    metadata: dict = dataclasses.field(default_factory=dict)

    def expanded(self) -> tuple[np.ndarray, np.ndarray]:
        """(phi_deg in [0, 360), candela (Ng, Np_full)) with the symmetry unfolded."""
        p, c = self.phi_deg, self.candela
        if self.symmetry == "rotational":
            return np.array([0.0]), c[:, :1]
        if self.symmetry == "full":
            keep = p < 360.0 - ANGLE_TOL_DEG
            return p[keep], c[:, keep]
        # Mirror the stored half: quadrant 0..90 -> 0..180 -> 0..360; bilateral 0..180 at the
        # 0-180 plane (phi -> 360 - phi); bilateral 90..270 at the 90-270 plane (180 - phi)
        if self.symmetry == "quadrant":
            p, c = np.concatenate([p, 180.0 - p[-2::-1]]), np.hstack([c, c[:, -2::-1]])
        p, c = _mirror(p, c, 180.0 if self.symmetry == "bilateral_90_270" else 360.0)
        order = np.argsort(p % 360.0)
        return (p % 360.0)[order], c[:, order]

    def luminous_flux(self) -> FluxEstimate:
        """Total lumens of the candela table (zero outside its gamma range) and the error."""
        p, c = self.expanded()
        est = integrate_table(self.gamma_deg, p, c)
        return FluxEstimate(float(est.value), float(est.quadrature_error))

    def to_goniometric(
        self, rgb_ratio: np.ndarray | None = None, units_per_candela: float | None = None
    ) -> Goniometric:
        """The table as a Goniometric: gamma padded with zeros to [0, 180], symmetry unfolded,
        candela x ``units_per_candela`` x ``rgb_ratio`` per channel. Defaults come from the
        ``_RELIGHT_RGB`` / ``_RELIGHT_UNITS`` keywords ``write_ies`` stores, else 1 and (1,1,1).
        """
        if rgb_ratio is None:
            rgb_ratio = _floats(self.keywords.get("_RELIGHT_RGB"), 3) or (1.0, 1.0, 1.0)
        if units_per_candela is None:
            units_per_candela = (_floats(self.keywords.get("_RELIGHT_UNITS"), 1) or (1.0,))[0]
        p, c = self.expanded()
        g = self.gamma_deg.copy()
        if g[0] > ANGLE_TOL_DEG:
            g = np.concatenate([[0.0, max(g[0] - POLE_PAD_DEG, g[0] / 2)], g])
            c = np.vstack([np.zeros((2, c.shape[1])), c])
        if g[-1] < 180.0 - ANGLE_TOL_DEG:
            g = np.concatenate([g, [min(g[-1] + POLE_PAD_DEG, (g[-1] + 180) / 2), 180.0]])
            c = np.vstack([c, np.zeros((2, c.shape[1]))])
        rgb = c[:, :, None] * float(units_per_candela) * np.asarray(rgb_ratio, dtype=np.float64)
        return Goniometric.from_table(g, p, rgb)


def _mirror(p, c, axis2):
    """Append the planes ``axis2 - phi`` of the interior planes of a half table (the end planes
    lie on the mirror axis and are not duplicated)."""
    return np.concatenate([p, axis2 - p[1:-1]]), np.hstack([c, c[:, 1:-1]])


def _floats(text: str | None, n: int) -> tuple[float, ...] | None:
    if not text:
        return None
    try:
        vals = tuple(float(t) for t in text.replace(",", " ").split()[:n])
    except ValueError:
        return None
    return vals if len(vals) == n else None


def goniometric_to_table(
    gonio: Goniometric,
    channel: str = "Y",
    units_per_candela: float = 1.0,
    symmetry: Symmetry = "full",
) -> PhotometricTable:
    """The scalar table ``write_ies`` writes for a Goniometric, with the _RELIGHT_ keywords."""
    weights = {"Y": LUMA_709, "R": [1, 0, 0], "G": [0, 1, 0], "B": [0, 0, 1]}
    if channel not in weights or units_per_candela <= 0:
        raise ValueError(f"channel must be Y, R, G or B and units_per_candela > 0: {channel}")
    scalar = gonio.rgb @ np.asarray(weights[channel], dtype=np.float64)
    flux_rgb = gonio.flux().value
    flux_s = float(np.dot(flux_rgb, weights[channel]))
    ratio = flux_rgb / flux_s if flux_s > 0 else np.ones(3)
    # How far each bright direction's colour is from the global ratio
    bright = scalar > 0.01 * scalar.max() if scalar.max() > 0 else np.zeros_like(scalar, bool)
    spread = 0.0
    if bright.any():
        local = gonio.rgb[bright] / scalar[bright][:, None]
        spread = float((np.abs(local - ratio) / np.maximum(ratio, 1e-300)).max())
    phi = np.concatenate([gonio.phi_deg, [360.0]]) if gonio.phi_deg.size > 1 else gonio.phi_deg
    cand = scalar / units_per_candela
    cand = np.hstack([cand, cand[:, :1]]) if phi.size > 1 else cand
    kw = {
        "_RELIGHT_CHANNEL": channel,
        "_RELIGHT_UNITS": format_number(units_per_candela),
        "_RELIGHT_RGB": " ".join(format_number(round(r, 9)) for r in ratio),
        "_RELIGHT_RGB_SPREAD": f"{spread:.3g}",
    }
    sym: Symmetry = "rotational" if gonio.phi_deg.size == 1 else "full"
    if symmetry != "full" and sym == "full":
        phi, cand, asym = reduce_symmetry(gonio.gamma_deg, gonio.phi_deg, cand[:, :-1], symmetry)
        kw["_RELIGHT_ASYMMETRY"] = f"{asym:.3g}"
        log.info("folded to %s symmetry: max asymmetry removed %.3g of peak", symmetry, asym)
        sym = symmetry
    return PhotometricTable(
        gonio.gamma_deg.copy(), phi, cand, sym, None, kw, {"format": "IES", "n_lamps": 1}
    )


def reduce_symmetry(
    gamma_deg: np.ndarray, phi_deg: np.ndarray, candela: np.ndarray, symmetry: Symmetry
) -> tuple[np.ndarray, np.ndarray, float]:
    """Fold a full table (phi in [0, 360)) to a symmetry by averaging each orbit of mirrored
    planes (bilinear in phi); returns (phi_half, candela_half, max relative asymmetry)."""
    gon = Goniometric.from_table(np.asarray(gamma_deg), phi_deg, candela)
    g = gon.gamma_deg
    half = {
        "rotational": np.array([0.0]),
        "quadrant": phi_deg[phi_deg <= 90.0 + ANGLE_TOL_DEG],
        "bilateral_0_180": phi_deg[phi_deg <= 180.0 + ANGLE_TOL_DEG],
        "bilateral_90_270": phi_deg[(phi_deg >= 90 - ANGLE_TOL_DEG) & (phi_deg <= 270.001)],
        "full": phi_deg,
    }[symmetry]
    if symmetry == "rotational":
        orbit = [phi_deg]
    else:
        mirrors = {
            "quadrant": [-half, 180 - half, 180 + half],
            "bilateral_0_180": [-half],
            "bilateral_90_270": [180 - half],
            "full": [],
        }[symmetry]
        orbit = [half, *mirrors]
    vals = []
    for o in orbit:
        gg, pp = np.meshgrid(g, np.asarray(o) % 360.0, indexing="ij")
        vals.append(gon.intensity(dir_from_angles(gg.ravel(), pp.ravel()))[:, 0])
    if symmetry == "rotational":
        stack = vals[0].reshape(g.size, -1)
        out = stack.mean(axis=1, keepdims=True)
        dev = np.abs(stack - out).max()
    else:
        stack = np.stack(vals)
        out = stack.mean(axis=0).reshape(g.size, -1)
        dev = np.abs(stack - stack.mean(axis=0)).max()
    asym = float(dev / max(float(np.abs(candela).max()), 1e-300))
    return half, out, asym


def table_to_write(
    source: Goniometric | PhotometricTable,
    writer: str,
    channel: str = "Y",
    units_per_candela: float = 1.0,
    symmetry: Symmetry = "full",
) -> PhotometricTable:
    """What a writer (``writer`` names it in the error) writes of ``source``: a table as is,
    a Goniometric as :func:`goniometric_to_table` makes it."""
    if isinstance(source, Goniometric):
        return goniometric_to_table(source, channel, units_per_candela, symmetry)
    if isinstance(source, PhotometricTable):
        return source
    raise TypeError(f"{writer} takes a Goniometric or PhotometricTable, got {type(source)}")


RELATIVE_LAMP_LUMENS = 1000.0
"""The lamp flux relative photometry is written for: candela values per 1000 lm (cd/klm)."""
RELATIVE_NOTE = (
    "relative photometry: the photographs carry no radiometric calibration, so candela "
    "values are per 1000 lm of emitted flux, not measured lumens"
)
"""What a file written without a calibration says of its scale (IES [OTHER], LDT lamp type)."""


def light_table(
    gonio: Goniometric, candela_per_unit: float | None = None, symmetry: Symmetry = "full"
) -> PhotometricTable:
    """The scalar table (luminance Y) a recovered light's photometric files hold.

    ``candela_per_unit`` is how many candela one photo-radiance unit x m^2 is, when the
    photographs are calibrated: the table is then absolute (cd, lumens -1 in IES). Without it
    (the bundle format has no calibration key today) the table is *relative*: scaled to a
    flux of :data:`RELATIVE_LAMP_LUMENS` lm, declared as that lamp's flux, and the keywords
    ``_RELIGHT_PHOTOMETRY relative`` and ``OTHER`` say so. Either way ``_RELIGHT_UNITS``
    (photo units x m^2 per file candela) gives the photographs' scale back, so
    ``to_goniometric`` restores the recovered intensities. The symmetry is what the table is
    (``full`` 0..360, or ``rotational`` for one plane) unless a fold is asked for.
    """
    flux_y = float(gonio.luminous_flux().value)
    if candela_per_unit is not None:
        if not candela_per_unit > 0:
            raise ValueError(f"candela_per_unit must be > 0, got {candela_per_unit}")
        table = goniometric_to_table(gonio, "Y", 1.0 / candela_per_unit, symmetry)
        table.keywords["_RELIGHT_PHOTOMETRY"] = "absolute"
        return table
    if not flux_y > 0:
        raise ValueError("the goniometric emits no light: no relative photometry to write")
    table = goniometric_to_table(gonio, "Y", flux_y / RELATIVE_LAMP_LUMENS, symmetry)
    table.declared_lumens = RELATIVE_LAMP_LUMENS
    table.keywords["_RELIGHT_PHOTOMETRY"] = "relative"
    table.keywords["OTHER"] = RELATIVE_NOTE
    return table
