"""Patch radiosities measured in the HDR photographs.

Grosch, Müller, Kresse 2003, section 2.3: "for each patch we take the average high-dynamic-range
value of all pixels inside the patch as the patch radiosity", so that a textured surface is
represented by its mean brightness rather than by single pixels. Here every pixel of every
view casts its primary ray against the patch mesh (Embree, :mod:`relight.transport.raycast`); the
triangle it hits *is* the patch it sees, so occlusion needs no depth test by hand. A pixel
counts for its patch when

* the surface it hits faces the camera (a back face means flipped normals or a view from
  inside an object: counted in ``back_facing_pixels``, never averaged),
* the view ray is not grazing (``|cos| >= min_view_cos``: a grazing pixel's footprint smears
  over a long strip of surface),
* every pixel within ``edge_margin_px`` (Chebyshev distance) hits the same polygon: the
  renderer's / lens's reconstruction filter mixes radiance across a polygon's silhouette and
  its crease with a neighbour, so those pixels are left out.

A view counts for a patch when it keeps at least ``min_pixels`` of its pixels; the patch's
mean radiance ``L`` pools the kept pixels of every counting view, ``B = pi L`` (the bundle's
convention: radiosity = pi x radiance of a diffuse surface). Patches no view counts for are
``seen = False`` with ``B = 0`` (never NaN).

Besides the means the result keeps up to ``max_points`` of each patch's pixel footprints (the
3D points its kept pixels hit, evenly spread over them): the inverse stage averages the
light's geometric term ``cos(theta) / r^2`` and its visibility over exactly the surface the
mean radiance came from.

======================  =====================================================================
``min_pixels``          kept pixels a view needs for a patch to count (default 4)
``edge_margin_px``      pixels this close to another polygon are dropped (default 1)
``min_view_cos``        smallest |cos| between view ray and patch normal kept (default 0.05)
``max_points``          pixel footprints kept per patch for the inverse stage (default 64)
======================  =====================================================================
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relight.core.artifacts.arrays import load_array, read_header, save_arrays, write_header
from relight.core.artifacts.patches import Patches
from relight.core.cameras import ViewCamera
from relight.transport.raycast import RayCaster

logger = logging.getLogger(__name__)

FORMAT = "relight-patch-radiosity/1"
"""The format tag of ``patch_radiosity.json``."""

ARRAYS = (
    "B",
    "L_mean",
    "L_spread",
    "L_stderr",
    "pixel_count",
    "view_count",
    "view_L_mean",
    "view_spread",
    "seen",
    "point_offsets",
    "points",
)
"""The arrays of :class:`PatchRadiosity`, one ``.npy`` file each."""


class PatchRadiosityError(ValueError):
    """Bad input to the patch radiosity measurement (names the view or array at fault)."""


@dataclass(frozen=True)
class ViewImage:
    """One photograph with its camera.

    Attributes
    ----------
    name : view name
    camera : the view's :class:`~relight.core.cameras.ViewCamera`
    radiance : float32 (H, W, 3), linear HDR radiance in photo units, H x W = the camera's
    """

    name: str
    camera: ViewCamera
    radiance: np.ndarray


@dataclass(frozen=True)
class PatchRadiosity:
    """Per-patch radiance measured in photographs.

    Attributes
    ----------
    B : float64 (P, 3), radiosity = pi x mean radiance, photo units; 0 where not seen
    L_mean : float64 (P, 3), mean radiance over all kept pixels of all counting views
    L_spread : float64 (P, 3), standard deviation of those pixels' radiance (texture + noise)
    L_stderr : float64 (P, 3), ``L_spread / sqrt(pixel_count)`` (pixels are treated as
        independent; a reconstruction filter correlates neighbours, so this is a lower bound)
    pixel_count : int64 (P,), kept pixels over counting views
    view_count : int64 (P,), views that count for the patch
    view_L_mean : float32 (V, P, 3), each view's own mean radiance (0 where it doesn't count)
    view_spread : float64 (P, 3), standard deviation of the per-view means (0 for one view;
        large values mean a non-Lambertian surface or a registration error)
    seen : bool (P,), ``view_count > 0``
    point_offsets : int64 (P + 1,), CSR offsets into ``points`` per patch
    points : float64 (N, 3), world metres: up to ``max_points`` kept pixel footprints per patch
    view_names : tuple of str, order of ``view_L_mean``
    figures : dict of counts (pixels cast, kept, dropped by reason)
    """

    B: np.ndarray
    L_mean: np.ndarray
    L_spread: np.ndarray
    L_stderr: np.ndarray
    pixel_count: np.ndarray
    view_count: np.ndarray
    view_L_mean: np.ndarray
    view_spread: np.ndarray
    seen: np.ndarray
    point_offsets: np.ndarray
    points: np.ndarray
    view_names: tuple[str, ...]
    figures: dict[str, Any]

    def __len__(self) -> int:
        return int(self.B.shape[0])

    def points_of(self, patch: int) -> np.ndarray:
        """float64 (k, 3): the kept pixel footprints of one patch (k may be 0)."""
        return self.points[self.point_offsets[patch] : self.point_offsets[patch + 1]]


@dataclass(frozen=True)
class _PixelRules:
    """Which pixels count for a patch (see the module table).

    Attributes
    ----------
    min_pixels : kept pixels a view needs for a patch to count (>= 1)
    edge_margin_px : pixels this close (Chebyshev) to another polygon are dropped (>= 0)
    min_view_cos : smallest |cos| between view ray and patch normal kept, in [0, 1)
    max_points : pixel footprints kept per patch for the inverse stage (>= 1)
    """

    min_pixels: int = 4
    edge_margin_px: int = 1
    min_view_cos: float = 0.05
    max_points: int = 64

    def __post_init__(self) -> None:
        if (
            self.min_pixels < 1
            or self.edge_margin_px < 0
            or self.max_points < 1
            or not 0 <= self.min_view_cos < 1
        ):
            raise PatchRadiosityError(
                f"bad parameters: min_pixels={self.min_pixels} (>= 1), "
                f"edge_margin_px={self.edge_margin_px} (>= 0), max_points={self.max_points} "
                f"(>= 1), min_view_cos={self.min_view_cos} (in [0, 1))"
            )


@dataclass(frozen=True)
class _ViewPixels:
    """The pixels of one view that count, each with the patch it sees.

    Attributes
    ----------
    patch : int64 (K,), patch index of each kept pixel (row-major pixel order)
    radiance : float64 (K, 3), the kept pixels' radiance
    points : float64 (K, 3), world metres: where each kept pixel's primary ray hits
    """

    patch: np.ndarray
    radiance: np.ndarray
    points: np.ndarray


@dataclass(frozen=True)
class _Pooled:
    """Per-patch statistics pooled over the views that count (see :class:`PatchRadiosity`)."""

    n: np.ndarray
    seen: np.ndarray
    L_mean: np.ndarray
    L_spread: np.ndarray
    L_stderr: np.ndarray
    view_L: np.ndarray
    view_count: np.ndarray
    view_spread: np.ndarray


def _same_polygon_within(poly_img: np.ndarray, margin: int) -> np.ndarray:
    """bool (H, W): every pixel within Chebyshev distance ``margin`` shows the same polygon
    (misses are polygon -1; beyond the image border the edge pixel is repeated)."""
    if margin <= 0:
        return poly_img >= 0
    h, w = poly_img.shape
    padded = np.pad(poly_img, margin, mode="edge")
    ok = poly_img >= 0
    for dy in range(-margin, margin + 1):
        for dx in range(-margin, margin + 1):
            if dy == 0 and dx == 0:
                continue
            shifted = padded[margin + dy : margin + dy + h, margin + dx : margin + dx + w]
            ok &= shifted == poly_img
    return ok


def _spread_indices(counts: np.ndarray, max_points: int) -> np.ndarray:
    """Indices into a patch-sorted pixel list: up to ``max_points`` per patch, evenly spread."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    keep = np.minimum(counts, max_points)
    patch = np.repeat(np.arange(counts.size), keep)
    rank = np.arange(int(keep.sum())) - np.repeat(np.cumsum(keep) - keep, keep)
    # rank k of keep_p points -> pixel floor((k + 0.5) * count_p / keep_p) of the patch
    step = np.divide(counts, keep, out=np.zeros(counts.size), where=keep > 0)
    return starts[patch] + np.floor((rank + 0.5) * step[patch]).astype(np.int64)


