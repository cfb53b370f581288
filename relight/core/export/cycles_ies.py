"""An IES file re-indexed for Blender Cycles' horizontal-angle convention.

LM-63 type C (and :mod:`relight.core.goniometric`): in the luminaire frame, a direction
``d = (sin g cos p, sin g sin p, -cos g)`` has horizontal angle ``p`` counter-clockwise from
+x seen from above. Cycles (``intern/cycles/kernel/svm/ies.h``) looks a direction ``d`` in the
light's object space up at vertical ``acos(-d.z)`` (the same gamma) and horizontal
``h = atan2(d.x, d.y) + pi``: clockwise from the light's -y. For our direction that is
``h = atan2(cos p, sin p) + pi = 270 deg - p`` (mod 360), so the file Cycles must read holds,
at its horizontal angle h, our intensity at ``p = 270 - h``. A light placed with its object
axes equal to the luminaire axes (rows of ``luminaire_from_world``) then emits our table.

Cycles scales every value by the candela multiplier x ballast factor x the third number of
that line (LM-63-2019's file-generation type, 1.00001 in our files) x 4 pi / 177.83; see
:func:`cycles_watts_per_candela`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from relight.core.photometry import PhotometricTable
from relight.core.photometry_ies import write_ies

CYCLES_CANDELA_TO_WATT = 0.0706650768394
"""Cycles' factor on IES values (``util/ies.cpp``: 4 pi / 177.83, D65 efficacy 177.83 lm/W)."""
FILE_GENERATION_FACTOR = 1.00001
"""The second number of the line after the lamp line in our files, which Cycles multiplies in
(as the pre-2002 ballast-lamp factor)."""


def cycles_horizontal_from_lm63(phi_deg: np.ndarray) -> np.ndarray:
    """Cycles' horizontal angle (deg, [0, 360)) of LM-63 horizontal angles ``phi_deg``."""
    return np.mod(270.0 - np.asarray(phi_deg, float), 360.0)


def cycles_table(table: PhotometricTable) -> PhotometricTable:
    """The table Cycles must read: full 0..360 horizontal angles on the source's grid, each
    holding the source's (periodically, linearly interpolated) value at ``270 - h``."""
    phi, cand = table.expanded()
    if phi.size == 1:  # rotational: every convention agrees
        return table
    h = phi
    src = np.mod(270.0 - h, 360.0)
    closed_phi = np.concatenate([phi, [phi[0] + 360.0]])
    closed = np.hstack([cand, cand[:, :1]])
    out = np.stack([np.interp(src, closed_phi, row) for row in closed])
    h_closed = np.concatenate([h, [360.0]])
    out = np.hstack([out, out[:, :1]])
    kw = dict(table.keywords)
    kw["_RELIGHT_CONVENTION"] = "Cycles: horizontal h = atan2(x, y) + 180 deg (= 270 - LM-63 C)"
    return PhotometricTable(
        table.gamma_deg.copy(), h_closed, out, "full", table.declared_lumens, kw,
        dict(table.metadata),
    )  # fmt: skip


def write_cycles_ies(table: PhotometricTable, path: Path) -> PhotometricTable:
    """Write :func:`cycles_table` of ``table`` as an IES file; returns what was written."""
    out = cycles_table(table)
    write_ies(out, path, keywords={"LUMINAIRE": "relight reconstruction, for Blender Cycles"})
    return out


def cycles_watts_per_candela() -> float:
    """Point-light power (W) that makes a light's radiant intensity (W/sr) equal the file's
    candela value: Cycles' point light emits P / (4 pi) x the IES node's factor per sr
    (``eval_fac = 1 / (4 pi)`` in ``kernel/light/point.h``) and that factor is candela x
    ``FILE_GENERATION_FACTOR`` x ``CYCLES_CANDELA_TO_WATT``. Times the photographs' units per
    candela, it is the power that renders the photographs' radiance."""
    return 4.0 * math.pi / (CYCLES_CANDELA_TO_WATT * FILE_GENERATION_FACTOR)
