"""Feature tracks triangulated with the cameras held fixed: a denser point cloud for geometry.

The mapper (:mod:`relight.capture.colmap_sfm`) keeps fewer points than the matches support, and
a bundle that gives cameras without points brings none. :func:`triangulate_tracks` links the
database's verified pairwise matches (:func:`relight.capture.colmap_sfm.read_matches`) into
tracks and triangulates each with the given cameras (weighted least squares of its rays),
keeping the points with small reprojection errors, in front of every camera and with a wide
enough triangulation angle. The ``reconstruct_geometry`` stage
(:mod:`relight.capture.reconstruct_geometry`) uses them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relight.capture.colmap_model import project_points
from relight.core.cameras import ViewCamera


@dataclass(frozen=True)
class TriangulatedPoints:
    """Points triangulated from feature tracks with fixed cameras.

    Attributes
    ----------
    points : float64 (N, 3), world units of the cameras
    observers : float64 (N, 3), mean centre of the cameras that see each point
    errors_px : float64 (N,), largest reprojection error over each track, pixels
    track_lengths : int64 (N,), observations per point
    """

    points: np.ndarray
    observers: np.ndarray
    errors_px: np.ndarray
    track_lengths: np.ndarray


@dataclass(frozen=True)
class _Tracks:
    """Keypoint observations linked into tracks.

    Attributes
    ----------
    obs_track : int (M,), the track of each observation, in 0 .. n_tracks - 1
    obs_image : int (M,), the camera of each observation
    obs_pixel : float (M, 2), its keypoint, pixels
    n_tracks : number of tracks
    """

    obs_track: np.ndarray
    obs_image: np.ndarray
    obs_pixel: np.ndarray
    n_tracks: int


def _link_tracks(
    keypoints: list[np.ndarray], matches: list[tuple[int, int, np.ndarray]]
) -> _Tracks | None:
    """Tracks as connected components of the match graph, dropping those that hold two
    keypoints of one image (ambiguous); None when there is none."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offsets = np.concatenate([[0], np.cumsum([len(k) for k in keypoints])])
    n_nodes = int(offsets[-1])
    if n_nodes == 0 or not matches:
        return None
    rows = np.concatenate([offsets[a] + m[:, 0] for a, _, m in matches])
    cols = np.concatenate([offsets[b] + m[:, 1] for _, b, m in matches])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_nodes, n_nodes))
    _, label = connected_components(graph, directed=False)
    image_of = np.repeat(np.arange(len(keypoints)), np.diff(offsets))
    sizes = np.bincount(label)
    node = np.flatnonzero(sizes[label] >= 2)
    # Drop tracks that hold two keypoints of one image
    pair = label[node].astype(np.int64) * len(keypoints) + image_of[node]
    _, inverse, counts = np.unique(pair, return_inverse=True, return_counts=True)
    ambiguous = np.unique(label[node][counts[inverse] > 1])
    node = node[~np.isin(label[node], ambiguous)]
    if node.size == 0:
        return None
    track_ids, obs_track = np.unique(label[node], return_inverse=True)
    return _Tracks(obs_track, image_of[node], np.concatenate(keypoints)[node], len(track_ids))


def _observation_rays(cameras: list[ViewCamera], tracks: _Tracks) -> tuple[np.ndarray, np.ndarray]:
    """World rays (origins, unit directions; (M, 3) each) of every observation."""
    origins = np.zeros((tracks.obs_image.size, 3))
    dirs = np.zeros((tracks.obs_image.size, 3))
    for c, cam in enumerate(cameras):
        sel = tracks.obs_image == c
        if sel.any():
            origins[sel], dirs[sel] = cam.pixel_rays(tracks.obs_pixel[sel])
    return origins, dirs


