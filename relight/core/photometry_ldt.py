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
table came from an LDT file (its lamp sets, LORL and CFLI are kept). The downward flux
fraction is computed; the ten direct ratios (utilisation factors) are written as 0. A
``Goniometric`` is written as luminance Y or one channel (EULUMDAT is scalar and has no
keywords: the RGB ratios live only in the IES writer's keywords).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from relight.core.goniometric import (
    ANGLE_TOL_DEG,
    Goniometric,
    PhotometricTable,
    Symmetry,
    integrate_table,
)
from relight.core.photometry_ies import goniometric_to_table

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


class LDTFormatError(ValueError):
    """A malformed EULUMDAT file; ``path`` and ``line`` (1-based) say where."""

    def __init__(self, message: str, path: str | Path = "<string>", line: int | None = None):
        self.path, self.line, self.reason = str(path), line, message
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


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


def read_ldt(path: str | Path, lamp_set: int = 0) -> PhotometricTable:
    """Read a EULUMDAT file into a ``PhotometricTable`` in cd (see the module docstring)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise LDTFormatError(f"cannot read: {exc}", path) from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_ldt(text, path, lamp_set)


def parse_ldt(text: str, path: str | Path = "<string>", lamp_set: int = 0) -> PhotometricTable:
    """Parse the text of a EULUMDAT file; ``path`` only names it in errors."""
    path = str(path)
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    while lines and not lines[-1].strip():
        lines.pop()

    def field(k: int, what: str) -> str:
        if k >= len(lines):
            raise LDTFormatError(f"file ends before {what}", path, len(lines))
        return lines[k]

    # Read the header, one field per line
    h: dict = {}
    for k, name in enumerate(_HEADER):
        s = field(k, name)
        if name in _TEXT:
            h[name] = s.strip()
            continue
        v = _number(s, name, path, k + 1)
        if name in _INT:
            if v != round(v):
                raise LDTFormatError(f"{name} must be an integer, got {v}", path, k + 1)
            v = int(round(v))
        h[name] = v
    k = len(_HEADER)
    n_sets = int(_number(field(k, "number of lamp sets"), "number of lamp sets", path, k + 1))
    if not 1 <= n_sets <= 20:
        raise LDTFormatError(f"number of lamp sets must be 1..20, got {n_sets}", path, k + 1)
    k += 1
    sets = []
    for _ in range(n_sets):
        f = [field(k + j, "lamp set data") for j in range(6)]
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

    # Read the numbers: direct ratios, C angles, gamma angles, intensities
    toks = [(t, k + 1 + j) for j, s in enumerate(lines[k:]) for t in s.split()]
    mc, ng, isym = h["mc"], h["ng"], h["isym"]
    if isym not in _ISYM:
        raise LDTFormatError(f"Isym must be 0..4, got {isym}", path, 3)
    if mc < 1 or ng < 2:
        raise LDTFormatError(f"need Mc >= 1 and Ng >= 2, got Mc={mc}, Ng={ng}", path, 4)
    if (isym in (2, 3) and mc % 2) or (isym == 4 and mc % 4):
        raise LDTFormatError(f"Mc = {mc} does not divide as Isym = {isym} needs", path, 4)
    n_planes = {0: mc, 1: 1, 2: mc // 2 + 1, 3: mc // 2 + 1, 4: mc // 4 + 1}[isym]
    pos = 0

    def take(n: int, what: str) -> tuple[np.ndarray, int]:
        nonlocal pos
        if pos + n > len(toks):
            raise LDTFormatError(
                f"file ends after {len(toks) - pos} of the {n} {what}", path, len(lines)
            )
        vals = np.array([_number(t, what, path, ln) for t, ln in toks[pos : pos + n]])
        first = toks[pos][1]
        pos += n
        return vals, first

    direct_ratios, _ = take(10, "direct ratios")
    c_all, c_line = take(mc, "C-plane angles")
    gamma, g_line = take(ng, "gamma angles")
    detail = f"intensities ({n_planes} C-planes x {ng} gamma angles, Isym {isym})"
    inten, i_line = take(n_planes * ng, detail)
    if pos < len(toks):
        log.warning("%s: ignored %d tokens after the intensities", path, len(toks) - pos)
    if np.any(np.diff(gamma) <= 0) or gamma[0] < -ANGLE_TOL_DEG or gamma[-1] > 180.001:
        raise LDTFormatError("gamma angles must ascend within 0..180", path, g_line)
    if mc > 1 and np.any(np.diff(c_all) <= 0):
        raise LDTFormatError("C-plane angles must be strictly ascending", path, c_line)
    inten = inten.reshape(n_planes, ng)
    if not np.all(np.isfinite(inten)) or inten.min() < 0:
        raise LDTFormatError("intensities must be finite and non-negative", path, i_line)

    # Select the stored planes and bring them to the PhotometricTable convention
    sym = _ISYM[isym]
    if isym == 1:
        phi = np.array([0.0])
    elif isym == 3:
        stored = c_all[(3 * mc // 4 + np.arange(n_planes)) % mc]
        phi = (180.0 - stored) % 360.0  # mirror C -> 180 - C onto C90..C270
        order = np.argsort(phi)
        phi, inten = phi[order], inten[order]
    else:
        phi = c_all[:n_planes]
    want = {2: (0, 180), 3: (90, 270), 4: (0, 90)}.get(isym)
    if want and not (abs(phi[0] - want[0]) < 1e-3 and abs(phi[-1] - want[1]) < 1e-3):
        raise LDTFormatError(
            f"Isym {isym} needs stored C-planes {want[0]}..{want[1]}, the C angles give "
            f"{phi[0]:g}..{phi[-1]:g}",
            path,
            c_line,
        )
    if isym == 0 and (phi[0] < -ANGLE_TOL_DEG or phi[-1] >= 360.0 - ANGLE_TOL_DEG):
        raise LDTFormatError("Isym 0 needs C angles in [0, 360)", path, c_line)

    # Scale cd/klm to candela with the chosen lamp set
    if not 0 <= lamp_set < n_sets:
        raise LDTFormatError(f"lamp_set {lamp_set} not in the file's {n_sets} sets", path)
    flux = sets[lamp_set].flux_lm
    if flux <= 0:
        log.warning("%s: lamp set %d has flux %g: candela left in cd/klm", path, lamp_set, flux)
    scale = h["cfli"] * (flux / 1000.0 if flux > 0 else 1.0)
    metadata = {
        "format": "LDT",
        "source": path,
        **{k: v for k, v in h.items() if k not in _TEXT},
        "lamp_sets": sets,
        "lamp_set": lamp_set,
        "direct_ratios": direct_ratios.tolist(),
        "lor": h["lorl_percent"] / 100.0,
        "candela_scale": "cd" if flux > 0 else "cd/klm",
        "width_m": h["width_mm"] / 1000.0,
        "length_m": h["length_mm"] / 1000.0,
        "height_m": h["height_mm"] / 1000.0,
    }
    keywords = {k: h[k] for k in _TEXT if h[k]}
    declared = flux if flux > 0 else None
    return PhotometricTable(gamma, phi, (inten * scale).T.copy(), sym, declared, keywords, metadata)


# --- writing --------------------------------------------------------------------------------


def _num(x: float) -> str:
    return np.format_float_positional(float(x), unique=True, trim="-")


def _step(a: np.ndarray) -> float:
    """The constant spacing of ``a``, or 0 (the EULUMDAT code for non-equidistant)."""
    if a.size < 2:
        return 0.0
    d = np.diff(a)
    return float(d[0]) if np.allclose(d, d[0], rtol=0, atol=1e-9) else 0.0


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
    if isinstance(source, Goniometric):
        table = goniometric_to_table(source, channel, units_per_candela)
    elif isinstance(source, PhotometricTable):
        table = source
    else:
        raise TypeError(f"write_ldt takes a Goniometric or PhotometricTable, got {type(source)}")
    md = table.metadata
    p_full, c_full = table.expanded()
    isym = {v: k for k, v in _ISYM.items()}[table.symmetry]
    mc = p_full.size
    if isym == 3 and not (
        mc % 4 == 0 and abs(p_full[3 * mc // 4] - 270) < 1e-6 and abs(p_full[mc // 4] - 90) < 1e-6
    ):
        log.warning("C angles do not split as Isym 3 needs: writing Isym 0")
        isym = 0
    stored = {
        0: np.arange(mc),
        1: np.array([0]),
        2: np.arange(mc // 2 + 1),
        3: (3 * mc // 4 + np.arange(mc // 2 + 1)) % mc,
        4: np.arange(mc // 4 + 1),
    }[isym]
    g = table.gamma_deg
    flux = float(integrate_table(g, p_full, c_full).value)
    down = float(integrate_table(g, p_full, c_full * (g < 90.0)[:, None]).value)
    if md.get("format") == "LDT" and md.get("candela_scale") == "cd":
        sets = list(md["lamp_sets"])
        cfli, lorl = md["cfli"], md["lorl_percent"]
        lamp_flux = sets[md.get("lamp_set", 0)].flux_lm
    else:
        lamp_flux = flux if flux > 0 else 1000.0
        sets = [LampSet(1, "relight reconstruction", lamp_flux, "", "", 0.0)]
        cfli, lorl = 1.0, 100.0
    rel = c_full[:, stored] / (cfli * lamp_flux / 1000.0)

    def text(key: str, default: str = "") -> str:
        ies = {"company": "MANUFAC", "luminaire_name": "LUMINAIRE"}
        ies |= {"luminaire_number": "LUMCAT", "report_number": "TEST"}
        val = table.keywords.get(key) or table.keywords.get(ies.get(key, ""), default)
        return str(val).replace("\n", " ")[:78]

    def mm(key: str, metres: str) -> float:
        return float(md.get(key, md.get(metres, 0.0) * 1000.0))

    rows = [
        text("company", company),
        str(int(md.get("ityp", 1 if isym == 1 else 0 if isym == 0 else 3))),
        str(isym),
        str(mc),
        _num(_step(p_full)),
        str(g.size),
        _num(_step(g)),
        text("report_number"),
        text("luminaire_name", luminaire_name),
        text("luminaire_number"),
        text("file_name", Path(path).name),
        text("date_user"),
        _num(mm("length_mm", "length_m")),
        _num(mm("width_mm", "width_m")),
        _num(mm("height_mm", "height_m")),
        *(_num(md.get(k, 0.0)) for k in _HEADER[15:21]),
        _num(100.0 * down / flux if flux > 0 else 0.0),
        _num(lorl),
        _num(cfli),
        _num(md.get("tilt_deg", 0.0)),
        str(len(sets)),
    ]
    for s in sets:
        rows += [
            str(s.n_lamps),
            s.lamp_type,
            _num(s.flux_lm),
            s.colour_temperature,
            s.colour_rendering,
            _num(s.watts),
        ]
    rows += [_num(x) for x in md.get("direct_ratios", [0.0] * 10)]
    rows += [_num(x) for x in p_full] + [_num(x) for x in g]
    rows += [_num(x) for x in rel.T.ravel()]
    Path(path).write_text("\r\n".join(rows) + "\r\n", encoding="latin-1", errors="replace")
    log.info("wrote %s: Isym %d, %d C-planes x %d gamma angles", path, isym, mc, g.size)
    return table
