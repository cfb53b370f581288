"""The pixels near the predicted shadows, their noise, and their groups (view, polygon, tile).

Step 1 of the photometric refinement (:mod:`relight.light.refine`): the pixels whose predicted
direct light changes for lights sampled in the search ellipsoid, plus windows around the
annotated shadow pixels, dilated; pixels straddling two polygons are dropped. Each keeps its
radiance (RGB mean), its noise sample (second differences within its polygon) and the
surface points of its centre and corners. Groups are (view, polygon, square tile); a group's
noise is the median |second difference| / sqrt(1.5) / ``NOISE_MEDIAN`` of its pixels.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.mesh_io import PolygonMesh
from relight.light.visibility import (
    CORNERS,
    RAY_EPS_M,
    reachable,
    shading,
    surface_hits,
    visible,
)
from relight.transport.raycast import RayCaster, offset_origins

if TYPE_CHECKING:
    from relight.light.refine import RefineOptions

REGION_PIXELS = 200_000
"""The region where the light may change is found on at most this many pixels per view (every
stride-th pixel of a larger photo, the region then dilated by a stride)."""
NOISE_MEDIAN = 0.6744897501960817
"""Median of |N(0, 1)|: the pixel noise is the median |second difference| / sqrt(1.5) over it."""


@dataclass
class ShadowPixels:
    """The pixels of the objective, all views pooled (N pixels)."""

    view: np.ndarray  # (N,) int
    uv: np.ndarray  # (N, 2) pixel centre, pixels
    polygon: np.ndarray  # (N,) int
    L: np.ndarray  # (N,) observed radiance, RGB mean, photo units
    noise: np.ndarray  # (N, 2) |second differences| / sqrt(1.5) along v and u (NaN: none)
    centre: np.ndarray  # (N, 3) offset surface point of the pixel centre, metres
    normal: np.ndarray  # (N, 3) camera-side unit normal
    corners: np.ndarray  # (N, 4, 3) offset surface points of the pixel corners, metres


def annotation_mask(shape: tuple[int, int], polylines: list, half: int) -> np.ndarray:
    """Pixels within ``half`` of annotated pixels and of the segments between them."""
    mask = np.zeros(shape, dtype=bool)
    for line in polylines:
        pts = np.asarray(line, dtype=np.float64).reshape(-1, 2)
        dense = [pts[:1]]
        for p, q in zip(pts[:-1], pts[1:], strict=True):
            steps = np.linspace(0, 1, max(2, int(np.ceil(np.linalg.norm(q - p))) + 1))[1:]
            dense.append(p + steps[:, None] * (q - p))
        for u, v in np.concatenate(dense):
            i, j = int(v), int(u)
            mask[
                max(i - half, 0) : max(i + half + 1, 0), max(j - half, 0) : max(j + half + 1, 0)
            ] = 1
    return mask


def noise_map(radiance: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(H, W, 2): |L - (L₋ + L₊)/2| / sqrt(1.5) along v and u within one polygon (NaN where a
    neighbour is missing or on another polygon); its median estimates the pixel noise."""
    out = np.full(radiance.shape + (2,), np.nan)
    for axis in (0, 1):
        lo, hi = np.roll(radiance, 1, axis), np.roll(radiance, -1, axis)
        ok = (np.roll(polygon, 1, axis) == polygon) & (np.roll(polygon, -1, axis) == polygon)
        ok &= polygon >= 0
        border = np.zeros_like(ok)
        (border[[0, -1], :] if axis == 0 else border[:, [0, -1]]).fill(True)
        ok &= ~border
        out[..., axis] = np.where(ok, np.abs(radiance - 0.5 * (lo + hi)) / math.sqrt(1.5), np.nan)
    return out


PROBE = np.stack(np.meshgrid([-0.5, 0.0, 0.5], [-0.5, 0.0, 0.5]), -1).reshape(-1, 2)
"""A pixel's corners, side midpoints and centre: offsets from its centre in pixels."""


@dataclass(frozen=True, eq=False)
class _ViewSurface:
    """What a view's pixel rays hit (H·W pixels) and the every-``stride``-th pixels on a
    surface (``hit``, flat indices) on which the region where the light changes is found."""

    stride: int
    points: np.ndarray  # (H·W, 3) first hits, metres
    normals: np.ndarray  # (H·W, 3) camera-side unit normals
    polygon: np.ndarray  # (H·W,) int, -1 on a miss
    hit: np.ndarray  # (M,) int
    origins: np.ndarray  # (M, 3) offset surface points of ``hit``


def _view_surface(cam: ViewCamera, caster: RayCaster, mesh: PolygonMesh) -> _ViewSurface:
    centres = cam.pixel_centers()
    points, normals, polygon = surface_hits(cam, centres, caster, mesh.face_polygon)
    # Where the light may change is found on every stride-th pixel of a large photo
    stride = max(1, math.ceil(math.sqrt(cam.width * cam.height / REGION_PIXELS)))
    u, v = np.floor(centres).astype(np.int64).T
    hit = np.flatnonzero((polygon >= 0) & (u % stride == 0) & (v % stride == 0))
    origins = offset_origins(points[hit], normals[hit], RAY_EPS_M)
    return _ViewSurface(stride, points, normals, polygon, hit, origins)


