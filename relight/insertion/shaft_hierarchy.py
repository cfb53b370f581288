"""The pixel-shaft hierarchy of one view: nested blocks of pixels and their shafts to the light.

Grosch, Müller, Kresse 2003 (section 3.2) group pixels into blocks whose 3D points' bounding
box spans one *pixel-block shaft* to the light (a Haines-Wallace shaft,
:mod:`relight.insertion.shafts`), nested from single pixels up to the whole image: an object
outside a block's shaft cannot shadow any of its pixels. The hierarchy's leaves are
``block_size`` x ``block_size`` pixel blocks (8 x 8 culled faster than single pixels in
NumPy); below a leaf, pixels can be tested one by one, each with its own point-to-light shaft
(:mod:`relight.insertion.pixel_shafts`). Pixels that see no geometry are in no block.

=====================  ============================================================
``ShaftHierarchy``     the quadtree of pixel blocks over an image, node boxes per level
``build_hierarchy``    the hierarchy over a view's visible points and a light's box
``child_nodes``        the (up to 4) children of nodes in the level below
=====================  ============================================================

Conventions: metres, world frame; nodes of a level are indexed (row, column) or flat
row-major.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from relight.insertion.shafts import ShaftError, Shafts, make_shafts

CHILD_ROW, CHILD_COL = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])
"""Offsets of a node's 4 children (row, column) in the level below."""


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


def child_nodes(
    rows: np.ndarray, cols: np.ndarray, child_shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 4 children of nodes (rows, cols) (int (N,)) in the level below, of ``child_shape``
    (h, w) nodes: their rows and columns (4 N,), the children of node i at 4 i .. 4 i + 3,
    and bool (4 N,) which of them lie inside that level (a level of odd size has nodes with
    fewer children)."""
    r = (2 * rows[:, None] + CHILD_ROW).ravel()
    c = (2 * cols[:, None] + CHILD_COL).ravel()
    return r, c, (r < child_shape[0]) & (c < child_shape[1])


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
    p, ok = _checked_view(points_in_world, valid, block_size, pad_m)
    light_min, light_max = _light_box(light_position, light_extent, pad_m)
    b = int(block_size)
    level_min, level_max = _join_levels(*_leaf_boxes(p, ok, b, pad_m))
    return ShaftHierarchy(
        shape=ok.shape,
        block_size=b,
        light_min=light_min,
        light_max=light_max,
        level_min=tuple(level_min),
        level_max=tuple(level_max),
        points=p,
        valid=ok,
        pad_m=float(pad_m),
    )


def _checked_view(
    points_in_world: np.ndarray, valid: np.ndarray, block_size: int, pad_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """The view's points float64 (H, W, 3) and valid mask bool (H, W), checked with the
    block size and padding (see :func:`build_hierarchy`)."""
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
    return p, ok


def _light_box(
    light_position: np.ndarray, light_extent: np.ndarray | None, pad_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """The light's box grown by the padding, float64 (3,) x 2, metres."""
    centre = np.asarray(light_position, dtype=np.float64).reshape(-1)
    half = (
        np.zeros(3)
        if light_extent is None
        else 0.5 * np.abs(np.asarray(light_extent, dtype=np.float64).reshape(-1))
    )
    if centre.shape != (3,) or half.shape != (3,) or not np.isfinite([*centre, *half]).all():
        raise ShaftError(f"light position and extent must be finite (3,), got {centre}, {half}")
    return centre - half - pad_m, centre + half + pad_m


def _leaf_boxes(
    p: np.ndarray, ok: np.ndarray, b: int, pad_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Leaf blocks of b x b pixels: the padded bounds of their valid points, float64
    (ceil(H / b), ceil(W / b), 3) x 2 (inf / -inf where a block sees nothing)."""
    H, W = ok.shape
    hb, wb = -(-H // b), -(-W // b)
    lo_px = np.full((hb * b, wb * b, 3), np.inf)
    hi_px = np.full((hb * b, wb * b, 3), -np.inf)
    lo_px[:H, :W] = np.where(ok[..., None], p - pad_m, np.inf)
    hi_px[:H, :W] = np.where(ok[..., None], p + pad_m, -np.inf)
    lo = lo_px.reshape(hb, b, wb, b, 3).min(axis=(1, 3))
    hi = hi_px.reshape(hb, b, wb, b, 3).max(axis=(1, 3))
    return lo, hi


def _join_levels(lo: np.ndarray, hi: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The node boxes of every level from the leaves' (h, w, 3) x 2 up to the root: each
    node of a level the union of 2 x 2 nodes of the level below."""
    level_min, level_max = [lo], [hi]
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
    return level_min, level_max