def _ray_points(
    origins: np.ndarray, dirs: np.ndarray, tracks: _Tracks
) -> tuple[np.ndarray, np.ndarray]:
    """Each track's weighted least-squares point of its rays, solved twice (weights
    1 / depth^2 from the first solution): points (T, 3) and whether each was solvable (T,)."""
    weights = np.ones(tracks.obs_track.size)
    for _ in range(2):
        P = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
        A = np.zeros((tracks.n_tracks, 3, 3))
        b = np.zeros((tracks.n_tracks, 3))
        np.add.at(A, tracks.obs_track, weights[:, None, None] * P)
        np.add.at(b, tracks.obs_track, weights[:, None] * np.einsum("nij,nj->ni", P, origins))
        ok = np.isfinite(A).all(axis=(1, 2)) & np.isfinite(b).all(axis=1)
        ok[ok] = np.linalg.cond(A[ok]) < 1e8
        X = np.zeros((tracks.n_tracks, 3))
        X[ok] = np.linalg.solve(A[ok], b[ok][:, :, None])[:, :, 0]
        depth = np.einsum("ni,ni->n", X[tracks.obs_track] - origins, dirs)
        weights = 1.0 / np.maximum(depth, 1e-9) ** 2
    return X, ok


def _track_errors(
    cameras: list[ViewCamera], X: np.ndarray, origins: np.ndarray, tracks: _Tracks
) -> tuple[np.ndarray, np.ndarray]:
    """Per track (T,): the largest reprojection error over its observations, pixels (inf
    when the point is behind a camera), and its triangulation angle, degrees."""
    obs_track = tracks.obs_track
    errors = np.zeros(obs_track.size)
    in_front = np.zeros(obs_track.size, bool)
    for c, cam in enumerate(cameras):
        sel = tracks.obs_image == c
        if sel.any():
            proj, z = project_points(cam, X[obs_track[sel]])
            errors[sel] = np.linalg.norm(proj - tracks.obs_pixel[sel], axis=1)
            in_front[sel] = z > 0
    to_point = X[obs_track] - origins
    to_point /= np.maximum(np.linalg.norm(to_point, axis=1, keepdims=True), 1e-12)
    mean_dir = np.zeros((tracks.n_tracks, 3))
    np.add.at(mean_dir, obs_track, to_point)
    mean_dir /= np.maximum(np.linalg.norm(mean_dir, axis=1, keepdims=True), 1e-12)
    half_angle = np.degrees(
        np.arccos(np.clip(np.einsum("ni,ni->n", to_point, mean_dir[obs_track]), -1, 1))
    )
    max_error = np.zeros(tracks.n_tracks)
    np.maximum.at(max_error, obs_track, np.where(in_front, errors, np.inf))
    max_half = np.zeros(tracks.n_tracks)
    np.maximum.at(max_half, obs_track, half_angle)
    return max_error, 2 * max_half


def triangulate_tracks(
    cameras: list[ViewCamera],
    keypoints: list[np.ndarray],
    matches: list[tuple[int, int, np.ndarray]],
    *,
    max_error_px: float = 2.0,
    min_angle_deg: float = 2.0,
) -> TriangulatedPoints:
    """Link pairwise matches into tracks and triangulate each with the cameras held fixed.

    Tracks are the connected components of the match graph; a track with two keypoints in one
    image is dropped (ambiguous). Each point minimises the squared distances to its rays
    weighted by 1 / depth^2 (about the angular error), solved twice; a point is kept when its
    every reprojection error is below ``max_error_px``, it lies in front of every camera and
    its rays span at least ``min_angle_deg``.

    Parameters
    ----------
    cameras : the C cameras
    keypoints : per camera (K_c, 2) pixels
    matches : ``(camera a, camera b, (M, 2) keypoint indices into a and b)``
    """
    tracks = _link_tracks(keypoints, matches)
    if tracks is None:
        return TriangulatedPoints(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int))
    origins, dirs = _observation_rays(cameras, tracks)
    X, ok = _ray_points(origins, dirs, tracks)
    max_error, angle = _track_errors(cameras, X, origins, tracks)
    keep = ok & (max_error <= max_error_px) & (angle >= min_angle_deg)
    # The mean centre of the cameras that see each point
    centers = np.array([cam.center_in_world for cam in cameras])
    observers = np.zeros((tracks.n_tracks, 3))
    np.add.at(observers, tracks.obs_track, centers[tracks.obs_image])
    lengths = np.bincount(tracks.obs_track, minlength=tracks.n_tracks)
    observers /= lengths[:, None]
    return TriangulatedPoints(X[keep], observers[keep], max_error[keep], lengths[keep])
