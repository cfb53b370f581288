"""Pixel shafts below the leaves of the hierarchy: which pixels of a leaf may an object shadow?

Grosch, Müller, Kresse 2003 (section 3.2): a pixel's direct light can change only if the
object meets its *pixel shaft*, the hull of the pixel's visible 3D point and the light's box.
The hierarchy (:mod:`relight.insertion.shaft_hierarchy`) leaves leaf blocks whose shafts meet
an object; here every pixel of those leaves is tested on its own, against the object's part
clipped to its leaf (:class:`LeafClip`) and, for round objects, its bounding sphere. Both
tests are conservative (they never drop a pixel some shadow ray of which meets the object)
and run on all the leaves' pixels at once as (leaves, slots) arrays.

==========================  =======================================================
``LeafClip``                the leaves a query keeps and each object's part in them
``pixels_meeting_objects``  set a mask at the pixels whose own shafts may meet objects
==========================  =======================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relight.insertion.shaft_hierarchy import ShaftHierarchy


@dataclass(frozen=True)
class LeafClip:
    """The leaf blocks a hierarchy query keeps, and each object's part inside their shafts.

    Attributes
    ----------
    rows, cols : int64 (leaves,): the leaves' block row and column at level 0
    leaf_id : int64 (leaves,): their flat row-major index at level 0
    lo, hi : float64 (leaves, M, 3), metres: object m's bounds clipped to leaf l's shaft
        (its union box); lo > hi on some axis where the object misses the leaf
    nonempty : bool (leaves, M): object m's part in leaf l is not empty
    triangle_tests : int: shaft-triangle tests spent clipping
    """

    rows: np.ndarray
    cols: np.ndarray
    leaf_id: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    nonempty: np.ndarray
    triangle_tests: int


def pixels_meeting_objects(
    hierarchy: ShaftHierarchy,
    clip: LeafClip,
    spheres: tuple[np.ndarray, np.ndarray] | None,
    mask: np.ndarray,
) -> list[int]:
    """Set ``mask`` (H, W) at the valid pixels of the leaves of ``clip`` whose own shafts may
    meet an object: its bounding sphere (if ``spheres``: centres (M, 3), radii (M,), metres)
    and its part clipped to the leaf (``clip.lo``, ``clip.hi``, where ``clip.nonempty``).

    Every slot of the leaves is tested at once as (leaves, slots) arrays, the leaves'
    boxes broadcast over their slots (a slot off the image holds a duplicate of a valid
    pixel: :meth:`ShaftHierarchy.leaf_pixels`); the box test runs only on the pixels the
    sphere test leaves. Returns the valid pixels tested per object.
    """
    leaf_id, nonempty, clip_lo, clip_hi = clip.leaf_id, clip.nonempty, clip.lo, clip.hi
    table, count = hierarchy.leaf_pixels()
    pix = np.take(table, leaf_id, axis=0)  # (leaves, slots)
    n_leaf, slots = pix.shape
    # The points as 3 contiguous coordinate rows (3, leaves, slots)
    x = np.take(np.asarray(hierarchy.points).reshape(-1, 3), pix.reshape(-1), axis=0)
    x = x.T.reshape(3, n_leaf, slots).copy()
    lc = 0.5 * (hierarchy.light_min + hierarchy.light_max)
    grow = 0.5 * (hierarchy.light_max - hierarchy.light_min) + hierarchy.pad_m
    h = 0.5 * float(np.linalg.norm(hierarchy.light_max - hierarchy.light_min))
    n_obj = nonempty.shape[1]
    hit = np.zeros((n_leaf, slots), bool)
    tested = []
    for m in range(n_obj):
        on = np.flatnonzero(nonempty[:, m]) if n_obj > 1 else None
        if on is not None and on.size == 0:
            continue
        x_m = x if on is None else np.take(x, on, axis=1)
        tested.append(int(count[leaf_id].sum() if on is None else count[leaf_id[on]].sum()))
        if spheres is None:
            meets = np.ones(x_m.shape[1:], bool)
        else:
            meets = _sphere_meets_segments(x_m, lc, spheres[0][m], spheres[1][m], h, hierarchy)
        # The box test on the pixels left: slot s of leaf l is flat l * slots + s
        idx = np.flatnonzero(meets)
        leaf = idx // slots
        p = [np.take(x_m[a].reshape(-1), idx) for a in range(3)]
        lo_m, hi_m = clip_lo[:, m], clip_hi[:, m]
        if on is not None:
            lo_m, hi_m = np.take(lo_m, on, axis=0), np.take(hi_m, on, axis=0)
        inside = _segments_meet_boxes(
            p,
            lc,
            [np.take(lo_m[:, a] - grow[a], leaf) for a in range(3)],
            [np.take(hi_m[:, a] + grow[a], leaf) for a in range(3)],
        )
        idx = np.compress(inside, idx)
        if on is not None:
            idx = on[idx // slots] * slots + idx % slots
        hit.reshape(-1)[idx] = True
    mask.reshape(-1)[pix[hit]] = True
    return tested


def _segments_meet_boxes(
    p: list[np.ndarray], lc: np.ndarray, lo_g: list[np.ndarray], hi_g: list[np.ndarray]
) -> np.ndarray:
    """bool (N,): the segment from each point to the light box's centre ``lc`` (3,) meets
    its box grown by the light's half-size and the points' padding (``lo_g``, ``hi_g``: 3
    arrays (N,) each, the grown box per axis): a pixel's shaft test, conservatively. A point
    of the hull of p and the light's box is p + t (l - p) with l in the box, i.e. within
    t x (the box's half-size) of the segment from p to the box's centre, per axis; so the
    hull meets the box only if that segment meets the grown box. A slab test, one axis at a
    time; ``p``: 3 coordinate arrays (N,)."""
    n = p[0].size
    enter = np.zeros(n)
    leave = np.ones(n)
    for a in range(3):
        d = lc[a] - p[a]
        lo_a = lo_g[a] - p[a]
        hi_a = hi_g[a] - p[a]
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = lo_a / d, hi_a / d
        near, far = np.minimum(t0, t1), np.maximum(t0, t1)
        flat = np.abs(d) < 1e-300  # the segment is parallel to this slab: inside it or not
        if flat.any():
            inside = (lo_a[flat] <= 0) & (hi_a[flat] >= 0)
            near[flat] = np.where(inside, -np.inf, np.inf)
            far[flat] = np.where(inside, np.inf, -np.inf)
        np.maximum(enter, near, out=enter)
        np.minimum(leave, far, out=leave)
    return enter <= leave


def _sphere_meets_segments(
    x: np.ndarray,
    lc: np.ndarray,
    centre: np.ndarray,
    radius: float,
    h: float,
    hierarchy: ShaftHierarchy,
) -> np.ndarray:
    """bool x.shape[1:]: the sphere may meet the hull of each point (padded) and the light's
    box: a point of that hull is within t x h of the segment from the point to the light
    box's centre ``lc`` (h: the box's half-diagonal, t in [0, 1] along the segment), so the
    sphere can meet it only if its centre lies within radius + h + pad of that segment
    (here + 2 pad: one of slack). ``x``: coordinate rows (3, ...).

    With d = lc - x and k = centre - lc, the segment's point nearest the centre is
    x + t d, t = clip(1 + k.d / |d|^2, 0, 1), and its squared gap |s d - k|^2 (s = t - 1)
    is s (s |d|^2 - 2 k.d) + |k|^2: fewer passes than the direct form, and its round-off
    (~1e-16 of |k|^2) is far below the test's slack of one padding.
    """
    k = np.asarray(centre, dtype=np.float64) - lc
    d = np.subtract(lc[0], x[0])
    L2 = d * d
    kd = d * k[0]
    for a in (1, 2):
        np.subtract(lc[a], x[a], out=d)
        kd += d * k[a]
        d *= d
        L2 += d
    s = np.maximum(L2, 1e-300)
    np.divide(kd, s, out=s)
    np.clip(s, -1.0, 0.0, out=s)
    L2 *= s
    kd *= 2.0
    L2 -= kd
    L2 *= s  # the squared gap minus |k|^2
    reach = radius + h + 2.0 * hierarchy.pad_m
    return L2 <= reach * reach - float(k @ k)
