"""IES LM-63 photometric files: read (1986/1991/1995/2002/2019), write (LM-63-2019, type C).

The goniometric of Grosch, Mueller and Kresse (2003, section 2.1) leaves the project as an IES
file, the format lighting tools exchange; vendor IES files come in as lights to insert.

Reading
-------
``read_ies(path) -> PhotometricTable`` (see ``relight.core.goniometric``): keywords (``[MORE]``
continues the previous one), ``TILT=NONE`` or ``TILT=INCLUDE`` (the tilt table is read and kept
in ``metadata["tilt"]``, not applied: it depends on how the luminaire is mounted), candela
multiplier, ballast factor (and, before LM-63-2002, the ballast-lamp factor) applied to the
candela values; lamp lumens kept as ``declared_lumens`` (None for absolute photometry, -1).

=============  ==============================================================================
type C (1)     read as is; horizontal angles 0 (rotational), 0..90, 0..180, 90..270, 0..360
type B (2)     resampled to type C on a 1 degree grid: beam axis (H = V = 0) to nadir, the
               B polar axis (H = +90) to C = 90 (+y), V > 0 towards C = 0 (+x); directions
               beyond V = +-90 (behind a floodlight) get 0
type A (3)     rejected (``IESFormatError``)
TILT=<file>    rejected (inline it with TILT=INCLUDE)
=============  ==============================================================================

Every error is an ``IESFormatError`` naming the file and the 1-based line.

Writing
-------
``write_ies(gonio_or_table, path, channel="Y")``: IES is scalar, so a ``Goniometric`` is written
as luminance Y (Rec. 709 weights) or one channel, in candela = intensity / units_per_candela,
absolute photometry (lumens -1). The RGB colour is kept in user keywords::

    [_RELIGHT_CHANNEL] Y            which quantity the candela table holds
    [_RELIGHT_UNITS] 1              photo-radiance units x m^2 per candela
    [_RELIGHT_RGB] 0.9 1.0 1.1      flux of R, G, B divided by flux of the written channel
    [_RELIGHT_RGB_SPREAD] 0.002     max relative deviation of any direction's colour from it

``PhotometricTable.to_goniometric`` applies them when reading back (exact for a light of one
colour; ``_RGB_SPREAD`` says how far from that the light was).
"""

from __future__ import annotations

import datetime as _dt
import logging
import re
from pathlib import Path

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from relight.core.goniometric import (
    ANGLE_TOL_DEG,
    LUMA_709,
    Goniometric,
    PhotometricTable,
    Symmetry,
    dir_from_angles,
)

log = logging.getLogger(__name__)

TYPE_B_STEP_DEG = 1.0
"""Grid step of the type C table a type B file is resampled to (finer if the file is)."""


_FROM_LDT = {
    "company": "MANUFAC",
    "luminaire_name": "LUMINAIRE",
    "luminaire_number": "LUMCAT",
    "report_number": "TEST",
}


class IESFormatError(ValueError):
    """A malformed or unsupported IES file; ``path`` and ``line`` (1-based) say where."""

    def __init__(self, message: str, path: str | Path = "<string>", line: int | None = None):
        self.path, self.line, self.reason = str(path), line, message
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


class _Tokens:
    """Numbers after the TILT line, each with its line number."""

    def __init__(self, lines: list[str], first_line: int, path: str):
        self.items: list[tuple[str, int]] = []
        for k, text in enumerate(lines):
            for tok in re.split(r"[\s,]+", text.strip()):
                if tok:
                    self.items.append((tok, first_line + k))
        self.pos = 0
        self.path = path
        self.last_line = self.items[-1][1] if self.items else first_line - 1

    def line(self) -> int:
        return self.items[self.pos][1] if self.pos < len(self.items) else self.last_line

    def take(self, n: int, what: str, detail: str = "") -> np.ndarray:
        got = len(self.items) - self.pos
        if got < n:
            raise IESFormatError(
                f"file ends after {got} of the {n} {what}{detail}", self.path, self.last_line
            )
        out = np.empty(n)
        for k in range(n):
            tok, ln = self.items[self.pos + k]
            try:
                out[k] = float(tok)
            except ValueError:
                msg = f"expected a number in the {what}, got {tok!r}"
                raise IESFormatError(msg, self.path, ln) from None
        self.pos += n
        return out

    def take_int(self, what: str) -> int:
        ln = self.line()
        v = self.take(1, what)[0]
        if v != round(v):
            raise IESFormatError(f"{what} must be an integer, got {v}", self.path, ln)
        return int(round(v))


