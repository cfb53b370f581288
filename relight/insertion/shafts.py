"""Haines-Wallace shafts between boxes, and the tests that cull boxes and triangles with them.

Grosch, Müller, Kresse 2003 (section 3.2) recompute a pixel's direct light only if the virtual
object meets the *pixel shaft*, the volume between the pixel's visible 3D point and the light;
the shafts are those of Haines & Wallace 1991 ("Shaft culling for efficient ray-traced
radiosity"): the convex hull of two axis-aligned boxes, bounded by the boxes' union box and by
planes through the edges where one box sticks out on one axis and the other on another axis.
Every such plane has both boxes on its inner side, so the shaft contains the hull: a test that
finds an object outside it is conservative (the object misses every segment from the first
box to the second). The hierarchy of pixel-block shafts over a view is
:mod:`relight.insertion.shaft_hierarchy`, its query :mod:`relight.insertion.shaft_query`.

=====================  ============================================================
``Shafts``             N shafts: union boxes (N, 3) and up to 12 planes each
``make_shafts``        shafts between boxes (N, 3) and a box (3,) or (N, 3)
``boxes_outside``      (N, M) bool: box m lies wholly outside shaft n
``triangles_outside``  (N, T) bool: triangle t lies wholly outside shaft n
``pairs_outside``      (P,) bool: triangle p lies wholly outside shaft p
=====================  ============================================================

Conventions: metres, world frame. A plane is ``n . x <= d`` inside, ``n`` unit, in the plane
of two axes (the third axis is free); unused plane slots have ``n = 0, d = 0`` and never cull.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

AXIS_PAIRS = ((0, 1), (0, 2), (1, 2))
"""The axis pairs (i, j) a Haines-Wallace plane can span (it is parallel to the third axis)."""

MAX_PLANES = 12
"""3 axis pairs x 4 corner combinations: the most planes a shaft of two boxes can need."""

PAIRS_PER_CHUNK = 200_000
"""Shaft-triangle pairs evaluated per NumPy batch (bounds temporary memory to ~100 MB)."""


class ShaftError(ValueError):
    """Bad input to shaft construction or a hierarchy query (shapes, NaN, empty boxes)."""


@dataclass(frozen=True)
class Shafts:
    """N shafts between pairs of axis-aligned boxes.

    Attributes
    ----------
    box_min, box_max : float64 (N, 3), metres: the union box of each pair
    normal : float64 (N, MAX_PLANES, 3): unit plane normals (outward), 0 for unused slots
    offset : float64 (N, MAX_PLANES): d of ``n . x <= d`` (inside), 0 for unused slots
    """

    box_min: np.ndarray
    box_max: np.ndarray
    normal: np.ndarray
    offset: np.ndarray

    def __len__(self) -> int:
        return int(self.box_min.shape[0])

    def take(self, index: np.ndarray) -> Shafts:
        """The shafts at ``index`` (an integer or boolean index array)."""
        index = np.asarray(index)
        if index.dtype == bool:
            index = np.flatnonzero(index)
        return Shafts(*(np.take(a, index, axis=0) for a in self._arrays()))

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return self.box_min, self.box_max, self.normal, self.offset

    @property
    def plane_count(self) -> np.ndarray:
        """int (N,): planes each shaft uses (besides its union box)."""
        return (np.abs(self.normal).sum(axis=2) > 0).sum(axis=1)


def _boxes(lo: np.ndarray, hi: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if lo.shape != hi.shape or lo.shape[-1:] != (3,) or lo.ndim > 2:
        raise ShaftError(
            f"{what}: min and max must both be (3,) or (N, 3), got {lo.shape}, {hi.shape}"
        )
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ShaftError(f"{what}: box corners must be finite")
    if (lo > hi).any():
        raise ShaftError(f"{what}: a box has min > max (empty box)")
    return lo, hi


def make_shafts(
    a_min: np.ndarray, a_max: np.ndarray, b_min: np.ndarray, b_max: np.ndarray
) -> Shafts:
    """Haines-Wallace shafts between boxes A (N, 3) and B (3,) or (N, 3).

    Parameters
    ----------
    a_min, a_max : float (N, 3), metres: the first boxes (e.g. pixel blocks' points)
    b_min, b_max : float (3,) or (N, 3), metres: the second box(es) (e.g. the light's box)

    Returns
    -------
    Shafts of N pairs.

    Raises
    ------
    ShaftError
        Wrong shapes, non-finite corners, or a box with min > max.
    """
    a_lo, a_hi = _boxes(a_min, a_max, "box A")
    b_lo, b_hi = _boxes(b_min, b_max, "box B")
    a_lo, a_hi = np.atleast_2d(a_lo), np.atleast_2d(a_hi)
    n = a_lo.shape[0]
    b_lo = np.broadcast_to(b_lo, (n, 3))
    b_hi = np.broadcast_to(b_hi, (n, 3))
    ext_a = np.stack([a_lo, a_hi])  # side 0: min faces, side 1: max faces; (2, n, 3)
    ext_b = np.stack([b_lo, b_hi])
    # Which box alone bounds each face of the union box (neither on a tie)
    a_owns = np.stack([a_lo < b_lo, a_hi > b_hi])
    b_owns = np.stack([b_lo < a_lo, b_hi > a_hi])
    # All 12 slots at once, (12, n): a plane joins the edges (face i of one box, face j of
    # the other)
    i, j, si, sj = _SLOT_I, _SLOT_J, _SLOT_SI, _SLOT_SJ
    need = (a_owns[si, :, i] & b_owns[sj, :, j]) | (b_owns[si, :, i] & a_owns[sj, :, j])
    p_i, p_j = ext_a[si, :, i], ext_a[sj, :, j]
    ni = ext_b[sj, :, j] - p_j
    nj = p_i - ext_b[si, :, i]
    # Orient it outward: towards the corner's side on both axes
    flip = ni * (2 * si - 1)[:, None] + nj * (2 * sj - 1)[:, None] < 0
    ni = np.where(flip, -ni, ni)
    nj = np.where(flip, -nj, nj)
    length = np.hypot(ni, nj)
    need &= length > 0
    scale = np.divide(1.0, length, out=np.zeros_like(length), where=need)
    slots = np.arange(MAX_PLANES)
    normal = np.zeros((n, MAX_PLANES, 3))
    normal[:, slots, _SLOT_I] = (ni * scale).T
    normal[:, slots, _SLOT_J] = (nj * scale).T
    offset = np.ascontiguousarray(((ni * p_i + nj * p_j) * scale).T)
    return Shafts(np.minimum(a_lo, b_lo), np.maximum(a_hi, b_hi), normal, offset)


_SLOT_I, _SLOT_J, _SLOT_SI, _SLOT_SJ = (
    np.array(c)
    for c in zip(
        *[(i, j, si, sj) for i, j in AXIS_PAIRS for si in (0, 1) for sj in (0, 1)], strict=True
    )
)
"""Axis pair and corner sides of each of the MAX_PLANES plane slots of a shaft."""


def box_list(box_min: np.ndarray, box_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Checked object boxes as float64 (M, 3) x 2 (a single box (3,) becomes M = 1).

    Raises
    ------
    ShaftError
        Wrong shapes, non-finite corners, or a box with min > max.
    """
    lo, hi = _boxes(box_min, box_max, "object box")
    return np.atleast_2d(lo), np.atleast_2d(hi)


def check_triangles(triangles: np.ndarray, what: str) -> np.ndarray:
    """float64 (T, 3, 3): ``triangles`` (world metres) as checked arrays.

    Raises
    ------
    ShaftError
        Not (T, 3, 3), or a non-finite vertex; the message names ``what``.
    """
    tri = np.asarray(triangles, dtype=np.float64)
    if tri.ndim != 3 or tri.shape[1:] != (3, 3) or not np.isfinite(tri).all():
        raise ShaftError(f"{what} must be finite (T, 3, 3), got {tri.shape}")
    return tri


def boxes_outside(shafts: Shafts, box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """Which boxes lie wholly outside which shafts.

    Parameters
    ----------
    shafts : Shafts (N)
    box_min, box_max : float (M, 3) or (3,), metres: the boxes tested (e.g. objects' bounds)

    Returns
    -------
    bool (N, M): True where box m misses the union box of shaft n or lies wholly on the
    outer side of one of its planes (so it meets no segment between the shaft's two boxes).
    """
    lo, hi = box_list(box_min, box_max)
    return _outside_arrays(shafts.box_min, shafts.box_max, shafts.normal, shafts.offset, lo, hi)


def nodes_outside(shafts: Shafts, node: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """bool (nodes, M): :func:`boxes_outside` of the shafts ``node`` (int (nodes,)) of
    ``shafts`` and boxes (M, 3) already checked by :func:`box_list` (a hierarchy walk checks
    its objects' boxes once, then tests them against every level)."""
    return _outside_arrays(
        np.take(shafts.box_min, node, axis=0),
        np.take(shafts.box_max, node, axis=0),
        np.take(shafts.normal, node, axis=0),
        np.take(shafts.offset, node, axis=0),
        lo,
        hi,
    )


def _outside_arrays(box_min, box_max, normal, offset, lo, hi) -> np.ndarray:
    """The test of :func:`boxes_outside` on the shafts' arrays and boxes (M, 3)."""
    # Outside the union box on some axis
    out = (lo[None, :, :] > box_max[:, None, :]).any(axis=2)
    out |= (hi[None, :, :] < box_min[:, None, :]).any(axis=2)
    # Outside a plane: its vertex nearest the inside is outside (the "n-vertex")
    pos = np.maximum(normal, 0.0)
    neg = np.minimum(normal, 0.0)
    nearest = np.einsum("npc,mc->nmp", pos, lo) + np.einsum("npc,mc->nmp", neg, hi)
    out |= (nearest > offset[:, None, :]).any(axis=2)
    return out


def _all_planes(shafts: Shafts) -> tuple[np.ndarray, np.ndarray]:
    """The union box's 6 faces and the shaft planes as (N, 6 + MAX_PLANES, 3) and (N, ...)."""
    n = len(shafts)
    eye = np.eye(3)
    box_n = np.concatenate([np.broadcast_to(eye, (n, 3, 3)), np.broadcast_to(-eye, (n, 3, 3))], 1)
    box_d = np.concatenate([shafts.box_max, -shafts.box_min], axis=1)
    return (
        np.concatenate([box_n, shafts.normal], axis=1),
        np.concatenate([box_d, shafts.offset], axis=1),
    )


def triangles_outside(shafts: Shafts, triangles: np.ndarray) -> np.ndarray:
    """Which triangles lie wholly outside which shafts (all three corners beyond one plane).

    Parameters
    ----------
    shafts : Shafts (N)
    triangles : float (T, 3, 3), metres, world frame

    Returns
    -------
    bool (N, T). Conservative: a triangle that crosses no single plane's outside wholly but
    still misses the shaft counts as inside.
    """
    tri = check_triangles(triangles, "triangles")
    normal, offset = _all_planes(shafts)
    n, t = len(shafts), tri.shape[0]
    out = np.zeros((n, t), bool)
    corners = [np.ascontiguousarray(tri[:, k].T) for k in range(3)]  # 3 x (3, T)
    step = max(1, PAIRS_PER_CHUNK // max(t, 1))
    for s in range(0, n, step):
        # A triangle is outside a plane when all three corners are: (n, planes, T)
        nrm, d = normal[s : s + step], offset[s : s + step, :, None]
        beyond = np.matmul(nrm, corners[0]) > d
        beyond &= np.matmul(nrm, corners[1]) > d
        beyond &= np.matmul(nrm, corners[2]) > d
        out[s : s + step] = beyond.any(axis=1)
    return out


def pairs_outside(shafts: Shafts, tri: np.ndarray) -> np.ndarray:
    """bool (P,): triangle p (float64 (P, 3, 3), checked) lies wholly beyond one plane of
    shaft p (its union box's faces or its own planes): the pairwise :func:`triangles_outside`."""
    normal, offset = _all_planes(shafts)
    beyond = np.einsum("pkc,pc->pk", normal, tri[:, 0]) > offset
    beyond &= np.einsum("pkc,pc->pk", normal, tri[:, 1]) > offset
    beyond &= np.einsum("pkc,pc->pk", normal, tri[:, 2]) > offset
    return beyond.any(axis=1)