def _checked_radiance(view: ViewImage) -> np.ndarray:
    """The view's radiance array, after checking its shape against the camera and its values.

    Raises
    ------
    PatchRadiosityError
        A size that is not the camera's, or NaN, inf or negative radiance (the first such
        pixel is named by its centre ``u, v``).
    """
    cam, img = view.camera, np.asarray(view.radiance)
    if img.shape != (cam.height, cam.width, 3):
        raise PatchRadiosityError(
            f"view {view.name!r}: image is {img.shape[:2][::-1]} (W, H) x {img.shape[2:]} "
            f"channels, its camera is {cam.width} x {cam.height} with 3 channels"
        )
    bad = ~np.isfinite(img) | (img < 0)
    if bad.any():
        y, x = np.argwhere(bad.any(axis=2))[0]
        raise PatchRadiosityError(
            f"view {view.name!r}: {int(bad.any(axis=2).sum())} pixels with NaN, inf or "
            f"negative radiance (first at u={x + 0.5}, v={y + 0.5})"
        )
    return img


def _view_pixels(
    view: ViewImage,
    patches: Patches,
    caster: RayCaster,
    rules: _PixelRules,
    figures: dict[str, Any],
) -> _ViewPixels:
    """Cast every pixel's primary ray (the triangle hit is the patch seen) and keep the pixels
    that face the camera, are not grazing and lie inside their polygon; the dropped ones are
    counted into ``figures`` by reason."""
    cam = view.camera
    img = _checked_radiance(view)
    normals = np.asarray(patches.normals, dtype=np.float64)
    polygon = np.asarray(patches.polygon)
    origins, dirs = cam.pixel_rays(cam.pixel_centers())
    hits = caster.intersect(origins, dirs)
    pid = hits.prim_id
    hit = pid >= 0
    figures["pixels"] += int(pid.size)
    figures["missed"] += int((~hit).sum())
    cos = np.zeros(pid.size)
    cos[hit] = np.einsum("ij,ij->i", dirs[hit], normals[pid[hit]])
    back = hit & (cos > 0)
    grazing = hit & ~back & (np.abs(cos) < rules.min_view_cos)
    poly_img = np.where(hit, polygon[np.maximum(pid, 0)], -1).reshape(cam.height, cam.width)
    interior = _same_polygon_within(poly_img, rules.edge_margin_px).ravel()
    keep = hit & ~back & ~grazing & interior
    figures["back_facing"] += int(back.sum())
    figures["grazing"] += int(grazing.sum())
    figures["near_edge"] += int((hit & ~back & ~grazing & ~interior).sum())
    if back.any():
        names = sorted({patches.polygon_names[k] for k in np.unique(polygon[pid[back]])})
        logger.warning(
            "view %r: %d pixels see the back of polygons %s (flipped normals?); not used",
            view.name,
            int(back.sum()),
            names,
        )
    return _ViewPixels(
        patch=pid[keep],
        radiance=img.reshape(-1, 3)[keep].astype(np.float64),
        points=hits.points(origins, dirs)[keep],
    )