def read_ies(path: str | Path) -> PhotometricTable:
    """Read an IES LM-63 file into a type C ``PhotometricTable`` (see the module docstring)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise IESFormatError(f"cannot read: {exc}", path) from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_ies(text, path)


def parse_ies(text: str, path: str | Path = "<string>") -> PhotometricTable:
    """Parse the text of an IES file; ``path`` only names it in errors."""
    path = str(path)
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")

    # Read the version line and keywords up to TILT=
    version = "LM-63-1986"
    keywords: dict[str, str] = {}
    last_key = None
    tilt_at = None
    for k, raw in enumerate(lines):
        s = raw.strip()
        if k == 0 and (s.upper().startswith("IES") and ("LM-63" in s.upper() or "91" in s)):
            version = s.split(":", 1)[1].strip() if ":" in s else s
            continue
        if s.upper().startswith("TILT"):
            tilt_at = k
            break
        m = re.match(r"\[([^\]]*)\]\s*(.*)$", s)
        if m:
            key, val = m.group(1).strip().upper(), m.group(2).rstrip()
            if key == "MORE" and last_key is not None:
                keywords[last_key] += "\n" + val
                continue
            keywords[key] = keywords[key] + "\n" + val if key in keywords else val
            last_key = key
        elif s:
            keywords["_TEXT"] = keywords.get("_TEXT", "") + s + "\n"
    if tilt_at is None:
        last = max((k + 1 for k, x in enumerate(lines) if x.strip()), default=1)
        raise IESFormatError("no TILT= line found", path, last)
    tilt_value = lines[tilt_at].split("=", 1)[1].strip() if "=" in lines[tilt_at] else ""
    tok = _Tokens(lines[tilt_at + 1 :], tilt_at + 2, path)

    # Read the tilt table
    tilt = None
    if tilt_value.upper() == "INCLUDE":
        geometry = tok.take_int("tilt lamp-to-luminaire geometry")
        n_tilt = tok.take_int("number of tilt angles")
        tilt = {
            "lamp_to_luminaire_geometry": geometry,
            "angles_deg": tok.take(n_tilt, "tilt angles").tolist(),
            "factors": tok.take(n_tilt, "tilt multiplying factors").tolist(),
        }
    elif tilt_value.upper() != "NONE":
        raise IESFormatError(
            f"TILT={tilt_value} names a separate tilt file, which is not supported; "
            "inline its table with TILT=INCLUDE",
            path,
            tilt_at + 1,
        )

    # Read the two lines of numbers
    header_line = tok.line()
    n_lamps = tok.take_int("number of lamps")
    lumens_per_lamp, multiplier = tok.take(2, "lamp lumens and candela multiplier")
    n_v = tok.take_int("number of vertical angles")
    n_h = tok.take_int("number of horizontal angles")
    ptype = tok.take_int("photometric type")
    units = tok.take_int("units type")
    width, length, height = tok.take(3, "luminous opening width, length, height")
    ballast, second, watts = tok.take(3, "ballast factor, future use, input watts")
    if ptype == 3:
        raise IESFormatError(
            "photometric type 3 (type A, automotive) is not supported; only types C and B",
            path,
            header_line,
        )
    if ptype not in (1, 2):
        raise IESFormatError(f"photometric type must be 1, 2 or 3, got {ptype}", path, header_line)
    if n_v < 1 or n_h < 1:
        raise IESFormatError(f"{n_v} vertical x {n_h} horizontal angles", path, header_line)
    if units not in (1, 2):
        log.warning("%s: units type %d is neither 1 (feet) nor 2 (metres)", path, units)

    # Read the angles and the candela table
    v_line = tok.line()
    v = tok.take(n_v, "vertical angles")
    h_line = tok.line()
    h = tok.take(n_h, "horizontal angles")
    detail = f" (declared {n_h} horizontal x {n_v} vertical angles; " + (
        f"the file holds {(len(tok.items) - tok.pos) // n_v} complete rows)"
    )
    cand = tok.take(n_h * n_v, "candela values", detail).reshape(n_h, n_v)
    if tok.pos < len(tok.items):
        log.warning(
            "%s: ignored %d tokens after the candela table from line %d",
            path,
            len(tok.items) - tok.pos,
            tok.line(),
        )
    for name, a, ln in (("vertical", v, v_line), ("horizontal", h, h_line)):
        if np.any(np.diff(a) <= 0):
            raise IESFormatError(f"{name} angles must be strictly ascending", path, ln)
    if not np.all(np.isfinite(cand)) or cand.min() < 0:
        raise IESFormatError("candela values must be finite and non-negative", path, v_line)

    # Apply the multipliers
    year = re.search(r"(19|20)\d\d", version)
    old = (int(year.group(0)) if year else 1991 if "91" in version else 1986) < 2002
    scale = multiplier * ballast * (second if old else 1.0)
    cand = cand * scale
    feet = 0.3048 if units == 1 else 1.0
    metadata = {
        "format": "IES",
        "version": version,
        "source": path,
        "photometric_type": "C" if ptype == 1 else "B",
        "units": "feet" if units == 1 else "meters",
        "width_m": width * feet,
        "length_m": length * feet,
        "height_m": height * feet,
        "n_lamps": n_lamps,
        "lumens_per_lamp": lumens_per_lamp,
        "candela_multiplier": multiplier,
        "ballast_factor": ballast,
        ("ballast_lamp_factor" if old else "file_generation_type"): second,
        "input_watts": watts,
        "tilt": tilt,
    }
    declared = n_lamps * lumens_per_lamp if lumens_per_lamp > 0 else None

    if ptype == 1:
        sym = _type_c_symmetry(v, h, path, v_line, h_line)
        return PhotometricTable(v, h, cand.T.copy(), sym, declared, keywords, metadata)
    gamma, phi, cand_c = type_b_to_c(h, v, cand, path=path, h_line=h_line, v_line=v_line)
    metadata["type_b"] = {"horizontal_deg": h, "vertical_deg": v, "candela": cand}
    return PhotometricTable(gamma, phi, cand_c, "full", declared, keywords, metadata)


def _near(a: float, b: float) -> bool:
    return abs(a - b) <= ANGLE_TOL_DEG


def _type_c_symmetry(v, h, path, v_line, h_line) -> Symmetry:
    if not (_near(v[0], 0) or _near(v[0], 90)) or not (_near(v[-1], 90) or _near(v[-1], 180)):
        raise IESFormatError(
            f"type C vertical angles must start at 0 or 90 and end at 90 or 180, "
            f"got {v[0]:g}..{v[-1]:g}",
            path,
            v_line,
        )
    if h.size == 1:
        return "rotational"
    if _near(h[0], 0):
        if _near(h[-1], 90):
            return "quadrant"
        if _near(h[-1], 180):
            return "bilateral_0_180"
        if 180 < h[-1] <= 360 + ANGLE_TOL_DEG:
            return "full"
    if _near(h[0], 90) and _near(h[-1], 270):
        return "bilateral_90_270"
    raise IESFormatError(
        f"type C horizontal angles {h[0]:g}..{h[-1]:g} are none of 0, 0..90, 0..180, "
        "90..270, 0..360",
        path,
        h_line,
    )


def type_b_to_c(h_deg, v_deg, cand_hv, path="<string>", h_line=None, v_line=None):
    """Resample a type B table (Nh, Nv) in cd to type C: returns (gamma_deg, phi_deg,
    candela (Ng, Np)); see the module docstring for the axes."""
    h, v, c = np.asarray(h_deg, float), np.asarray(v_deg, float), np.asarray(cand_hv, float)
    for name, a, ln in (("horizontal", h, h_line), ("vertical", v, v_line)):
        if not (_near(a[0], -90) or _near(a[0], 0)) or not _near(a[-1], 90):
            raise IESFormatError(
                f"type B {name} angles must run from -90 (or 0, when symmetric) to 90, "
                f"got {a[0]:g}..{a[-1]:g}",
                path,
                ln,
            )
    # Unfold the symmetric halves: I(-H) = I(H), I(-V) = I(V)
    if _near(h[0], 0):
        h, c = np.concatenate([-h[:0:-1], h]), np.vstack([c[:0:-1], c])
    if _near(v[0], 0):
        v, c = np.concatenate([-v[:0:-1], v]), np.hstack([c[:, :0:-1], c])
    step = min(TYPE_B_STEP_DEG, max(0.25, float(min(np.diff(h).min(), np.diff(v).min()))))
    gamma = np.linspace(0, 180, int(round(180 / step)) + 1)
    phi = np.linspace(0, 360, int(round(360 / step)), endpoint=False)
    gg, pp = np.meshgrid(np.radians(gamma), np.radians(phi), indexing="ij")
    x, y, n = np.sin(gg) * np.cos(pp), np.sin(gg) * np.sin(pp), np.cos(gg)
    hb = np.degrees(np.arcsin(np.clip(y, -1, 1)))
    vb = np.degrees(np.arctan2(x, n))
    interp = RegularGridInterpolator((h, v), c, bounds_error=False, fill_value=0.0)
    out = interp(np.stack([hb.ravel(), vb.ravel()], axis=1)).reshape(gg.shape)
    out[np.abs(vb) > 90 + ANGLE_TOL_DEG] = 0.0
    out[0, :] = out[0].mean()
    out[-1, :] = out[-1].mean()
    return gamma, phi, np.maximum(out, 0.0)


# --- writing --------------------------------------------------------------------------------


def _num(x: float) -> str:
    return np.format_float_positional(float(x), unique=True, trim="-")


def _wrap(values, per_line: int = 10) -> list[str]:
    vals = [_num(x) for x in values]
    return [" ".join(vals[k : k + per_line]) for k in range(0, len(vals), per_line)]


def write_ies(
    source: Goniometric | PhotometricTable,
    path: str | Path,
    *,
    channel: str = "Y",
    units_per_candela: float = 1.0,
    symmetry: Symmetry = "full",
    keywords: dict[str, str] | None = None,
    issue_date: str | None = None,
) -> PhotometricTable:
    """Write an LM-63-2019 type C file; returns the table written.

    Parameters
    ----------
    source : a Goniometric (RGB, written as ``channel``) or a PhotometricTable (as is)
    channel : "Y" (luminance, Rec. 709 weights), "R", "G" or "B"
    units_per_candela : photo-radiance units x m^2 per candela (file cd = intensity / this)
    symmetry : fold a Goniometric to this symmetry (orbits averaged; the asymmetry removed is
        logged and stored as ``[_RELIGHT_ASYMMETRY]``)
    keywords : extra keywords, e.g. {"LUMINAIRE": "..."}; keys without brackets
    issue_date : the [ISSUEDATE] (default today, ISO format)
    """
    if isinstance(source, Goniometric):
        table = goniometric_to_table(source, channel, units_per_candela, symmetry)
    elif isinstance(source, PhotometricTable):
        table = source
    else:
        raise TypeError(f"write_ies takes a Goniometric or PhotometricTable, got {type(source)}")
    kw = {
        "TEST": "relight reconstruction",
        "TESTLAB": "relight (inverse radiosity from HDR photographs)",
        "ISSUEDATE": issue_date or _dt.date.today().isoformat(),
        "MANUFAC": "unknown",
    }
    for key, val in table.keywords.items():  # EULUMDAT text fields become IES keywords
        key = _FROM_LDT.get(key, key)
        if key != "_TEXT":
            kw[key if key.isupper() else "_" + key.upper()] = val
    kw.update({k.strip("[]").upper(): v for k, v in (keywords or {}).items()})
    out = ["IES:LM-63-2019"]
    for key, val in kw.items():
        parts = str(val).split("\n")
        out.append(f"[{key}] {parts[0]}".rstrip())
        out += [f"[MORE] {p}".rstrip() for p in parts[1:]]
    tilt = table.metadata.get("tilt")
    if tilt:
        out += [
            "TILT=INCLUDE",
            str(int(tilt["lamp_to_luminaire_geometry"])),
            str(len(tilt["angles_deg"])),
            *_wrap(tilt["angles_deg"]),
            *_wrap(tilt["factors"]),
        ]
    else:
        out.append("TILT=NONE")
    md = table.metadata
    n_lamps = int(md.get("n_lamps", 1)) if table.declared_lumens else 1
    lumens = table.declared_lumens / n_lamps if table.declared_lumens else -1
    g, p, c = table.gamma_deg, table.phi_deg, table.candela
    out.append(
        f"{n_lamps} {_num(lumens)} 1 {g.size} {p.size} 1 2 "
        f"{_num(md.get('width_m', 0))} {_num(md.get('length_m', 0))} {_num(md.get('height_m', 0))}"
    )
    out.append(f"1 1.00001 {_num(md.get('input_watts', 0))}")
    out += _wrap(g)
    out += _wrap(p)
    for j in range(p.size):
        out += _wrap(c[:, j])
    Path(path).write_text("\n".join(out) + "\n", encoding="ascii", errors="replace")
    log.info("wrote %s: %d x %d candela values", path, g.size, p.size)
    return table


def goniometric_to_table(
    gonio: Goniometric, channel: str = "Y", units_per_candela: float = 1.0, symmetry="full"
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
        "_RELIGHT_UNITS": _num(units_per_candela),
        "_RELIGHT_RGB": " ".join(_num(round(r, 9)) for r in ratio),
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
