"""Metric scale of a reconstruction: ArUco markers of known size, or a tape-measured distance.

Structure from motion recovers a room only up to scale; the relighting of Grosch, Mueller,
Kresse 2003 needs metres (intensities fall off as 1/r^2). The scene bundle gives the scale one
of two ways (``scale`` in ``scene.json``):

``{"aruco": {"dictionary": "DICT_4X4_50", "marker_size_m": 0.15}}``
    printed ArUco markers (OpenCV ``cv2.aruco``; the markers of a ChArUco board count too, with
    the board's marker size). Each marker's four corners are detected with sub-pixel refinement
    in every registered photo, triangulated from the views that see it (two at least) with the
    cameras held fixed, and its mean side compared with ``marker_size_m``.
``{"distance_m": 2.4, "between": [POINT, POINT]}``
    two surface points a known distance apart, each ``{"view", "pixel"}``: the point where the
    pixel's ray meets a plane fitted to the reconstructed points seen around that pixel
    (:func:`surface_point_from_pixel`).

Markers are detected on *linear* luminance scaled to 8 bits, not on a tone-mapped image: a tone
curve moves the 50 % level of a blurred black-to-white edge, shrinking the dark square (a 1.5 %
scale bias in our tests with the Reinhard preview, 0.6 % without it).

Pixels use the bundle's convention (upper-left pixel centre at (0.5, 0.5)); OpenCV's corners
(centre at (0, 0)) are shifted by +0.5.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.capture.colmap_model import project_points
from relight.core.cameras import ViewCamera

if TYPE_CHECKING:
    import cv2

log = logging.getLogger(__name__)

MAX_CORNER_ERROR_PX = 2.0
"""A triangulated marker corner must reproject within this into every view that saw it."""
MAX_SIDE_SPREAD = 0.1
"""A triangulated marker whose four sides differ by more than this fraction is refused."""


class ScaleError(ValueError):
    """No metric scale could be found from the given markers or distance."""


@dataclass(frozen=True)
class ScaleFit:
    """Metres per model unit, with its relative standard error and what it came from.

    Attributes
    ----------
    scale : metres per model unit
    rel_std : relative standard error of ``scale``
    method : ``aruco`` or ``distance``
    details : JSON-able numbers for the report
    """

    scale: float
    rel_std: float
    method: str
    details: dict


# --------------------------------------------------------------------------------------------
# ArUco markers


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined OpenCV dictionary called ``name`` (e.g. ``DICT_4X4_50``)."""
    import cv2

    valid = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
    if name not in valid:
        raise ScaleError(f"scale.aruco.dictionary {name!r} is not an OpenCV dictionary: {valid}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def marker_image(rgb: np.ndarray, *, linear: bool) -> np.ndarray:
    """(H, W) uint8 luminance for marker detection: linear radiance divided by its 99.5th
    percentile (no tone curve), or LDR code values as they are."""
    grey = np.asarray(rgb, np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    if linear:
        white = float(np.percentile(grey, 99.5))
        grey = grey / white if white > 0 else grey
    return np.round(np.clip(grey, 0.0, 1.0) * 255.0).astype(np.uint8)


def _bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``image`` (H, W) sampled at (..., 2) pixel positions (OpenCV convention), edge-clamped."""
    h, w = image.shape
    x = np.clip(xy[..., 0], 0, w - 1.001)
    y = np.clip(xy[..., 1], 0, h - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    top = image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx
    bottom = image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def refine_corners_by_edges(
    luminance: np.ndarray, corners: np.ndarray, half_width_px: float = 3.0
) -> np.ndarray | None:
    """Corners of a dark square as the intersections of its four edge lines.

    Each edge is located at many points along it (away from its ends) where the intensity
    profile across it crosses halfway between its dark and bright levels -- on *linear*
    intensities the exact position of a blurred step -- and fitted with a straight line.
    OpenCV's sub-pixel corner search is biased towards the inside of an L-shaped corner (the
    markers came out 1-2 % small in our renders); this is not.

    Parameters
    ----------
    luminance : float (H, W), linear
    corners : (4, 2) approximate corners in OpenCV's pixel convention (centre of the first
        pixel at 0, 0), in order around the square

    Returns
    -------
    (4, 2) refined corners in the same convention, or None when an edge has too little contrast
    """
    lines = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        length = float(np.linalg.norm(b - a))
        if length < 8:
            return None
        along = (b - a) / length
        normal = np.array([-along[1], along[0]])
        # normal must point out of the square (away from its centre)
        if (a + b) / 2 @ normal < corners.mean(axis=0) @ normal:
            normal = -normal
        t = np.linspace(0.15, 0.85, max(6, int(length * 0.7)))
        offsets = np.linspace(-half_width_px, half_width_px, int(8 * half_width_px) + 1)
        samples = a + np.outer(t * length, along)[:, None, :] + offsets[None, :, None] * normal
        profile = _bilinear(luminance, samples)  # (points, offsets): dark inside -> bright out
        dark = profile[:, :3].mean(axis=1, keepdims=True)
        bright = profile[:, -3:].mean(axis=1, keepdims=True)
        contrast = (bright - dark)[:, 0]
        good = contrast > 0.2 * max(float(np.median(contrast)), 1e-12)
        level = (profile - dark) / np.where(contrast[:, None] > 0, contrast[:, None], 1.0)
        edge_points = []
        for i in np.flatnonzero(good):
            above = np.flatnonzero(level[i] >= 0.5)
            if above.size == 0 or above[0] == 0:
                continue
            j = above[0]
            f = (0.5 - level[i, j - 1]) / (level[i, j] - level[i, j - 1])
            edge_points.append(samples[i, j - 1] + f * (samples[i, j] - samples[i, j - 1]))
        if len(edge_points) < 4:
            return None
        pts = np.array(edge_points)
        centre = pts.mean(axis=0)
        direction = np.linalg.svd(pts - centre)[2][0]
        lines.append((centre, direction))
    refined = []
    for k in range(4):
        (p, d), (q, e) = lines[(k - 1) % 4], lines[k]
        A = np.array([d, -e]).T
        if abs(np.linalg.det(A)) < 1e-6:
            return None
        s, _ = np.linalg.solve(A, q - p)
        refined.append(p + s * d)
    refined = np.array(refined)
    if np.abs(refined - corners).max() > 2 * half_width_px:
        return None
    return refined


def detect_markers(
    grey: np.ndarray, dictionary: cv2.aruco.Dictionary, luminance: np.ndarray | None = None
) -> dict[int, np.ndarray]:
    """ArUco markers in an 8-bit image: id -> (4, 2) corners (OpenCV's order, clockwise from
    the marker's top left), pixels in the bundle's convention. Ids seen twice are dropped.

    With ``luminance`` (float (H, W), linear) the corners are refined from the markers' edges
    (:func:`refine_corners_by_edges`); otherwise they are OpenCV's sub-pixel corners.
    """
    import cv2

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(grey)
    if ids is None:
        return {}
    ids = ids.ravel().tolist()
    found = {}
    for marker_id, c in zip(ids, corners, strict=True):
        if ids.count(marker_id) > 1:
            log.warning(
                "marker id %d appears %d times in one image: ignored",
                marker_id,
                ids.count(marker_id),
            )
            continue
        corners_cv = np.asarray(c, np.float64).reshape(4, 2)
        if luminance is not None:
            refined = refine_corners_by_edges(np.asarray(luminance, np.float64), corners_cv)
            if refined is None:
                log.info("marker %d: edges too weak to refine, OpenCV corners kept", marker_id)
            else:
                corners_cv = refined
        found[int(marker_id)] = corners_cv + 0.5
    return found


def find_markers(
    rgb: np.ndarray, dictionary: cv2.aruco.Dictionary, *, linear: bool
) -> dict[int, np.ndarray]:
    """Markers of one photo (float (H, W, 3); linear radiance if ``linear``, else code values):
    id -> (4, 2) corners in the bundle's pixel convention, edge-refined on linear photos."""
    luminance = np.asarray(rgb, np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    grey = marker_image(rgb, linear=linear)
    return detect_markers(grey, dictionary, luminance=luminance if linear else None)


def triangulate_point(
    cameras: list[ViewCamera], pixels: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares point of the rays of ``pixels`` (C, 2), one per camera, weighted by
    1 / depth^2; returns the point (3,) and the reprojection errors (C,) pixels."""
    rays = [cam.pixel_rays(px[None]) for cam, px in zip(cameras, pixels, strict=True)]
    origins = np.array([o[0] for o, _ in rays])
    dirs = np.array([d[0] for _, d in rays])
    weights = np.ones(len(cameras))
    for _ in range(2):
        P = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
        A = np.einsum("n,nij->ij", weights, P)
        b = np.einsum("n,nij,nj->i", weights, P, origins)
        X = np.linalg.lstsq(A, b, rcond=None)[0]
        depth = np.einsum("ni,ni->n", X - origins, dirs)
        weights = 1.0 / np.maximum(depth, 1e-9) ** 2
    errors = np.array(
        [
            np.linalg.norm(project_points(cam, X[None])[0][0] - px)
            for cam, px in zip(cameras, pixels, strict=True)
        ]
    )
    return X, errors


def scale_from_markers(
    cameras: Mapping[str, ViewCamera],
    detections: Mapping[str, Mapping[int, np.ndarray]],
    marker_size_m: float,
) -> ScaleFit:
    """Metres per model unit from markers seen in two or more views.

    Parameters
    ----------
    cameras : image name -> camera (model units)
    detections : image name -> {marker id: (4, 2) corner pixels}
    marker_size_m : side of each marker's black square, metres

    Raises
    ------
    ScaleError
        No marker was seen in two views, or none triangulated consistently.
    """
    if not (math.isfinite(marker_size_m) and marker_size_m > 0):
        raise ScaleError(f"scale.aruco.marker_size_m = {marker_size_m} is not a positive length")
    seen: dict[int, list[str]] = {}
    for name, found in detections.items():
        if name in cameras:
            for marker_id in found:
                seen.setdefault(marker_id, []).append(name)
    scales, spreads, used, notes = [], [], {}, []
    for marker_id, names in sorted(seen.items()):
        if len(names) < 2:
            notes.append(f"marker {marker_id}: seen only in {names[0]}")
            continue
        cams = [cameras[n] for n in names]
        corners, worst = [], 0.0
        for k in range(4):
            X, errors = triangulate_point(
                cams, np.array([detections[n][marker_id][k] for n in names])
            )
            corners.append(X)
            worst = max(worst, float(errors.max()))
        corners = np.array(corners)
        sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
        spread = float(sides.std() / sides.mean())
        if worst > MAX_CORNER_ERROR_PX or spread > MAX_SIDE_SPREAD:
            notes.append(
                f"marker {marker_id}: views disagree ({worst:.2f} px reprojection, sides differ "
                f"by {spread:.1%}; two markers with one id?)"
            )
            continue
        scales.append(marker_size_m / float(sides.mean()))
        spreads.append(spread)
        used[int(marker_id)] = {"views": names, "reprojection_px": round(worst, 3)}
    if not scales:
        raise ScaleError(
            "scale.aruco: no marker triangulated from two views or more"
            + (f" ({'; '.join(notes)})" if notes else " (no marker detected)")
        )
    scales = np.array(scales)
    scale = float(scales.mean())
    within = float(np.sqrt(np.mean(np.square(spreads))) / math.sqrt(4 * len(scales)))
    between = float(scales.std(ddof=1) / scale / math.sqrt(len(scales))) if len(scales) > 2 else 0.0
    for note in notes:
        log.info("%s", note)
    return ScaleFit(
        scale=scale,
        rel_std=max(within, between),
        method="aruco",
        details={"markers": used, "notes": notes, "per_marker_scale": scales.tolist()},
    )


# --------------------------------------------------------------------------------------------
# A measured distance between two surface points


@dataclass(frozen=True)
class SurfacePoint:
    """Where a pixel's ray meets the surface, from the reconstructed points around it.

    Attributes
    ----------
    point_in_world : (3,) model units
    std : standard error of the point along the ray, model units
    support : points of the local plane fit
    radius_px : image radius the supporting points were taken from
    """

    point_in_world: np.ndarray
    std: float
    support: int
    radius_px: float


def surface_point_from_pixel(
    camera: ViewCamera,
    pixel: np.ndarray,
    obs_pixels: np.ndarray,
    obs_points: np.ndarray,
    rng: np.random.Generator,
    *,
    min_support: int = 8,
    radii_px: tuple[float, ...] = (15.0, 25.0, 40.0, 60.0, 90.0),
    iterations: int = 200,
) -> SurfacePoint:
    """Intersect the ray of ``pixel`` with a plane fitted to the points observed near it.

    The plane is found by RANSAC over the points whose observations lie within ``radius_px``
    of the pixel (the smallest radius with ``min_support`` inliers), each hypothesis scored by
    its inliers weighted by closeness to the pixel, so that at a crease the plane of the
    nearest points wins; then refitted by least squares to its inliers.

    Parameters
    ----------
    camera : the view's camera
    pixel : (2,) pixel (u, v)
    obs_pixels, obs_points : (M, 2) pixels and (M, 3) points of the view's observations

    Raises
    ------
    ScaleError
        Too few reconstructed points near the pixel, or the ray misses the fitted plane.
    """
    pixel = np.asarray(pixel, float).reshape(2)
    origin, direction = (a[0] for a in camera.pixel_rays(pixel[None]))
    dist_px = np.linalg.norm(obs_pixels - pixel, axis=1)
    depth = (obs_points - origin) @ direction
    for radius in radii_px:
        near = (dist_px < radius) & (depth > 0)
        if near.sum() < min_support:
            continue
        pts, weight = obs_points[near], np.exp(-0.5 * (dist_px[near] / (radius / 2)) ** 2)
        tol = 0.01 * float(np.median(depth[near]))  # 1% of the distance
        best, best_score = None, -1.0
        for _ in range(iterations):
            sample = pts[rng.choice(len(pts), 3, replace=False)]
            normal = np.cross(sample[1] - sample[0], sample[2] - sample[0])
            if np.linalg.norm(normal) < 1e-12:
                continue
            normal /= np.linalg.norm(normal)
            inl = np.abs((pts - sample[0]) @ normal) < tol
            score = float(weight[inl].sum())
            if score > best_score:
                best, best_score = inl, score
        if best is None or best.sum() < min_support:
            continue
        inliers = pts[best]
        centroid = inliers.mean(0)
        _, sing, vt = np.linalg.svd(inliers - centroid)
        normal = vt[2]
        residual_rms = float(sing[2] / math.sqrt(len(inliers)))
        cos = float(direction @ normal)
        if abs(cos) < 0.05:
            raise ScaleError(
                f"view {camera.name!r} pixel {pixel.tolist()}: the ray grazes the surface"
            )
        t = float((centroid - origin) @ normal / cos)
        if t <= 0:
            continue
        std = residual_rms / math.sqrt(len(inliers)) / abs(cos)
        return SurfacePoint(origin + t * direction, std, int(len(inliers)), radius)
    raise ScaleError(
        f"view {camera.name!r} pixel {pixel.tolist()}: fewer than {min_support} reconstructed "
        f"points on one plane within {radii_px[-1]:.0f} px (pick a textured, flat spot)"
    )


def scale_from_distance(distance_m: float, a: SurfacePoint, b: SurfacePoint) -> ScaleFit:
    """Scale that makes ``|a - b|`` equal the measured ``distance_m``."""
    if not (math.isfinite(distance_m) and distance_m > 0):
        raise ScaleError(f"scale.distance_m = {distance_m} is not a positive length")
    model_length = float(np.linalg.norm(a.point_in_world - b.point_in_world))
    if model_length < 10 * max(a.std, b.std, 1e-12):
        raise ScaleError(
            "scale.between: the two points are closer than 10 of their own standard errors "
            f"({model_length:.4g} vs {max(a.std, b.std):.3g} model units): pick points far apart"
        )
    rel_std = math.hypot(a.std, b.std) / model_length
    return ScaleFit(
        scale=distance_m / model_length,
        rel_std=rel_std,
        method="distance",
        details={"model_length": model_length, "support": [a.support, b.support]},
    )
