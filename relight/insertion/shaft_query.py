"""The query of the pixel-shaft hierarchy: the pixels whose direct light an object may change.

Grosch, Müller, Kresse 2003 (section 3.2): an inserted object can shadow a pixel only if it
meets the pixel's shaft to the light. The query walks the hierarchy of pixel-block shafts
(:mod:`relight.insertion.shaft_hierarchy`) from the root: a node whose shaft no object box
meets is dropped with its whole block in one test (Haines & Wallace's shaft culling,
:mod:`relight.insertion.shafts`); the others pass their children on. At the leaves each
object's part inside the leaf's shaft is bounded (by its triangles if given) and, if asked,
every pixel of a surviving leaf is tested with its own shaft
(:mod:`relight.insertion.pixel_shafts`).

=====================  ============================================================
``ShaftQuery``         the answer: the mask of pixels and the tests it cost
``query_hierarchy``    the pixels whose direct light objects may change
=====================  ============================================================
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from relight.insertion.pixel_shafts import LeafClip, pixels_meeting_objects
from relight.insertion.shaft_hierarchy import ShaftHierarchy, child_nodes
from relight.insertion.shafts import (
    ShaftError,
    Shafts,
    box_list,
    check_triangles,
    nodes_outside,
    triangles_outside,
)

logger = logging.getLogger(__name__)

FALLBACK_LEVEL = 2
"""Levels at or below this (nodes of at most 4 x 4 leaf blocks) may stop culling early."""

START_NODES = 64
"""Below the root a query starts at the coarsest level with at least this many nodes."""


@dataclass(frozen=True)
class ShaftQuery:
    """The answer of :func:`query_hierarchy`.

    Attributes
    ----------
    mask : bool (H, W): pixels whose direct light the objects may change
    shafts_tested : int: box tests of node (and pixel) shafts
    triangle_tests : int: shaft-triangle tests
    tested_per_level : tuple of int, per level walked (root first; see ``_levels_walked``); the last
        entry is the pixel level
    leaf_blocks : int: leaf blocks the objects' geometry meets
    seconds : float
    fallback : bool: culling stopped early (most of the image may change)
    """

    mask: np.ndarray
    shafts_tested: int
    triangle_tests: int
    tested_per_level: tuple[int, ...]
    leaf_blocks: int
    seconds: float
    fallback: bool = False

    @property
    def pixels(self) -> int:
        return int(self.mask.sum())


def query_hierarchy(
    hierarchy: ShaftHierarchy,
    object_min: np.ndarray,
    object_max: np.ndarray,
    triangles: np.ndarray | list[np.ndarray] | None = None,
    *,
    per_pixel: bool = True,
    max_fraction: float = 1.0,
    spheres: tuple[np.ndarray, np.ndarray] | None = None,
) -> ShaftQuery:
    """The pixels whose direct light inserted objects may change.

    Walks the hierarchy from the root: a node whose shaft no object box meets is dropped with
    its whole block (one test); the others pass their children on. At the leaves the objects'
    triangles (if given) are tested too, and with ``per_pixel`` every pixel of a surviving leaf
    is tested with its own point-to-light shaft against the bounds of the triangles that met
    the leaf's shaft (clipped to it).

    Parameters
    ----------
    hierarchy : ShaftHierarchy
    object_min, object_max : float (M, 3) or (3,), metres: world bounding boxes of M objects
    triangles : None, or object m's triangles in world (T_m, 3, 3) metres, as a list of M
        arrays (one array for M = 1)
    per_pixel : bool: refine leaves to single pixels
    spheres : optional (centres (M, 3), radii (M,)), metres: spheres bounding the objects;
        a pixel must also have its segment to the light's centre within radius + the light
        box's half-diagonal of a centre (conservative, and tight for round objects)
    max_fraction : float: when the blocks still in play (of at most ``FALLBACK_LEVEL``)
        hold more than this share of the valid pixels, culling stops there and their valid
        pixels are returned (``fallback``): finer tests could no longer save what they cost

    Returns
    -------
    ShaftQuery. Never misses a pixel whose segment to a point of the light's box meets the
    objects (the shafts are conservative).

    Raises
    ------
    ShaftError
        Bad boxes (min > max, NaN) or triangles, or as many triangle arrays as boxes.
    """
    t0 = time.perf_counter()
    lo_obj, hi_obj, tris = _object_list(object_min, object_max, triangles)
    walked = _walk_nodes(hierarchy, lo_obj, hi_obj, max_fraction)
    if walked.fallback:
        return _fallback_query(hierarchy, walked, t0)
    clip = _clip_to_leaves(walked, lo_obj, hi_obj, tris)
    leaf_blocks = int(clip.rows.size)
    mask, pixels_tested = _leaf_mask(hierarchy, clip, per_pixel, spheres)
    tested = walked.tested + pixels_tested
    seconds = time.perf_counter() - t0
    result = ShaftQuery(
        mask=mask,
        shafts_tested=int(sum(tested)),
        triangle_tests=clip.triangle_tests,
        tested_per_level=tuple(tested),
        leaf_blocks=leaf_blocks,
        seconds=seconds,
    )
    logger.debug(
        "shaft query: %d shafts tested, %d leaf blocks, %d pixels, %.1f ms",
        result.shafts_tested,
        leaf_blocks,
        result.pixels,
        1e3 * seconds,
    )
    return result


@dataclass(frozen=True)
class _Walk:
    """Where a walk down the hierarchy ended: the nodes left at ``level`` (0 unless the walk
    stopped early, ``fallback``), their shafts and which objects meet each."""

    level: int
    rows: np.ndarray
    cols: np.ndarray
    node: np.ndarray
    passed: np.ndarray
    """bool (nodes, objects): the object's box meets the node's shaft."""
    shafts: Shafts
    """The shafts of every node of ``level`` (:meth:`ShaftHierarchy.level_shafts`)."""
    tested: list[int]
    """Node shafts tested per level walked."""
    fallback: bool = False


def _walk_nodes(
    hierarchy: ShaftHierarchy, lo_obj: np.ndarray, hi_obj: np.ndarray, max_fraction: float
) -> _Walk:
    """Walk the objects' boxes (M, 3) x 2 down the levels of :func:`_levels_walked`: the leaf
    nodes whose shafts some box meets, or the nodes where culling stopped (see
    :func:`query_hierarchy`'s ``max_fraction``)."""
    n_obj = lo_obj.shape[0]
    b = hierarchy.block_size
    tested: list[int] = []
    rows = np.zeros(1, np.int64)
    cols = np.zeros(1, np.int64)
    n_valid = hierarchy.valid_pixels
    walk = _levels_walked(hierarchy)
    top = hierarchy.levels - 1
    for k in walk:
        node = rows * hierarchy.level_min[k].shape[1] + cols
        live = np.take(hierarchy.level_live(k), node)
        if not live.all():
            live = np.flatnonzero(live)
            rows, cols, node = np.take(rows, live), np.take(cols, live), np.take(node, live)
        shafts = hierarchy.level_shafts(k)
        passed = ~nodes_outside(shafts, node, lo_obj, hi_obj)  # (nodes, objects)
        tested.append(int(rows.size))
        hit = passed.any(axis=1) if n_obj > 1 else passed[:, 0]
        if not hit.all():
            rows, cols, node, passed = rows[hit], cols[hit], node[hit], passed[hit]
        if k <= FALLBACK_LEVEL and rows.size * (b << k) ** 2 > max_fraction * n_valid:
            if _node_pixels(hierarchy, k, rows, cols) > max_fraction * n_valid:
                return _Walk(k, rows, cols, node, passed, shafts, tested, fallback=True)
        if k == top and k > 0 and rows.size:
            # Past the root: every node of the first level walked (its descendants there)
            rows, cols = _all_nodes(hierarchy, walk[1])
        elif k > 0:
            rows, cols = _children(rows, cols, hierarchy.level_min[k - 1].shape[:2])
    return _Walk(0, rows, cols, node, passed, shafts, tested)


def _clip_to_leaves(
    walked: _Walk, lo_obj: np.ndarray, hi_obj: np.ndarray, tris: list[np.ndarray] | None
) -> LeafClip:
    """Each object's part inside each leaf's shaft, bounded by its triangles if given (else
    its box) and by the shaft's union box; the leaves no object's part meets are dropped."""
    shafts, leaf_id, passed = walked.shafts, walked.node, walked.passed
    rows, cols = walked.rows, walked.cols
    n_obj = lo_obj.shape[0]
    tri_tests = 0
    leaf_shafts = shafts.take(leaf_id) if tris is not None else None
    box_min = np.take(shafts.box_min, leaf_id, axis=0)
    box_max = np.take(shafts.box_max, leaf_id, axis=0)
    n_leaf = rows.size
    clip_lo = np.full((n_leaf, n_obj, 3), np.inf)
    clip_hi = np.full((n_leaf, n_obj, 3), -np.inf)
    for m in range(n_obj):
        sel = np.flatnonzero(passed[:, m])
        if sel.size == 0:
            continue
        if tris is None:
            lo_m, hi_m = lo_obj[m], hi_obj[m]
        else:
            sub = leaf_shafts.take(sel)
            inside = ~triangles_outside(sub, tris[m])  # (sel, T_m)
            tri_tests += inside.size
            t_lo, t_hi = tris[m].min(axis=1), tris[m].max(axis=1)
            lo_m = np.where(inside[:, :, None], t_lo[None], np.inf).min(axis=1)
            hi_m = np.where(inside[:, :, None], t_hi[None], -np.inf).max(axis=1)
        if sel.size == n_leaf:
            clip_lo[:, m] = np.maximum(lo_m, box_min)
            clip_hi[:, m] = np.minimum(hi_m, box_max)
        else:
            clip_lo[sel, m] = np.maximum(lo_m, np.take(box_min, sel, axis=0))
            clip_hi[sel, m] = np.minimum(hi_m, np.take(box_max, sel, axis=0))
    nonempty = (clip_lo <= clip_hi).all(axis=2)  # (leaves, objects)
    keep = nonempty.any(axis=1)
    if not keep.all():
        rows, cols, leaf_id = rows[keep], cols[keep], leaf_id[keep]
        clip_lo, clip_hi, nonempty = clip_lo[keep], clip_hi[keep], nonempty[keep]
    return LeafClip(rows, cols, leaf_id, clip_lo, clip_hi, nonempty, int(tri_tests))


def _fallback_query(hierarchy: ShaftHierarchy, walked: _Walk, t0: float) -> ShaftQuery:
    """The answer when culling stopped early (most of the image may change: culling further
    would cost more than it saves): every valid pixel of the nodes left."""
    size = hierarchy.block_size << walked.level
    return ShaftQuery(
        mask=_block_mask(hierarchy.shape, walked.rows, walked.cols, size) & hierarchy.valid,
        shafts_tested=int(sum(walked.tested)),
        triangle_tests=0,
        tested_per_level=tuple(walked.tested),
        leaf_blocks=0,
        seconds=time.perf_counter() - t0,
        fallback=True,
    )


def _leaf_mask(
    hierarchy: ShaftHierarchy,
    clip: LeafClip,
    per_pixel: bool,
    spheres: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, list[int]]:
    """bool (H, W): the valid pixels of the leaves kept, or with ``per_pixel`` those whose
    own shafts may meet an object; and the pixels tested per object (none without)."""
    if clip.rows.size and not per_pixel:
        mask = _block_mask(hierarchy.shape, clip.rows, clip.cols, hierarchy.block_size)
        mask &= hierarchy.valid
        return mask, []
    mask = np.zeros(hierarchy.shape, bool)
    if clip.rows.size:
        return mask, pixels_meeting_objects(hierarchy, clip, spheres, mask)
    return mask, []


def _block_mask(
    shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray, size: int
) -> np.ndarray:
    """bool ``shape``: True on the size x size pixel blocks (rows, cols)."""
    mask = np.zeros(shape, bool)
    for r, c in zip(rows, cols, strict=True):
        mask[r * size : (r + 1) * size, c * size : (c + 1) * size] = True
    return mask


def _node_pixels(hierarchy: ShaftHierarchy, k: int, rows: np.ndarray, cols: np.ndarray) -> int:
    """Valid pixels under nodes (rows, cols) of level k."""
    size = hierarchy.block_size << k
    counts = np.add.reduceat(
        np.add.reduceat(hierarchy.valid, np.arange(0, hierarchy.shape[0], size), axis=0),
        np.arange(0, hierarchy.shape[1], size),
        axis=1,
    )
    return int(counts[rows, cols].sum())


def _children(
    rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """The (up to 4) children of nodes (rows, cols) in a level of ``shape``."""
    r, c, keep = child_nodes(rows, cols, shape)
    if keep.all():
        return r, c
    return r[keep], c[keep]


def _levels_walked(hierarchy: ShaftHierarchy) -> list[int]:
    """The levels a query tests, root first: the root (a far object costs one test), then
    from the coarsest level of at least :data:`START_NODES` nodes down to the leaves (a
    level of few nodes costs a query as much as one of many)."""
    top = hierarchy.levels - 1
    start = next(
        (k for k in range(top - 1, -1, -1) if hierarchy.level_min[k][..., 0].size >= START_NODES),
        0,
    )
    return [top, *range(min(start, top - 1), -1, -1)] if top > 0 else [0]


def _all_nodes(hierarchy: ShaftHierarchy, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of every node of level k."""
    h, w = hierarchy.level_min[k].shape[:2]
    rows, cols = np.divmod(np.arange(h * w), w)
    return rows, cols


def _object_list(
    object_min: np.ndarray,
    object_max: np.ndarray,
    triangles: np.ndarray | list[np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray] | None]:
    """Boxes (M, 3) x 2 and a list of M triangle arrays (T_m, 3, 3) or None."""
    lo, hi = box_list(object_min, object_max)
    if triangles is None:
        return lo, hi, None
    tris = (
        [triangles]
        if isinstance(triangles, np.ndarray) and np.ndim(triangles) == 3
        else list(triangles)
    )
    if len(tris) != lo.shape[0]:
        raise ShaftError(f"{len(tris)} triangle arrays for {lo.shape[0]} object boxes")
    return lo, hi, [check_triangles(t, f"triangles of object {m}") for m, t in enumerate(tris)]