def _pool_views(
    count_v: np.ndarray, sum_v: np.ndarray, sq_v: np.ndarray, min_pixels: int
) -> _Pooled:
    """Pool the per-view pixel counts, sums and sums of squares (V, P[, 3]) over the views
    that keep at least ``min_pixels`` pixels of a patch (``sum_v``, ``sq_v`` are zeroed in
    place where a view does not count)."""
    counts_ok = count_v >= min_pixels  # (V, P)
    count_v = np.where(counts_ok, count_v, 0)
    sum_v *= counts_ok[..., None]
    sq_v *= counts_ok[..., None]
    n = count_v.sum(axis=0)
    safe_n = np.maximum(n, 1)[:, None]
    L_mean = sum_v.sum(axis=0) / safe_n
    var = (
        np.maximum(sq_v.sum(axis=0) / safe_n - L_mean**2, 0.0) * (n / np.maximum(n - 1, 1))[:, None]
    )
    L_spread = np.sqrt(var)
    view_L = sum_v / np.maximum(count_v, 1)[..., None]
    view_count = counts_ok.sum(axis=0)
    view_spread = np.zeros((count_v.shape[1], 3))
    multi = view_count > 1
    if multi.any():
        w = counts_ok[:, multi, None]
        mean = (view_L[:, multi] * w).sum(axis=0) / view_count[multi, None]
        dev = ((view_L[:, multi] - mean) ** 2 * w).sum(axis=0) / (view_count[multi, None] - 1)
        view_spread[multi] = np.sqrt(dev)
    return _Pooled(
        n=n,
        seen=n > 0,
        L_mean=L_mean,
        L_spread=L_spread,
        L_stderr=L_spread / np.sqrt(safe_n),
        view_L=view_L,
        view_count=view_count,
        view_spread=view_spread,
    )


