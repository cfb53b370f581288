"""EULUMDAT (.ldt) photometric files: read all symmetries (Isym 0-4) and lamp sets, and write.

The European counterpart of IES LM-63 for the light goniometrics of Grosch, Mueller and
Kresse (2003, section 2.1); both readers give the same ``PhotometricTable``
(``relight.core.goniometric``), so the rest of the project never sees the file format.

Reading
-------
Lines 1-25 and the lamp sets are read one field per line (text fields may be empty); from the
direct ratios on, numbers are read as whitespace-separated tokens (one per line is the
standard, several per line are accepted; a decimal comma is accepted everywhere). Intensities
are stored in cd/klm: ``candela = I * CFLI * flux(lamp set) / 1000`` with the lamp set chosen by
``lamp_set`` (default the first). C-planes are stored per ``Isym`` as the standard says:

====  ==========================================  =======================================
Isym  stored C-planes (of the Mc listed)          ``PhotometricTable.symmetry``
====  ==========================================  =======================================
0     all, C0 .. <C360                            ``full``
1     one                                         ``rotational``
2     C0 .. C180 (Mc/2 + 1 planes)                ``bilateral_0_180``
3     C270 .. C360 = C0 .. C90 (Mc1 = 3 Mc/4 + 1)  ``bilateral_90_270`` (mirrored by
                                                  C -> 180 - C to C90 .. C270)
4     C0 .. C90 (Mc/4 + 1 planes)                 ``quadrant``
====  ==========================================  =======================================

C angles are used as IES horizontal angles (C0 = luminaire +x, C90 = +y), gamma as the IES
vertical angle (0 = nadir). Errors are ``LDTFormatError`` naming the file and the line.

Writing
-------
``write_ldt(gonio_or_table, path)`` writes one value per line, intensities in cd/klm relative to
a single lamp set whose flux is the table's own luminous flux (LORL 100 %, CFLI 1) unless the
table came from an LDT file (its lamp sets, LORL and CFLI are kept). A recovered light's table
(:func:`relight.core.photometry.light_table`) says its scale: relative photometry in the lamp
type (26b) and the photographs' units per candela in line 12, absolute photometry by a lamp
count of -1. The downward flux
fraction is computed; the ten direct ratios (utilisation factors) are written as 0. A
``Goniometric`` is written as luminance Y or one channel (EULUMDAT is scalar and has no
keywords: the RGB ratios live only in the IES writer's keywords).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from relight.core.goniometric import ANGLE_TOL_DEG, Goniometric, integrate_table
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

_HEADER = [
    "company",
    "ityp",
    "isym",
    "mc",
    "dc",
    "ng",
    "dg",
    "report_number",
    "luminaire_name",
    "luminaire_number",
    "file_name",
    "date_user",
    "length_mm",
    "width_mm",
    "height_mm",
    "luminous_length_mm",
    "luminous_width_mm",
    "luminous_height_c0_mm",
    "luminous_height_c90_mm",
    "luminous_height_c180_mm",
    "luminous_height_c270_mm",
    "dff_percent",
    "lorl_percent",
    "cfli",
    "tilt_deg",
]
_TEXT = {"company", "report_number", "luminaire_name", "luminaire_number", "file_name", "date_user"}
_INT = {"ityp", "isym", "mc", "ng"}
_ISYM: dict[int, Symmetry] = {
    0: "full",
    1: "rotational",
    2: "bilateral_0_180",
    3: "bilateral_90_270",
    4: "quadrant",
}
_STORED_RANGE = {2: (0, 180), 3: (90, 270), 4: (0, 90)}
"""The C-plane range (after Isym 3's mirroring) the stored planes of an Isym must span."""


class LDTFormatError(PhotometricFormatError):
    """A malformed EULUMDAT file; ``path`` and ``line`` (1-based) say where."""


@dataclasses.dataclass(frozen=True)
class LampSet:
    """One standard set of lamps (lines 26a-26f): ``n_lamps`` < 0 marks absolute photometry."""

    n_lamps: int
    lamp_type: str
    flux_lm: float
    colour_temperature: str
    colour_rendering: str
    watts: float


def _number(text: str, what: str, path: str, line: int) -> float:
    try:
        return float(text.strip().replace(",", "."))
    except ValueError:
        msg = f"expected a number for {what}, got {text.strip()!r}"
        raise LDTFormatError(msg, path, line) from None


class _Lines:
    """The file's lines (trailing blank ones dropped), read one field per line."""

    def __init__(self, text: str, path: str) -> None:
        self.lines = split_lines(text)
        while self.lines and not self.lines[-1].strip():
            self.lines.pop()
        self.path = path

    def field(self, k: int, what: str) -> str:
        if k >= len(self.lines):
            raise LDTFormatError(f"file ends before {what}", self.path, len(self.lines))
        return self.lines[k]


class _Tokens:
    """The numbers from a line on, whitespace-separated, each with its line number."""

    def __init__(self, lines: _Lines, first: int) -> None:
        self.items = [
            (t, first + 1 + j) for j, s in enumerate(lines.lines[first:]) for t in s.split()
        ]
        self.pos, self.path, self.n_lines = 0, lines.path, len(lines.lines)

    def take(self, n: int, what: str) -> tuple[np.ndarray, int]:
        """The next n numbers and the line of the first."""
        if self.pos + n > len(self.items):
            raise LDTFormatError(
                f"file ends after {len(self.items) - self.pos} of the {n} {what}",
                self.path,
                self.n_lines,
            )
        part = self.items[self.pos : self.pos + n]
        vals = np.array([_number(t, what, self.path, ln) for t, ln in part])
        self.pos += n
        return vals, part[0][1]


def read_ldt(path: str | Path, lamp_set: int = 0) -> PhotometricTable:
    """Read a EULUMDAT file into a ``PhotometricTable`` in cd (see the module docstring)."""
    return parse_ldt(read_text(path, LDTFormatError), Path(path), lamp_set)


def _read_header(lines: _Lines) -> dict:
    """Lines 1-25, one field per line: text fields stripped, numbers parsed."""
    h: dict = {}
    for k, name in enumerate(_HEADER):
        s = lines.field(k, name)
        if name in _TEXT:
            h[name] = s.strip()
            continue
        v = _number(s, name, lines.path, k + 1)
        if name in _INT:
            if v != round(v):
                raise LDTFormatError(f"{name} must be an integer, got {v}", lines.path, k + 1)
            v = int(round(v))
        h[name] = v
    return h


def _read_lamp_sets(lines: _Lines, k: int) -> tuple[list[LampSet], int]:
    """The lamp sets from line k + 1 (their count, then six lines each), and the next line."""
    path = lines.path
    what = "number of lamp sets"
    n_sets = int(_number(lines.field(k, what), what, path, k + 1))
    if not 1 <= n_sets <= 20:
        raise LDTFormatError(f"number of lamp sets must be 1..20, got {n_sets}", path, k + 1)
    k += 1
    sets = []
    for _ in range(n_sets):
        f = [lines.field(k + j, "lamp set data") for j in range(6)]
        sets.append(
            LampSet(
                n_lamps=int(_number(f[0], "number of lamps", path, k + 1)),
                lamp_type=f[1].strip(),
                flux_lm=_number(f[2], "lamp flux", path, k + 3),
                colour_temperature=f[3].strip(),
                colour_rendering=f[4].strip(),
                watts=_number(f[5], "lamp wattage", path, k + 6),
            )
        )
        k += 6
    return sets, k


def _check_layout(h: dict, path: str) -> int:
    """The number of stored C-planes, after checking Isym, Mc and Ng agree."""
    mc, ng, isym = h["mc"], h["ng"], h["isym"]
    if isym not in _ISYM:
        raise LDTFormatError(f"Isym must be 0..4, got {isym}", path, 3)
    if mc < 1 or ng < 2:
        raise LDTFormatError(f"need Mc >= 1 and Ng >= 2, got Mc={mc}, Ng={ng}", path, 4)
    if (isym in (2, 3) and mc % 2) or (isym == 4 and mc % 4):
        raise LDTFormatError(f"Mc = {mc} does not divide as Isym = {isym} needs", path, 4)
    return {0: mc, 1: 1, 2: mc // 2 + 1, 3: mc // 2 + 1, 4: mc // 4 + 1}[isym]


def _stored_planes(h: dict, c_all, inten, path: str, c_line: int):
    """The stored planes' C angles in the ``PhotometricTable`` convention (Isym 3 mirrored by
    C -> 180 - C onto C90..C270) and their intensities, checked against the Isym's range."""
    mc, isym, n_planes = h["mc"], h["isym"], len(inten)
    if isym == 1:
        phi = np.array([0.0])
    elif isym == 3:
        stored = c_all[(3 * mc // 4 + np.arange(n_planes)) % mc]
        phi = (180.0 - stored) % 360.0  # mirror C -> 180 - C onto C90..C270
        order = np.argsort(phi)
        phi, inten = phi[order], inten[order]
    else:
        phi = c_all[:n_planes]
    want = _STORED_RANGE.get(isym)
    if want and not (abs(phi[0] - want[0]) < 1e-3 and abs(phi[-1] - want[1]) < 1e-3):
        raise LDTFormatError(
            f"Isym {isym} needs stored C-planes {want[0]}..{want[1]}, the C angles give "
            f"{phi[0]:g}..{phi[-1]:g}",
            path,
            c_line,
        )
    if isym == 0 and (phi[0] < -ANGLE_TOL_DEG or phi[-1] >= 360.0 - ANGLE_TOL_DEG):
        raise LDTFormatError("Isym 0 needs C angles in [0, 360)", path, c_line)
    return phi, inten


def _metadata(h: dict, path: str, sets: list[LampSet], lamp_set: int, ratios, flux) -> dict:
    """The format details a ``PhotometricTable`` keeps of a EULUMDAT file."""
    return {
        "format": "LDT",
        "source": path,
        **{k: v for k, v in h.items() if k not in _TEXT},
        "lamp_sets": sets,
        "lamp_set": lamp_set,
        "direct_ratios": ratios.tolist(),
        "lor": h["lorl_percent"] / 100.0,
        "candela_scale": "cd" if flux > 0 else "cd/klm",
        "width_m": h["width_mm"] / 1000.0,
        "length_m": h["length_mm"] / 1000.0,
        "height_m": h["height_mm"] / 1000.0,
    }


def parse_ldt(text: str, path: str | Path = "<string>", lamp_set: int = 0) -> PhotometricTable:
    """Parse the text of a EULUMDAT file; ``path`` only names it in errors."""
    path = str(path)
    lines = _Lines(text, path)
    h = _read_header(lines)
    sets, k = _read_lamp_sets(lines, len(_HEADER))

    # Read the numbers: direct ratios, C angles, gamma angles, intensities
    n_planes = _check_layout(h, path)
    ng = h["ng"]
    tok = _Tokens(lines, k)
    direct_ratios, _ = tok.take(10, "direct ratios")
    c_all, c_line = tok.take(h["mc"], "C-plane angles")
    gamma, g_line = tok.take(ng, "gamma angles")
    detail = f"intensities ({n_planes} C-planes x {ng} gamma angles, Isym {h['isym']})"
    inten, i_line = tok.take(n_planes * ng, detail)
    if tok.pos < len(tok.items):
        log.warning("%s: ignored %d tokens after the intensities", path, len(tok.items) - tok.pos)
    if np.any(np.diff(gamma) <= 0) or gamma[0] < -ANGLE_TOL_DEG or gamma[-1] > 180.001:
        raise LDTFormatError("gamma angles must ascend within 0..180", path, g_line)
    if h["mc"] > 1 and np.any(np.diff(c_all) <= 0):
        raise LDTFormatError("C-plane angles must be strictly ascending", path, c_line)
    inten = inten.reshape(n_planes, ng)
    if not np.all(np.isfinite(inten)) or inten.min() < 0:
        raise LDTFormatError("intensities must be finite and non-negative", path, i_line)
    phi, inten = _stored_planes(h, c_all, inten, path, c_line)

    # Scale cd/klm to candela with the chosen lamp set
    if not 0 <= lamp_set < len(sets):
        raise LDTFormatError(f"lamp_set {lamp_set} not in the file's {len(sets)} sets", path)
    flux = sets[lamp_set].flux_lm
    if flux <= 0:
        log.warning("%s: lamp set %d has flux %g: candela left in cd/klm", path, lamp_set, flux)
    scale = h["cfli"] * (flux / 1000.0 if flux > 0 else 1.0)
    metadata = _metadata(h, path, sets, lamp_set, direct_ratios, flux)
    keywords = {k: h[k] for k in _TEXT if h[k]}
    declared = flux if flux > 0 else None
    sym = _ISYM[h["isym"]]
    return PhotometricTable(gamma, phi, (inten * scale).T.copy(), sym, declared, keywords, metadata)


# --- writing --------------------------------------------------------------------------------


def _step(a: np.ndarray) -> float:
    """The constant spacing of ``a``, or 0 (the EULUMDAT code for non-equidistant)."""
    if a.size < 2:
        return 0.0
    d = np.diff(a)
    return float(d[0]) if np.allclose(d, d[0], rtol=0, atol=1e-9) else 0.0


@dataclasses.dataclass(frozen=True)
class _LampPhotometry:
    """What a written file's intensities (cd/klm) are relative to: its lamp sets, the flux of
    the one used, the light output ratio (%) and the intensity conversion factor CFLI."""

    sets: list[LampSet]
    lamp_flux: float
    lorl: float
    cfli: float


def _write_isym(table: PhotometricTable, p_full: np.ndarray) -> int:
    """The Isym of the table's symmetry; 0 where its C angles don't split as Isym 3 needs."""
    isym = {v: k for k, v in _ISYM.items()}[table.symmetry]
    mc = p_full.size
    if isym == 3 and not (
        mc % 4 == 0 and abs(p_full[3 * mc // 4] - 270) < 1e-6 and abs(p_full[mc // 4] - 90) < 1e-6
    ):
        log.warning("C angles do not split as Isym 3 needs: writing Isym 0")
        isym = 0
    return isym


def _stored_indices(isym: int, mc: int) -> np.ndarray:
    """Indices into the full C-planes of those an Isym stores, in file order."""
    return {
        0: np.arange(mc),
        1: np.array([0]),
        2: np.arange(mc // 2 + 1),
        3: (3 * mc // 4 + np.arange(mc // 2 + 1)) % mc,
        4: np.arange(mc // 4 + 1),
    }[isym]


def _lamp_photometry(table: PhotometricTable, flux: float) -> _LampPhotometry:
    """The lamp sets of a table read from an LDT file in cd; else one lamp set of the table's
    own flux (LORL 100 %, CFLI 1)."""
    md = table.metadata
    if md.get("format") == "LDT" and md.get("candela_scale") == "cd":
        sets = list(md["lamp_sets"])
        return _LampPhotometry(
            sets, sets[md.get("lamp_set", 0)].flux_lm, md["lorl_percent"], md["cfli"]
        )
    lamp_flux = flux if flux > 0 else 1000.0
    n_lamps, lamp_type = 1, "relight reconstruction"
    photometry = table.keywords.get("_RELIGHT_PHOTOMETRY")
    if photometry == "relative":  # a flux the photographs cannot give: say so (26b)
        lamp_type = "relative: uncalibrated photos"
    elif photometry == "absolute":  # a negative lamp count marks absolute photometry
        n_lamps, lamp_type = -1, "absolute photometry"
    sets = [LampSet(n_lamps, lamp_type, lamp_flux, "", "", 0.0)]
    return _LampPhotometry(sets, lamp_flux, 100.0, 1.0)


def _header_rows(
    table: PhotometricTable, path: str | Path, isym: int, p_full: np.ndarray, names: dict
) -> list[str]:
    """Lines 1-21 of the file: identity, symmetry, grid, dimensions (``names``: the default
    company and luminaire name)."""
    md, g = table.metadata, table.gamma_deg

    def text(key: str, default: str = "") -> str:
        val = table.keywords.get(key) or table.keywords.get(
            LDT_TO_IES_KEYWORDS.get(key, ""), default
        )
        return str(val).replace("\n", " ")[:78]

    def mm(key: str, metres: str) -> float:
        return float(md.get(key, md.get(metres, 0.0) * 1000.0))

    return [
        text("company", names["company"]),
        str(int(md.get("ityp", 1 if isym == 1 else 0 if isym == 0 else 3))),
        str(isym),
        str(p_full.size),
        format_number(_step(p_full)),
        str(g.size),
        format_number(_step(g)),
        text("report_number"),
        text("luminaire_name", names["luminaire_name"]),
        text("luminaire_number"),
        text("file_name", Path(path).name),
        text("date_user", _scale_note(table)),
        format_number(mm("length_mm", "length_m")),
        format_number(mm("width_mm", "width_m")),
        format_number(mm("height_mm", "height_m")),
        *(format_number(md.get(k, 0.0)) for k in _HEADER[15:21]),
    ]


def _scale_note(table: PhotometricTable) -> str:
    """Line 12 of a written light: the photographs' scale (``_RELIGHT_UNITS``), since
    EULUMDAT has no keywords to hold it."""
    units = table.keywords.get("_RELIGHT_UNITS")
    if units is None:
        return ""
    kind = table.keywords.get("_RELIGHT_PHOTOMETRY", "")
    return f"relight {kind} photometry: {units} photo units m2 per cd".replace("  ", " ")


def _lamp_rows(sets: list[LampSet]) -> list[str]:
    """The lamp sets' count and six lines each."""
    rows = [str(len(sets))]
    for s in sets:
        rows += [
            str(s.n_lamps),
            s.lamp_type,
            format_number(s.flux_lm),
            s.colour_temperature,
            s.colour_rendering,
            format_number(s.watts),
        ]
    return rows


def write_ldt(
    source: Goniometric | PhotometricTable,
    path: str | Path,
    *,
    channel: str = "Y",
    units_per_candela: float = 1.0,
    company: str = "relight",
    luminaire_name: str = "relight reconstruction",
) -> PhotometricTable:
    """Write a EULUMDAT file (see the module docstring); returns the table written."""
    table = table_to_write(source, "write_ldt", channel, units_per_candela)
    p_full, c_full = table.expanded()
    isym = _write_isym(table, p_full)
    g = table.gamma_deg
    flux = float(integrate_table(g, p_full, c_full).value)
    down = float(integrate_table(g, p_full, c_full * (g < 90.0)[:, None]).value)
    lamps = _lamp_photometry(table, flux)
    rel = c_full[:, _stored_indices(isym, p_full.size)] / (lamps.cfli * lamps.lamp_flux / 1000.0)
    names = {"company": company, "luminaire_name": luminaire_name}
    rows = _header_rows(table, path, isym, p_full, names)
    rows += [
        format_number(100.0 * down / flux if flux > 0 else 0.0),
        format_number(lamps.lorl),
        format_number(lamps.cfli),
        format_number(table.metadata.get("tilt_deg", 0.0)),
    ]
    rows += _lamp_rows(lamps.sets)
    rows += [format_number(x) for x in table.metadata.get("direct_ratios", [0.0] * 10)]
    rows += [format_number(x) for x in p_full] + [format_number(x) for x in g]
    rows += [format_number(x) for x in rel.T.ravel()]
    Path(path).write_text("\r\n".join(rows) + "\r\n", encoding="latin-1", errors="replace")
    log.info("wrote %s: Isym %d, %d C-planes x %d gamma angles", path, isym, p_full.size, g.size)
    return table
