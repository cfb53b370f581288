"""Shaft culling and the pixel-shaft hierarchy: which pixels may an inserted object shadow?

Grosch, Müller, Kresse 2003 (section 3.2) recompute a pixel's direct light only if the virtual
object meets the *pixel shaft*, the volume between the pixel's visible 3D point and the light,
and group pixels into blocks whose 3D points' bounding box spans one *pixel-block shaft* to the
light, nested from single pixels up to the whole image. The shafts are those of Haines &
Wallace 1991 ("Shaft culling for efficient ray-traced radiosity"): the convex hull of two
axis-aligned boxes, bounded by the boxes' union box and by planes through the edges where one
box sticks out on one axis and the other on another axis. Every such plane has both boxes on
its inner side, so the shaft contains the hull: a test that finds an object outside it is
conservative (the object misses every segment from the block to the light box).

=====================  ============================================================
``Shafts``             N shafts: union boxes (N, 3) and up to 12 planes each
``make_shafts``        shafts between boxes (N, 3) and a box (3,) or (N, 3)
``boxes_outside``      (N, M) bool: box m lies wholly outside shaft n
``triangles_outside``  (N, T) bool: triangle t lies wholly outside shaft n
``ShaftHierarchy``     the quadtree of pixel blocks over an image (``build_hierarchy``)
``query_hierarchy``    the pixels whose direct light an object may change
=====================  ============================================================

Conventions: metres, world frame. A plane is ``n . x <= d`` inside, ``n`` unit, in the plane
of two axes (the third axis is free); unused plane slots have ``n = 0, d = 0`` and never cull.
The hierarchy's leaves are ``block_size`` x ``block_size`` pixel blocks (8 x 8 culled faster
than single pixels in NumPy); below a leaf, pixels can be tested one by one, each with its own
point-to-light shaft. Pixels that see no geometry are in no block and never returned.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

logger = logging.getLogger(__name__)

AXIS_PAIRS = ((0, 1), (0, 2), (1, 2))
"""The axis pairs (i, j) a Haines-Wallace plane can span (it is parallel to the third axis)."""

MAX_PLANES = 12
"""3 axis pairs x 4 corner combinations: the most planes a shaft of two boxes can need."""

FALLBACK_LEVEL = 2
"""Levels at or below this (nodes of at most 4 x 4 leaf blocks) may stop culling early."""

START_NODES = 64
"""Below the root a query starts at the coarsest level with at least this many nodes."""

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


def _as_box_list(box_min: np.ndarray, box_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = _boxes(box_min, box_max, "object box")
    return np.atleast_2d(lo), np.atleast_2d(hi)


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
    lo, hi = _as_box_list(box_min, box_max)
    return _outside_arrays(shafts.box_min, shafts.box_max, shafts.normal, shafts.offset, lo, hi)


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
    tri = np.asarray(triangles, dtype=np.float64)
    if tri.ndim != 3 or tri.shape[1:] != (3, 3):
        raise ShaftError(f"triangles must be (T, 3, 3), got {tri.shape}")
    if not np.isfinite(tri).all():
        raise ShaftError("triangles have non-finite vertices")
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


@dataclass(frozen=True)
class ShaftHierarchy:
    """The pixel-shaft hierarchy of one view (paper, section 3.2).

    Level 0 holds the leaf blocks of ``block_size`` x ``block_size`` pixels; level k + 1
    joins 2 x 2 nodes of level k, up to one root. A node's box is the bounding box of its
    pixels' 3D points (padded by ``pad_m``); nodes without a single valid pixel are empty.

    Attributes
    ----------
    shape : (H, W), pixels
    block_size : int, leaf block edge in pixels
    light_min, light_max : float64 (3,), the light's box (padded), metres
    level_min, level_max : tuple of float64 (h_k, w_k, 3): node boxes per level (inf / -inf
        where empty)
    points : float64 (H, W, 3), the pixels' points (read only where ``valid``)
    valid : bool (H, W), pixels that see geometry
    pad_m : float, padding of every pixel's point into a box, metres

    The node shafts of every level and the count of valid pixels are made on the first query
    and kept (:meth:`level_shafts`): a query then only indexes them.
    """

    shape: tuple[int, int]
    block_size: int
    light_min: np.ndarray
    light_max: np.ndarray
    level_min: tuple[np.ndarray, ...]
    level_max: tuple[np.ndarray, ...]
    points: np.ndarray
    valid: np.ndarray
    pad_m: float
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    def level_shafts(self, k: int) -> Shafts:
        """The shafts to the light of every node of level k (flat, row-major; an empty node
        gets the shaft of the point 0, which a query never reads: it skips empty nodes).
        Kept for every level, ~430 bytes a node (~9 bytes per pixel with 8 x 8 leaves, 7 of
        them the leaves': a query then only indexes them)."""
        shafts = self._cache.get(("shafts", k))
        if shafts is None:
            lo = self.level_min[k].reshape(-1, 3)
            hi = self.level_max[k].reshape(-1, 3)
            live = lo[:, 0] <= hi[:, 0]
            lo, hi = np.where(live[:, None], lo, 0.0), np.where(live[:, None], hi, 0.0)
            shafts = make_shafts(lo, hi, self.light_min, self.light_max)
            self._cache[("shafts", k)] = shafts
        return shafts

    def leaf_pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """The pixels of every leaf block, kept (~4 bytes per pixel): int32 (leaves,
        block_size^2) flat pixel indices, row-major in the block and the leaves flat
        row-major, and int64 (leaves,) the valid pixels of each. A slot outside the image or
        on a pixel that sees nothing holds a valid pixel of the same leaf instead (a
        duplicate, which every per-pixel test answers as it answers that pixel), or 0 in an
        empty leaf (which no query reaches)."""
        table = self._cache.get("leaf_pixels")
        if table is None:
            H, W = self.shape
            b = self.block_size
            hb, wb = self.level_min[0].shape[:2]
            dtype = np.int32 if H * W < 2**31 else np.int64
            flat = np.full((hb * b, wb * b), -1, dtype)
            flat[:H, :W] = np.where(self.valid, np.arange(H * W, dtype=dtype).reshape(H, W), -1)
            flat = flat.reshape(hb, b, wb, b).transpose(0, 2, 1, 3).reshape(hb * wb, b * b)
            ok = flat >= 0
            count = ok.sum(axis=1).astype(np.int64)
            first = np.take_along_axis(flat, np.argmax(ok, axis=1)[:, None], axis=1)
            flat = np.where(ok, flat, np.maximum(first, 0))
            table = self._cache["leaf_pixels"] = (np.ascontiguousarray(flat), count)
        return table

    def level_live(self, k: int) -> np.ndarray:
        """bool (nodes of level k,), flat row-major: the nodes with a valid pixel (kept)."""
        live = self._cache.get(("live", k))
        if live is None:
            live = self.level_min[k][..., 0].reshape(-1) <= self.level_max[k][..., 0].reshape(-1)
            self._cache[("live", k)] = live
        return live

    @property
    def valid_pixels(self) -> int:
        """Pixels that see geometry."""
        count = self._cache.get("valid")
        if count is None:
            count = self._cache["valid"] = int(np.count_nonzero(self.valid))
        return count

    @property
    def levels(self) -> int:
        return len(self.level_min)

    @property
    def nodes(self) -> int:
        """Non-empty nodes over all levels."""
        return int(sum((lo[..., 0] <= hi[..., 0]).sum() for lo, hi in self._pairs()))

    def _pairs(self):
        return zip(self.level_min, self.level_max, strict=True)

    @property
    def memory_bytes(self) -> int:
        """Bytes of the node boxes (the pixel points are the Pixel Data Array's)."""
        return int(sum(a.nbytes + b.nbytes for a, b in self._pairs()))


def build_hierarchy(
    points_in_world: np.ndarray,
    valid: np.ndarray,
    light_position: np.ndarray,
    light_extent: np.ndarray | None,
    *,
    block_size: int = 8,
    pad_m: float = 1e-4,
) -> ShaftHierarchy:
    """The pixel-shaft hierarchy over a view's visible points.

    Parameters
    ----------
    points_in_world : float (H, W, 3), metres: the point each pixel sees (any value where
        ``valid`` is False)
    valid : bool (H, W): pixels that see geometry
    light_position : float (3,), metres; light_extent : float (3,) box size, metres, or None
        (a point light)
    block_size : int >= 1, leaf block edge in pixels
    pad_m : float >= 0, metres: each point is grown into a box of this half-size (at least
        the shadow rays' origin offset, so the rays' segments lie in the shafts)

    Returns
    -------
    ShaftHierarchy

    Raises
    ------
    ShaftError
        Wrong shapes, non-finite valid points, bad block size or light.
    """
    p = np.asarray(points_in_world, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    if p.ndim != 3 or p.shape[2] != 3 or ok.shape != p.shape[:2]:
        raise ShaftError(f"points must be (H, W, 3) and valid (H, W), got {p.shape}, {ok.shape}")
    if not np.isfinite(p[ok]).all():
        raise ShaftError("points_in_world has NaN or inf at a valid pixel")
    if int(block_size) < 1:
        raise ShaftError(f"block_size must be >= 1, got {block_size}")
    if not (np.isfinite(pad_m) and pad_m >= 0):
        raise ShaftError(f"pad_m must be a finite distance >= 0 metres, got {pad_m}")
    centre = np.asarray(light_position, dtype=np.float64).reshape(-1)
    half = (
        np.zeros(3)
        if light_extent is None
        else 0.5 * np.abs(np.asarray(light_extent, dtype=np.float64).reshape(-1))
    )
    if centre.shape != (3,) or half.shape != (3,) or not np.isfinite([*centre, *half]).all():
        raise ShaftError(f"light position and extent must be finite (3,), got {centre}, {half}")
    b = int(block_size)
    H, W = ok.shape

    # Leaf blocks: the padded bounds of their valid points
    hb, wb = -(-H // b), -(-W // b)
    lo_px = np.full((hb * b, wb * b, 3), np.inf)
    hi_px = np.full((hb * b, wb * b, 3), -np.inf)
    lo_px[:H, :W] = np.where(ok[..., None], p - pad_m, np.inf)
    hi_px[:H, :W] = np.where(ok[..., None], p + pad_m, -np.inf)
    lo = lo_px.reshape(hb, b, wb, b, 3).min(axis=(1, 3))
    hi = hi_px.reshape(hb, b, wb, b, 3).max(axis=(1, 3))
    level_min, level_max = [lo], [hi]

    # Join 2 x 2 nodes up to the root
    while lo.shape[0] > 1 or lo.shape[1] > 1:
        h2, w2 = -(-lo.shape[0] // 2), -(-lo.shape[1] // 2)
        lo_pad = np.full((2 * h2, 2 * w2, 3), np.inf)
        hi_pad = np.full((2 * h2, 2 * w2, 3), -np.inf)
        lo_pad[: lo.shape[0], : lo.shape[1]] = lo
        hi_pad[: hi.shape[0], : hi.shape[1]] = hi
        lo = lo_pad.reshape(h2, 2, w2, 2, 3).min(axis=(1, 3))
        hi = hi_pad.reshape(h2, 2, w2, 2, 3).max(axis=(1, 3))
        level_min.append(lo)
        level_max.append(hi)
    return ShaftHierarchy(
        shape=(H, W),
        block_size=b,
        light_min=centre - half - pad_m,
        light_max=centre + half + pad_m,
        level_min=tuple(level_min),
        level_max=tuple(level_max),
        points=p,
        valid=ok,
        pad_m=float(pad_m),
    )


@dataclass(frozen=True)
class ShaftQuery:
    """The answer of :func:`query_hierarchy`.

    Attributes
    ----------
    mask : bool (H, W): pixels whose direct light the objects may change
    shafts_tested : int: box tests of node (and pixel) shafts
    triangle_tests : int: shaft-triangle tests
    tested_per_level : tuple of int, per level walked (root first; see ``_walk``); the last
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


def _node_pixels(hierarchy: ShaftHierarchy, k: int, rows: np.ndarray, cols: np.ndarray) -> int:
    """Valid pixels under nodes (rows, cols) of level k."""
    size = hierarchy.block_size << k
    counts = np.add.reduceat(
        np.add.reduceat(hierarchy.valid, np.arange(0, hierarchy.shape[0], size), axis=0),
        np.arange(0, hierarchy.shape[1], size),
        axis=1,
    )
    return int(counts[rows, cols].sum())


def _children(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]):
    """The (up to 4) children of nodes (rows, cols) in a level of ``shape``."""
    r = (2 * rows[:, None] + _CHILD_ROW).ravel()
    c = (2 * cols[:, None] + _CHILD_COL).ravel()
    keep = (r < shape[0]) & (c < shape[1])
    if keep.all():
        return r, c
    return r[keep], c[keep]


_CHILD_ROW, _CHILD_COL = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])
"""Offsets of a node's 4 children (row, column) in the level below."""


def _walk(hierarchy: ShaftHierarchy) -> list[int]:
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


def _object_list(object_min, object_max, triangles):
    """Boxes (M, 3) x 2 and a list of M triangle arrays (T_m, 3, 3) or None."""
    lo, hi = _as_box_list(object_min, object_max)
    if triangles is None:
        return lo, hi, None
    tris = (
        [triangles]
        if isinstance(triangles, np.ndarray) and np.ndim(triangles) == 3
        else list(triangles)
    )
    if len(tris) != lo.shape[0]:
        raise ShaftError(f"{len(tris)} triangle arrays for {lo.shape[0]} object boxes")
    out = []
    for m, t in enumerate(tris):
        t = np.asarray(t, dtype=np.float64)
        if t.ndim != 3 or t.shape[1:] != (3, 3) or not np.isfinite(t).all():
            raise ShaftError(f"triangles of object {m} must be finite (T, 3, 3), got {t.shape}")
        out.append(t)
    return lo, hi, out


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
    n_obj = lo_obj.shape[0]
    H, W = hierarchy.shape
    b = hierarchy.block_size
    tested: list[int] = []
    tri_tests = 0
    rows = np.zeros(1, np.int64)
    cols = np.zeros(1, np.int64)
    n_valid = hierarchy.valid_pixels
    walk = _walk(hierarchy)
    top = hierarchy.levels - 1
    for k in walk:
        node = rows * hierarchy.level_min[k].shape[1] + cols
        live = np.take(hierarchy.level_live(k), node)
        if not live.all():
            live = np.flatnonzero(live)
            rows, cols, node = np.take(rows, live), np.take(cols, live), np.take(node, live)
        shafts = hierarchy.level_shafts(k)
        passed = ~_nodes_outside(shafts, node, lo_obj, hi_obj)  # (nodes, objects)
        tested.append(int(rows.size))
        hit = passed.any(axis=1) if n_obj > 1 else passed[:, 0]
        if not hit.all():
            rows, cols, node, passed = rows[hit], cols[hit], node[hit], passed[hit]
        if k <= FALLBACK_LEVEL and rows.size * (b << k) ** 2 > max_fraction * n_valid:
            # Most of the image may change: culling further would cost more than it saves
            area = _node_pixels(hierarchy, k, rows, cols)
            if area > max_fraction * n_valid:
                size = b << k
                mask = np.zeros((H, W), bool)
                for r, c in zip(rows, cols, strict=True):
                    mask[r * size : (r + 1) * size, c * size : (c + 1) * size] = True
                return ShaftQuery(
                    mask=mask & hierarchy.valid,
                    shafts_tested=int(sum(tested)),
                    triangle_tests=0,
                    tested_per_level=tuple(tested),
                    leaf_blocks=0,
                    seconds=time.perf_counter() - t0,
                    fallback=True,
                )
        if k == top and k > 0 and rows.size:
            # Past the root: every node of the first level walked (its descendants there)
            rows, cols = _all_nodes(hierarchy, walk[1])
        elif k > 0:
            rows, cols = _children(rows, cols, hierarchy.level_min[k - 1].shape[:2])
    leaf_id = node  # the leaves left (level 0 is walked last)
    leaf_shafts = shafts.take(leaf_id) if tris is not None else None
    box_min = np.take(shafts.box_min, leaf_id, axis=0)
    box_max = np.take(shafts.box_max, leaf_id, axis=0)

    # Leaves: each object's part inside each leaf's shaft, bounded (by its triangles if given)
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
    mask = np.zeros((H, W), bool)
    leaf_blocks = int(rows.size)
    if rows.size and not per_pixel:
        for r, c in zip(rows, cols, strict=True):
            mask[r * b : (r + 1) * b, c * b : (c + 1) * b] = True
        mask &= hierarchy.valid
    elif rows.size:
        tested.extend(
            _pixels_meeting_objects(hierarchy, leaf_id, nonempty, clip_lo, clip_hi, spheres, mask)
        )
    seconds = time.perf_counter() - t0
    result = ShaftQuery(
        mask=mask,
        shafts_tested=int(sum(tested)),
        triangle_tests=int(tri_tests),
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


def _nodes_outside(shafts: Shafts, node: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """bool (nodes, M): :func:`boxes_outside` of the shafts ``node`` of ``shafts`` and
    checked boxes (M, 3), without the checks (the walk's boxes are checked once)."""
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


def _pixels_meeting_objects(hierarchy, leaf_id, nonempty, clip_lo, clip_hi, spheres, mask):
    """Set ``mask`` (H, W) at the valid pixels of the leaves ``leaf_id`` whose own shafts may
    meet an object: its bounding sphere (if ``spheres``) and its part clipped to the leaf
    (``clip_lo``, ``clip_hi`` (leaves, M, 3), where ``nonempty`` (leaves, M)).

    Every slot of the leaves is tested at once as (leaves, slots) arrays, the leaves'
    boxes broadcast over their slots (a slot off the image holds a duplicate of a valid
    pixel: :meth:`ShaftHierarchy.leaf_pixels`); the box test runs only on the pixels the
    sphere test leaves. Returns the valid pixels tested per object.
    """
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


def _segments_meet_boxes(p, lc, lo_g, hi_g) -> np.ndarray:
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


def _sphere_meets_segments(x, lc, centre, radius, h, hierarchy) -> np.ndarray:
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


# ----------------------------------------------------------------------------------------
# Pixels the scene cannot shadow

PAIRS_PER_BATCH = 50_000
"""(node or pixel, triangle) pairs tested per NumPy batch by :func:`scene_free_pixels`."""


def scene_free_pixels(
    hierarchy: ShaftHierarchy,
    triangles: np.ndarray,
    normals: np.ndarray,
    ray_offset_m: float,
) -> np.ndarray:
    """bool (H, W): pixels none of whose shadow rays to the light's box a triangle can meet.

    A pixel's shadow rays run from ``o = x + ray_offset_m n`` (x its point, n its unit
    normal) to points of the light's box, so a triangle can block one only if it meets the
    hull of the pixel's padded point and the light's padded box. The triangles are walked
    down the hierarchy with the node shafts (a triangle outside a node's shaft is outside its
    pixels' shafts); at the pixels, a triangle is dropped if it lies outside the pixel's own
    shaft, or if its plane has ``o`` and the whole light box strictly on one side (by a
    quarter of the offset: embree's float32 round-off is far smaller), which is how a pixel's
    own polygon (and any surface behind it) leaves it. Conservative: a pixel is free only if
    every triangle is dropped, so the update may skip its scene rays exactly (the insertion,
    :func:`relight.insertion.shadow_rays.direct_change`).

    Parameters
    ----------
    hierarchy : ShaftHierarchy over the pixels' points (its light box and padding)
    triangles : float (T, 3, 3), world metres: the scene's triangles
    normals : float (H, W, 3): the pixels' normals (made unit here, as the update does)
    ray_offset_m : float >= 0, metres, at most the hierarchy's padding: the rays' offset

    Returns
    -------
    bool (H, W), False where the pixel sees nothing.
    """
    tri = np.asarray(triangles, dtype=np.float64)
    if tri.ndim != 3 or tri.shape[1:] != (3, 3) or not np.isfinite(tri).all():
        raise ShaftError(f"triangles must be finite (T, 3, 3), got {tri.shape}")
    eps = float(ray_offset_m)
    if not (0 <= eps <= hierarchy.pad_m):
        raise ShaftError(f"ray offset {eps} m must lie in [0, the padding {hierarchy.pad_m} m]")
    H, W = hierarchy.shape
    margin = max(0.25 * eps, 1e-6)
    plane_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.sqrt((plane_n * plane_n).sum(axis=1))
    plane_n = np.divide(
        plane_n, length[:, None], out=np.zeros_like(plane_n), where=length[:, None] > 0
    )
    plane_d = (plane_n * tri[:, 0]).sum(axis=1)
    corners = np.array(
        [
            [(hierarchy.light_min, hierarchy.light_max)[s][a] for a, s in enumerate(c)]
            for c in np.ndindex(2, 2, 2)
        ]
    )
    s_light = corners @ plane_n.T - plane_d  # (8, T)
    light_side = np.where(s_light.min(axis=0) > margin, 1.0, 0.0) - np.where(
        s_light.max(axis=0) < -margin, 1.0, 0.0
    )
    light_side[length <= 0] = 0.0  # a degenerate triangle has no plane to separate with

    # Down the hierarchy: (node, triangle) pairs whose triangle meets the node's shaft
    node = np.zeros(tri.shape[0], np.int64)
    t_idx = np.arange(tri.shape[0])
    for k in range(hierarchy.levels - 1, -1, -1):
        lo = hierarchy.level_min[k].reshape(-1, 3)
        hi = hierarchy.level_max[k].reshape(-1, 3)
        live = np.flatnonzero(lo[node, 0] <= hi[node, 0])
        node, t_idx = node[live], t_idx[live]
        keep = np.zeros(node.size, bool)
        for s in range(0, node.size, PAIRS_PER_BATCH):
            sl = slice(s, s + PAIRS_PER_BATCH)
            shafts = hierarchy.level_shafts(k).take(node[sl])
            keep[sl] = ~_pairs_outside(shafts, tri[t_idx[sl]])
        node, t_idx = node[keep], t_idx[keep]
        if k > 0:
            w_k = hierarchy.level_min[k].shape[1]
            r, c = np.divmod(node, w_k)
            child_shape = hierarchy.level_min[k - 1].shape[:2]
            r = (2 * r[:, None] + np.array([0, 0, 1, 1])).ravel()
            c = (2 * c[:, None] + np.array([0, 1, 0, 1])).ravel()
            t_idx = np.repeat(t_idx, 4)
            ok = (r < child_shape[0]) & (c < child_shape[1])
            node, t_idx = r[ok] * child_shape[1] + c[ok], t_idx[ok]

    # The pixels of the leaves left: (pixel, triangle) pairs
    b = hierarchy.block_size
    w0 = hierarchy.level_min[0].shape[1]
    r, c = np.divmod(node, w0)
    dv, du = np.divmod(np.arange(b * b), b)
    pv = (r[:, None] * b + dv[None]).ravel()
    pu = (c[:, None] * b + du[None]).ravel()
    t_idx = np.repeat(t_idx, b * b)
    ok = (pv < H) & (pu < W)
    pix, t_idx = pv[ok] * W + pu[ok], t_idx[ok]
    valid = np.asarray(hierarchy.valid).reshape(-1)
    ok = valid[pix]
    pix, t_idx = pix[ok], t_idx[ok]
    blocked = np.zeros(H * W, bool)
    x_all = np.asarray(hierarchy.points).reshape(-1, 3)
    n_all = np.asarray(normals).reshape(-1, 3)
    for s in range(0, pix.size, PAIRS_PER_BATCH):
        p, t = pix[s : s + PAIRS_PER_BATCH], t_idx[s : s + PAIRS_PER_BATCH]
        x = x_all[p].astype(np.float64)
        n = n_all[p].astype(np.float64)
        n /= np.sqrt((n * n).sum(axis=1))[:, None]
        o = x + eps * n
        s_o = (plane_n[t] * o).sum(axis=1) - plane_d[t]
        side = light_side[t]
        apart = (side != 0) & (side * s_o > margin)
        p, t, x = p[~apart], t[~apart], x[~apart]
        if p.size == 0:
            continue
        pad = hierarchy.pad_m
        shafts = make_shafts(x - pad, x + pad, hierarchy.light_min, hierarchy.light_max)
        blocked[p[~_pairs_outside(shafts, tri[t])]] = True
    return (valid & ~blocked).reshape(H, W)


def _pairs_outside(shafts: Shafts, tri: np.ndarray) -> np.ndarray:
    """bool (P,): triangle p (P, 3, 3) lies wholly beyond one plane of shaft p (its union
    box's faces or its own planes): the pairwise :func:`triangles_outside`."""
    normal, offset = _all_planes(shafts)
    beyond = np.einsum("pkc,pc->pk", normal, tri[:, 0]) > offset
    beyond &= np.einsum("pkc,pc->pk", normal, tri[:, 1]) > offset
    beyond &= np.einsum("pkc,pc->pk", normal, tri[:, 2]) > offset
    return beyond.any(axis=1)