def _footprints(
    kept: Sequence[_ViewPixels], uses: Sequence[np.ndarray], p: int, max_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """CSR offsets (P + 1,) and float64 points (N, 3): up to ``max_points`` footprints per
    patch, evenly spread over its pixels (``uses[v]`` marks view v's pixels that count)."""
    all_patch = np.concatenate([k.patch[use] for k, use in zip(kept, uses, strict=True)])
    all_point = np.concatenate([k.points[use] for k, use in zip(kept, uses, strict=True)])
    order = np.argsort(all_patch, kind="stable")
    counts = np.bincount(all_patch, minlength=p)
    chosen = order[_spread_indices(counts, max_points)]
    keep_counts = np.minimum(counts, max_points)
    offsets = np.concatenate([[0], np.cumsum(keep_counts)]).astype(np.int64)
    return offsets, all_point[chosen].astype(np.float64)


def _summary(figures: dict[str, Any], patches: Patches, pooled: _Pooled) -> None:
    """Add the totals, seen and unseen patches and polygons to ``figures``."""
    polygon = np.asarray(patches.polygon)
    names = patches.polygon_names
    n, seen = pooled.n, pooled.seen
    figures.update(
        kept=int(n.sum()),
        patches=len(patches),
        seen_patches=int(seen.sum()),
        unseen_patches=int((~seen).sum()),
        seen_polygons=sorted({names[k] for k in np.unique(polygon[seen])}),
        unseen_polygons=sorted(set(names) - {names[k] for k in polygon[seen]}),
        median_pixels_per_seen_patch=float(np.median(n[seen])) if seen.any() else 0.0,
        max_relative_stderr=float(
            (pooled.L_stderr[seen] / np.maximum(pooled.L_mean[seen], 1e-30)).max()
            if seen.any()
            else 0.0
        ),
    )


def measure_patch_radiosity(
    patches: Patches,
    views: Sequence[ViewImage],
    *,
    caster: RayCaster | None = None,
    min_pixels: int = 4,
    edge_margin_px: int = 1,
    min_view_cos: float = 0.05,
    max_points: int = 64,
) -> PatchRadiosity:
    """Mean HDR radiance of every patch over the pixels that see it, in every view.

    ``patches``: one triangle each; ``views``: the photographs, each radiance (H, W, 3) its
    camera's size; ``caster``: a :class:`RayCaster` over ``patches.vertices,
    patches.triangles`` (built if None); the other parameters: see the module table.

    Raises :class:`PatchRadiosityError` for no views, an image whose size is not its
    camera's, non-finite or negative radiance, a caster over other triangles, bad parameters.
    """
    if not views:
        raise PatchRadiosityError("no views: patch radiosities need at least one photograph")
    rules = _PixelRules(min_pixels, edge_margin_px, min_view_cos, max_points)
    p = len(patches)
    if caster is None:
        caster = RayCaster(patches.vertices, patches.triangles)
    elif len(caster.faces) != p:
        raise PatchRadiosityError(
            f"caster has {len(caster.faces)} triangles, the patches {p}: build it over "
            "patches.vertices, patches.triangles (prim_id must be the patch index)"
        )
    count_v = np.zeros((len(views), p), np.int64)
    sum_v = np.zeros((len(views), p, 3))
    sq_v = np.zeros((len(views), p, 3))
    kept, uses = [], []
    figures: dict[str, Any] = dict.fromkeys(
        ("pixels", "missed", "back_facing", "grazing", "near_edge", "below_min_pixels"), 0
    )
    for v, view in enumerate(views):
        px = _view_pixels(view, patches, caster, rules, figures)
        count_v[v] = np.bincount(px.patch, minlength=p)
        for c in range(3):
            sum_v[v, :, c] = np.bincount(px.patch, weights=px.radiance[:, c], minlength=p)
            sq_v[v, :, c] = np.bincount(px.patch, weights=px.radiance[:, c] ** 2, minlength=p)
        use = (count_v[v] >= min_pixels)[px.patch]
        figures["below_min_pixels"] += int((~use).sum())
        kept.append(px)
        uses.append(use)
    pooled = _pool_views(count_v, sum_v, sq_v, min_pixels)
    offsets, points = _footprints(kept, uses, p, max_points)
    _summary(figures, patches, pooled)
    logger.info(
        "patch radiosity: %d of %d patches seen in %d views, %d of %d pixels kept",
        figures["seen_patches"],
        p,
        len(views),
        figures["kept"],
        figures["pixels"],
    )
    seen = pooled.seen
    return PatchRadiosity(
        B=math.pi * pooled.L_mean * seen[:, None],
        L_mean=pooled.L_mean * seen[:, None],
        L_spread=pooled.L_spread,
        L_stderr=pooled.L_stderr,
        pixel_count=pooled.n.astype(np.int64),
        view_count=pooled.view_count.astype(np.int64),
        view_L_mean=pooled.view_L.astype(np.float32),
        view_spread=pooled.view_spread,
        seen=seen,
        point_offsets=offsets,
        points=points,
        view_names=tuple(v.name for v in views),
        figures=figures,
    )


def save_patch_radiosity(r: PatchRadiosity, directory: Path) -> None:
    """Write ``r`` as one ``.npy`` per array plus ``patch_radiosity.json``."""
    directory = Path(directory)
    save_arrays(directory, {name: getattr(r, name) for name in ARRAYS})
    meta = {"format": FORMAT, "views": list(r.view_names), "figures": r.figures}
    write_header(directory / "patch_radiosity.json", meta)


def load_patch_radiosity(directory: Path) -> PatchRadiosity:
    """Read what :func:`save_patch_radiosity` wrote.

    Raises
    ------
    PatchRadiosityError
        A missing or unreadable file, another format tag, or arrays that disagree on the
        number of patches.
    """
    directory = Path(directory)
    meta_path = directory / "patch_radiosity.json"
    meta = read_header(meta_path, FORMAT, PatchRadiosityError, "patch radiosity metadata")
    arrays = {
        name: load_array(directory / f"{name}.npy", PatchRadiosityError, "patch radiosity array")
        for name in ARRAYS
    }
    p = arrays["B"].shape[0]
    if arrays["point_offsets"].shape != (p + 1,) or arrays["seen"].shape != (p,):
        raise PatchRadiosityError(f"{directory}: arrays disagree on the number of patches {p}")
    return PatchRadiosity(view_names=tuple(meta["views"]), figures=meta["figures"], **arrays)
