"""IES LM-63 photometric files: read (1986/1991/1995/2002/2019), write (LM-63-2019, type C).

The goniometric of Grosch, Mueller and Kresse (2003, section 2.1) leaves the project as an IES
file, the format lighting tools exchange; vendor IES files come in as lights to insert.

Reading
-------
``read_ies(path) -> PhotometricTable`` (see ``relight.core.photometry``): keywords (``[MORE]``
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

import dataclasses
import datetime as _dt
import logging
import re
from pathlib import Path

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from relight.core.goniometric import ANGLE_TOL_DEG, Goniometric
from relight.core.photometry import (
    LDT_TO_IES_KEYWORDS,
    PhotometricFormatError,
    PhotometricTable,
    Symmetry,
    format_number,
    read_text,
    split_lines,
    table_to_write,
)

log = logging.getLogger(__name__)

TYPE_B_STEP_DEG = 1.0
"""Grid step of the type C table a type B file is resampled to (finer if the file is)."""
DEFAULT_VERSION = "LM-63-1986"
"""The version of a file without an ``IESNA`` version line."""


class IESFormatError(PhotometricFormatError):
    """A malformed or unsupported IES file; ``path`` and ``line`` (1-based) say where."""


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


@dataclasses.dataclass(frozen=True)
class _Preamble:
    """What precedes the numbers: the version, the keywords, and the TILT= line (0-based)."""

    version: str
    keywords: dict[str, str]
    tilt_at: int


@dataclasses.dataclass(frozen=True)
class _Numbers:
    """The two lines of numbers after the tilt (LM-63 fields, in file order) and their line."""

    n_lamps: int
    lumens_per_lamp: float
    multiplier: float
    n_v: int
    n_h: int
    ptype: int
    units: int
    width: float
    length: float
    height: float
    ballast: float
    second: float
    watts: float
    line: int


def read_ies(path: str | Path) -> PhotometricTable:
    """Read an IES LM-63 file into a type C ``PhotometricTable`` (see the module docstring)."""
    return parse_ies(read_text(path, IESFormatError), Path(path))


def _read_preamble(lines: list[str], path: str) -> _Preamble:
    """The version line and the keywords up to TILT= (``[MORE]`` continues the last one)."""
    version = DEFAULT_VERSION
    keywords: dict[str, str] = {}
    last_key = None
    for k, raw in enumerate(lines):
        s = raw.strip()
        if k == 0 and (s.upper().startswith("IES") and ("LM-63" in s.upper() or "91" in s)):
            version = s.split(":", 1)[1].strip() if ":" in s else s
            continue
        if s.upper().startswith("TILT"):
            return _Preamble(version, keywords, k)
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
    last = max((k + 1 for k, x in enumerate(lines) if x.strip()), default=1)
    raise IESFormatError("no TILT= line found", path, last)


def _read_tilt(tok: _Tokens, tilt_value: str, path: str, tilt_at: int) -> dict | None:
    """The TILT=INCLUDE table (None for TILT=NONE); a separate tilt file is an error."""
    if tilt_value.upper() == "INCLUDE":
        geometry = tok.take_int("tilt lamp-to-luminaire geometry")
        n_tilt = tok.take_int("number of tilt angles")
        return {
            "lamp_to_luminaire_geometry": geometry,
            "angles_deg": tok.take(n_tilt, "tilt angles").tolist(),
            "factors": tok.take(n_tilt, "tilt multiplying factors").tolist(),
        }
    if tilt_value.upper() != "NONE":
        raise IESFormatError(
            f"TILT={tilt_value} names a separate tilt file, which is not supported; "
            "inline its table with TILT=INCLUDE",
            path,
            tilt_at + 1,
        )
    return None


def _read_numbers(tok: _Tokens, path: str) -> _Numbers:
    """The two lines of numbers, checked: type C or B, at least one angle each way."""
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
    return _Numbers(
        n_lamps, lumens_per_lamp, multiplier, n_v, n_h, ptype, units,
        width, length, height, ballast, second, watts, header_line,
    )  # fmt: skip


def _read_table(tok: _Tokens, nums: _Numbers, path: str):
    """Vertical angles, horizontal angles, candela (Nh, Nv) as in the file, and the lines of
    the two angle lists."""
    n_v, n_h = nums.n_v, nums.n_h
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
    return v, h, cand, v_line, h_line


def _is_before_2002(version: str) -> bool:
    """Whether the file's version predates LM-63-2002 (its second factor is the ballast-lamp
    factor, applied to the candela values)."""
    year = re.search(r"(19|20)\d\d", version)
    return (int(year.group(0)) if year else 1991 if "91" in version else 1986) < 2002


def _metadata(nums: _Numbers, version: str, path: str, tilt: dict | None) -> dict:
    """The format details a ``PhotometricTable`` keeps of an IES file."""
    old = _is_before_2002(version)
    feet = 0.3048 if nums.units == 1 else 1.0
    return {
        "format": "IES",
        "version": version,
        "source": path,
        "photometric_type": "C" if nums.ptype == 1 else "B",
        "units": "feet" if nums.units == 1 else "meters",
        "width_m": nums.width * feet,
        "length_m": nums.length * feet,
        "height_m": nums.height * feet,
        "n_lamps": nums.n_lamps,
        "lumens_per_lamp": nums.lumens_per_lamp,
        "candela_multiplier": nums.multiplier,
        "ballast_factor": nums.ballast,
        ("ballast_lamp_factor" if old else "file_generation_type"): nums.second,
        "input_watts": nums.watts,
        "tilt": tilt,
    }


def parse_ies(text: str, path: str | Path = "<string>") -> PhotometricTable:
    """Parse the text of an IES file; ``path`` only names it in errors."""
    path = str(path)
    lines = split_lines(text)
    pre = _read_preamble(lines, path)
    tilt_line = lines[pre.tilt_at]
    tilt_value = tilt_line.split("=", 1)[1].strip() if "=" in tilt_line else ""
    tok = _Tokens(lines[pre.tilt_at + 1 :], pre.tilt_at + 2, path)
    tilt = _read_tilt(tok, tilt_value, path, pre.tilt_at)
    nums = _read_numbers(tok, path)
    v, h, cand, v_line, h_line = _read_table(tok, nums, path)

    # Apply the multipliers
    old = _is_before_2002(pre.version)
    cand = cand * (nums.multiplier * nums.ballast * (nums.second if old else 1.0))
    metadata = _metadata(nums, pre.version, path, tilt)
    lumens = nums.lumens_per_lamp
    declared = nums.n_lamps * lumens if lumens > 0 else None

    if nums.ptype == 1:
        sym = _type_c_symmetry(v, h, path, v_line, h_line)
        return PhotometricTable(v, h, cand.T.copy(), sym, declared, pre.keywords, metadata)
    gamma, phi, cand_c = type_b_to_c(h, v, cand, path=path, h_line=h_line, v_line=v_line)
    metadata["type_b"] = {"horizontal_deg": h, "vertical_deg": v, "candela": cand}
    return PhotometricTable(gamma, phi, cand_c, "full", declared, pre.keywords, metadata)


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


def type_b_to_c(
    h_deg: np.ndarray,
    v_deg: np.ndarray,
    cand_hv: np.ndarray,
    path: str = "<string>",
    h_line: int | None = None,
    v_line: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


# --- writing --------------------------------------------------------------------------------


def _wrap(values, per_line: int = 10) -> list[str]:
    vals = [format_number(x) for x in values]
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
    table = table_to_write(source, "write_ies", channel, units_per_candela, symmetry)
    kw = {
        "TEST": "relight reconstruction",
        "TESTLAB": "relight (inverse radiosity from HDR photographs)",
        "ISSUEDATE": issue_date or _dt.date.today().isoformat(),
        "MANUFAC": "unknown",
    }
    for key, val in table.keywords.items():  # EULUMDAT text fields become IES keywords
        key = LDT_TO_IES_KEYWORDS.get(key, key)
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
        f"{n_lamps} {format_number(lumens)} 1 {g.size} {p.size} 1 2 "
        + " ".join(format_number(md.get(k, 0)) for k in ("width_m", "length_m", "height_m"))
    )
    out.append(f"1 1.00001 {format_number(md.get('input_watts', 0))}")
    out += _wrap(g)
    out += _wrap(p)
    for j in range(p.size):
        out += _wrap(c[:, j])
    Path(path).write_text("\n".join(out) + "\n", encoding="ascii", errors="replace")
    log.info("wrote %s: %d x %d candela values", path, g.size, p.size)
    return table