def _lit_by(surfaces: list[_ViewSurface], lights: np.ndarray, caster: RayCaster) -> list:
    """Per view: bool (lights, sampled pixels), whether each light lights each pixel."""
    out = []
    for surf in surfaces:
        origins, normals = surf.origins, surf.normals[surf.hit]
        lit = np.zeros((len(lights), len(surf.hit)), dtype=bool)
        for j, light in enumerate(lights):
            lit[j] = shading(origins, normals, light) > 0
            lit[j] &= visible(origins, np.broadcast_to(light, origins.shape), caster)
        out.append(lit)
    return out


def _region(cam: ViewCamera, surf: _ViewSurface, lit: np.ndarray, annotated, opt) -> np.ndarray:
    """bool (H, W): where the predicted direct light changes for lights in the ellipsoid
    (dilated), and the windows around the view's annotated pixels."""
    from scipy import ndimage

    h, w, stride, hit = cam.height, cam.width, surf.stride, surf.hit
    coarse = np.zeros((-(-h // stride), -(-w // stride)), dtype=bool)
    coarse[hit // w // stride, hit % w // stride] = lit.any(axis=0) & ~lit.all(axis=0)
    grow = -(-opt.dilate_px // stride) + (stride > 1)
    coarse = ndimage.binary_dilation(coarse, iterations=grow) if grow else coarse
    region = coarse[np.arange(h)[:, None] // stride, np.arange(w)[None] // stride]
    if annotated is not None:
        region |= annotation_mask((h, w), annotated, opt.window_px)
    return region


def _view_pixels(k: int, view: tuple, surf: _ViewSurface, idx: np.ndarray, scene: tuple):
    """The chosen pixels ``idx`` of view k (``view``: camera, hdr) whose corners, side
    midpoints and centre see one polygon, as the columns of :class:`ShadowPixels`; and the
    rays cast. ``scene`` is (caster, mesh)."""
    (cam, hdr), (caster, mesh) = view, scene
    h, w = cam.height, cam.width
    points, normals, polygon = surf.points, surf.normals, surf.polygon
    centres = cam.pixel_centers()
    sp, sn, spoly = surface_hits(cam, (centres[idx][:, None] + PROBE).reshape(-1, 2), caster,
                                 mesh.face_polygon)  # fmt: skip
    same = np.all(spoly.reshape(len(idx), 9) == polygon[idx][:, None], axis=1)
    rows = [int(np.flatnonzero(np.all(PROBE == c, axis=1))[0]) for c in CORNERS]
    sp_c, sn_c = (a.reshape(len(idx), 9, 3)[same][:, rows] for a in (sp, sn))
    idx = idx[same]
    radiance = np.asarray(hdr, dtype=np.float64).mean(axis=2)
    chunk = dict(
        view=np.full(len(idx), k), uv=centres[idx], polygon=polygon[idx],
        L=radiance.ravel()[idx],
        noise=noise_map(radiance, polygon.reshape(h, w)).reshape(-1, 2)[idx],
        centre=offset_origins(points[idx], normals[idx], RAY_EPS_M), normal=normals[idx],
        corners=offset_origins(
            sp_c.reshape(-1, 3), sn_c.reshape(-1, 3), RAY_EPS_M).reshape(sp_c.shape),
    )  # fmt: skip
    return chunk, len(sp)


def _tile_subset(cat: dict, opt, rng: np.random.Generator) -> dict:
    """At most ``max_pixels`` pixels: a random subset of (view, tile) tiles beyond it."""
    if len(cat["view"]) <= opt.max_pixels:
        return cat
    keys = np.stack([cat["view"], *np.floor(cat["uv"].T / opt.tile_px)], axis=1)
    tiles = np.unique(keys, axis=0, return_inverse=True)[1].ravel()
    counts = np.bincount(tiles)
    order = rng.permutation(len(counts))
    keep = np.isin(tiles, order[np.cumsum(counts[order]) <= opt.max_pixels])
    return {key: value[keep] for key, value in cat.items()}


def select_pixels(
    views: list[tuple[ViewCamera, np.ndarray]],
    caster: RayCaster,
    mesh: PolygonMesh,
    x0: np.ndarray,
    A: np.ndarray,
    annotations: list | None,
    opt: RefineOptions,
    rng: np.random.Generator,
) -> tuple[ShadowPixels | None, np.ndarray, int]:
    """The pixels near the shadows (step 1), or None; the anchor of the free space; the rays.

    The anchor is x0, unless x0 lights less than half as many pixels as the best light
    sampled in the ellipsoid (it lies behind a wall or above the ceiling): then the sample
    nearest to x0 (whitened) that lights at least that many. ``opt``: the
    :class:`relight.light.refine.RefineOptions`.
    """
    r = opt.search_sigma
    z = rng.normal(size=(opt.region_samples, 3))
    z *= r * rng.uniform(size=(len(z), 1)) ** (1 / 3) / np.linalg.norm(z, axis=1)[:, None]
    z = np.concatenate([np.zeros((1, 3)), np.eye(3) * r, -np.eye(3) * r, z])
    surfaces = [_view_surface(cam, caster, mesh) for cam, _ in views]
    rays = sum(cam.width * cam.height for cam, _ in views)

    # The anchor, then lights in the search region kept in its free space
    lit = _lit_by(surfaces, x0 + z @ A.T, caster)
    count = sum(v.sum(axis=1) for v in lit)
    enough = np.flatnonzero(count >= 0.5 * count.max())
    anchor = x0 + z[enough[np.argmin(np.linalg.norm(z[enough], axis=1))]] @ A.T
    lit = _lit_by(surfaces, reachable(anchor, x0 + z @ A.T, caster), caster)
    rays += 2 * sum(v.size for v in lit)
    chunks = []
    for k, (view, surf) in enumerate(zip(views, surfaces, strict=True)):
        annotated = None if annotations is None else annotations[k]
        region = _region(view[0], surf, lit[k], annotated, opt)
        idx = np.flatnonzero(region.ravel() & (surf.polygon >= 0))
        if not len(idx):
            continue
        chunk, cast = _view_pixels(k, view, surf, idx, (caster, mesh))
        rays += cast
        chunks.append(chunk)
    if not chunks or not sum(len(c["view"]) for c in chunks):
        return None, anchor, rays
    cat = {key: np.concatenate([c[key] for c in chunks]) for key in chunks[0]}
    return ShadowPixels(**_tile_subset(cat, opt, rng)), anchor, rays


def penumbra_px(
    pix: ShadowPixels, light: np.ndarray, extent: np.ndarray, caster: RayCaster
) -> float:
    """90th percentile over the shadowed pixels of the penumbra a light box of ``extent`` at
    ``light`` casts, in pixels: extent × (occluder to surface) / (light to occluder) over the
    pixel's footprint."""
    d = light - pix.centre
    r = np.linalg.norm(d, axis=1)
    hits = caster.intersect(pix.centre, d, 0.0, r - RAY_EPS_M)
    if not hits.hit.any():
        return 0.0
    t = hits.t[hits.hit].astype(np.float64)
    c = pix.corners[hits.hit]
    footprint = np.sqrt(np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 3] - c[:, 0]), axis=1))
    width = float(extent.max()) * t / np.maximum(r[hits.hit] - t, 1e-9)
    return float(np.percentile(width / np.maximum(footprint, 1e-12), 90))


@dataclass
class Grouping:
    """Pixels grouped by (view, polygon, tile); groups too small are left out (group -1)."""

    group: np.ndarray  # (N,) int, -1: not used
    n: int
    uv: np.ndarray  # (N, 2) position in the tile, in [-1, 1]
    L: np.ndarray  # (N,) radiance / the group's scale (its 90th percentile)
    sigma: np.ndarray  # (n,) pixel noise in the same units
    size: np.ndarray  # (n,) pixels per group


def grouping(pix: ShadowPixels, tile: int, min_pixels: int) -> Grouping:
    """Pixels grouped by (view, polygon, ``tile``-pixel square); groups under ``min_pixels``
    are left out."""
    t = np.floor(pix.uv / tile)
    keys = np.stack([pix.view, pix.polygon, t[:, 0], t[:, 1]], axis=1)
    _, group, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    group, ok = group.ravel(), counts[group.ravel()] >= min_pixels
    out = np.full(len(group), -1)
    out[ok] = np.unique(group[ok], return_inverse=True)[1].ravel()
    n = int(out.max()) + 1
    size = np.bincount(out[ok], minlength=n)
    order = np.argsort(np.where(ok, out, n), kind="stable")[: ok.sum()]
    spans = [order[a:b] for a, b in itertools.pairwise(np.concatenate([[0], np.cumsum(size)]))]
    scale = np.maximum([np.percentile(pix.L[s], 90) for s in spans], 1e-30)
    sigma = np.array([np.nanmedian(pix.noise[s]) if np.isfinite(pix.noise[s]).any() else np.nan
                      for s in spans]) / (scale * NOISE_MEDIAN)  # fmt: skip
    floor = 0.25 * np.nanmedian(sigma) if np.isfinite(sigma).any() else 1e-3
    sigma = np.maximum(np.where(np.isfinite(sigma), sigma, floor), max(floor, 1e-6))
    L = np.where(ok, pix.L / scale[np.maximum(out, 0)], 0.0)
    return Grouping(out, n, (pix.uv - (t + 0.5) * tile) / (0.5 * tile), L, sigma, size)
