"""Camera reconstruction (COLMAP via pycolmap) on a Mitsuba-rendered room, and its parts.

The room (``tests/multiview_scene.py``) is 4 x 3 x 2.5 m with textured faces and four ArUco
markers, seen by 8 cameras of known pose; everything here is compared with that truth.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from relight.capture.colmap_model import project_points, view_cameras
from relight.capture.colmap_sfm import (
    ReconstructionError,
    SfmOptions,
    feature_image,
    run_sfm,
    write_feature_images,
)
from relight.capture.floor_frame import floor_frame
from relight.capture.markers import (
    ScaleError,
    aruco_dictionary,
    detect_markers,
    find_markers,
    scale_from_markers,
    surface_point_from_pixel,
)
from relight.capture.track_triangulation import triangulate_tracks
from relight.core.cameras import ViewCamera, load_cameras
from relight.pipeline.stage import StageContext, StageFailure, registered_stages
from tests.multiview_scene import (
    distance_scale,
    make_scene,
    marker_texture,
    run_camera_stage,
    stage_inputs,
    umeyama,
    write_blank_view,
    write_colmap_text,
)

CENTRE_TOL = 0.01  # camera centres within 1% of the room diagonal after a similarity
SFM_SCALE_TOL = 0.01  # a metric scale vs the camera centres' scale: the SfM model's own
# consistency (structure 2.5 m away vs the 1.6 m ring of centres) is ~0.5% on these images
MARKER_TRUE_CAMERAS_TOL = 0.002  # marker scale with the true cameras: detection alone
HEIGHT_TOL_M = 0.02  # camera heights above the found floor, metres
UP_TOL_DEG = 1.0  # the found up direction vs the truth
DISTANCE_PIXELS = [[60.0, 100.0], [240.0, 340.0]]  # view0: the y = 0 wall, the floor


@pytest.fixture(scope="session")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.getbasetemp() / "multiview_room")


@pytest.fixture(scope="session")
def staged(scene, tmp_path_factory):
    """The camera stage run once, with the scale from a measured distance."""
    scale = distance_scale(scene, "view0", DISTANCE_PIXELS)
    model, figures = run_camera_stage(
        scene, scale, tmp_path_factory.getbasetemp() / "recon_distance"
    )
    return model, figures


@pytest.fixture(scope="module")
def with_blank(scene, tmp_path_factory):
    """Structure from motion on the 8 views, a blank view and an extra photo of pure noise
    (an 8-bit PNG), with the pure functions the stage calls."""
    from relight.core.imageio import write_png

    root = tmp_path_factory.mktemp("sfm_blank")
    views = {v: scene.hdr_dir / f"{v}.exr" for v in scene.views}
    views["blank"] = write_blank_view(scene)
    noise = np.random.default_rng(0).integers(0, 256, (360, 480, 3), dtype=np.uint8)
    write_png(root / "noise.png", noise)
    files = write_feature_images(views, {"extra/noise.png": root / "noise.png"}, root / "images")
    return run_sfm(root / "images", files, root / "colmap", SfmOptions(num_threads=2))


def _aligned(scene, cams: dict[str, ViewCamera], with_scale: bool):
    names = sorted(scene.views)
    recon = np.array([cams[n].center_in_world for n in names])
    truth = np.array([scene.cameras[n].center_in_world for n in names])
    return umeyama(recon, truth, with_scale=with_scale)


def test_every_view_registers_and_centres_match(scene, staged):
    model, figures = staged
    cams = load_cameras(model)
    assert sorted(cams) == sorted(scene.views)
    s, _, _, residuals = _aligned(scene, cams, with_scale=True)
    worst = float(residuals.max() / scene.room_diagonal_m)
    print(
        f"\ncentres after similarity: max {residuals.max() * 1000:.1f} mm = {worst:.4%} of the "
        f"diagonal; reprojection {figures['mean_reprojection_error_px']} px"
    )
    assert worst < CENTRE_TOL


def test_distance_gives_metric_scale_and_floor_gives_up(scene, staged):
    model, figures = staged
    cams = load_cameras(model)
    s, R, _, residuals = _aligned(scene, cams, with_scale=True)
    up_error = math.degrees(math.acos(min(1.0, float(R[:, 2] @ [0, 0, 1]))))
    heights = np.array([cams[n].center_in_world[2] for n in scene.views])
    true_heights = np.array([scene.cameras[n].center_in_world[2] for n in scene.views])
    info = json.loads((model / "reconstruction.json").read_text())
    print(
        f"\nscale error {s - 1:+.4%} (stated rel. std {figures['scale_rel_std']:.3%}); "
        f"up error {up_error:.3f} deg; heights error max "
        f"{np.abs(heights - true_heights).max() * 1000:.1f} mm; floor {info['floor']}"
    )
    assert abs(s - 1) < SFM_SCALE_TOL
    assert info["up_in_world"] == [0.0, 0.0, 1.0]
    assert up_error < UP_TOL_DEG
    assert np.abs(heights - true_heights).max() < HEIGHT_TOL_M


def test_blank_view_is_reported_by_name(scene, with_blank):
    from relight.capture.reconstruct_cameras import require_registered

    print(f"\nunregistered: {with_blank.unregistered}")
    assert sorted(with_blank.registered) == sorted(scene.views)
    assert set(with_blank.unregistered) == {"blank", "extra/noise.png"}
    assert "0 SIFT features" in with_blank.unregistered["blank"]
    # the stage fails naming an unregistered view, but not an unregistered extra photo
    require_registered(scene.views, with_blank)
    with pytest.raises(StageFailure, match=r"not registered by COLMAP: blank \(blank: 0 SIFT"):
        require_registered([*scene.views, "blank"], with_blank)


def test_too_few_registered_images_is_an_error(tmp_path):
    from relight.core.imageio import write_png

    rng = np.random.default_rng(1)
    views = {}
    for name in ("a", "b"):
        write_png(tmp_path / f"{name}.png", rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
        views[name] = tmp_path / f"{name}.png"
    files = write_feature_images(views, {}, tmp_path / "images")
    with pytest.raises(ReconstructionError, match=r"a: \d+ features"):
        run_sfm(tmp_path / "images", files, tmp_path / "colmap", SfmOptions(num_threads=2))


def test_aruco_markers_give_metric_scale(scene, with_blank, tmp_path):
    from relight.core.imageio import read_image

    dictionary = aruco_dictionary("DICT_4X4_50")
    detections = {
        n: find_markers(read_image(scene.hdr_dir / f"{n}.exr", rgb=True), dictionary, linear=True)
        for n in scene.views
    }
    # With the true cameras (metres): the error is the markers' own
    true_cams = load_cameras(write_colmap_text(scene, tmp_path / "true"))
    exact = scale_from_markers(true_cams, detections, scene.marker_size_m)
    # With the reconstructed cameras: against the scale of their centres
    cams = view_cameras(with_blank.reconstruction)
    fit = scale_from_markers(cams, detections, scene.marker_size_m)
    s_true, _, _, _ = _aligned(scene, cams, with_scale=True)
    error = fit.scale / s_true - 1
    print(
        f"\nmarker scale error with true cameras {exact.scale - 1:+.3%} (stated rel. std "
        f"{exact.rel_std:.3%}); with reconstructed ones {error:+.3%} (stated {fit.rel_std:.3%}), "
        f"markers {sorted(fit.details['markers'])}"
    )
    assert len(fit.details["markers"]) == len(exact.details["markers"]) == 4
    assert abs(exact.scale - 1) < MARKER_TRUE_CAMERAS_TOL
    assert abs(error) < SFM_SCALE_TOL


# --------------------------------------------------------------------------------------------
# Bad input: refused before COLMAP runs


def _camera_ctx(scene, root, scale):
    import relight.dag  # noqa: F401
    from relight.capture.reconstruct_cameras import ReconstructCamerasParams

    inputs = stage_inputs(root, scene, scale)
    (root / "out").mkdir()
    spec = registered_stages()["reconstruct_cameras"]
    return StageContext(spec, ReconstructCamerasParams(), inputs, {"cameras": root / "out"})


@pytest.mark.parametrize(
    ("scale", "message"),
    [
        (None, "scale: required"),
        ({"distance_m": 2.0, "between": [[0, 0, 0], [1, 0, 0]]}, "world coordinates"),
        (
            {"distance_m": 2.0, "between": [{"view": "nope", "pixel": [1, 1]}] * 2},
            "unknown view 'nope'",
        ),
        ({"aruco": {"dictionary": "DICT_9X9_7", "marker_size_m": 0.1}}, "not an OpenCV"),
    ],
)
def test_bad_scale_is_refused_first(scene, tmp_path, scale, message):
    from relight.capture.reconstruct_cameras import reconstruct_cameras

    with pytest.raises(StageFailure, match=message):
        reconstruct_cameras(_camera_ctx(scene, tmp_path, scale))


# --------------------------------------------------------------------------------------------
# The parts, against closed forms


def _pinhole(name, center, target, f=300.0, w=480, h=360, model="PINHOLE", k=0.0):
    forward = (np.asarray(target, float) - center) / np.linalg.norm(np.asarray(target) - center)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    params = [f, f, w / 2, h / 2] if model == "PINHOLE" else [f, w / 2, h / 2, k]
    return ViewCamera(name, model, w, h, np.array(params), R, -R @ np.asarray(center, float))


def test_feature_image_stretches_and_keeps_blank_flat():
    rng = np.random.default_rng(0)
    hdr = rng.uniform(0.2, 0.3, (40, 50, 3)).astype(np.float32)
    out = feature_image(hdr, linear=True)
    assert out.dtype == np.uint8 and out.shape == (40, 50)
    assert np.percentile(out, 99) >= 250 and np.percentile(out, 1) <= 5
    flat = feature_image(np.full((8, 8, 3), 0.5, np.float32), linear=True)
    assert flat.max() - flat.min() == 0


def test_triangulate_tracks_recovers_points_with_distortion():
    rng = np.random.default_rng(1)
    truth = rng.uniform([-1, 3, -1], [1, 4, 1], (50, 3))
    cams = [
        _pinhole(f"c{i}", np.array([x, 0.0, 0.0]), [0, 3.5, 0], model="SIMPLE_RADIAL", k=0.05)
        for i, x in enumerate((-0.6, 0.0, 0.7))
    ]
    keypoints = [project_points(c, truth)[0] for c in cams]
    idx = np.arange(len(truth))
    matches = [(0, 1, np.stack([idx, idx], 1)), (1, 2, np.stack([idx, idx], 1))]
    result = triangulate_tracks(cams, keypoints, matches)
    assert len(result.points) == len(truth)
    order = np.lexsort(result.points.T)
    assert np.abs(result.points[order] - truth[np.lexsort(truth.T)]).max() < 1e-6
    assert result.errors_px.max() < 1e-4 and (result.track_lengths == 3).all()


def test_triangulate_tracks_drops_ambiguous_tracks():
    cams = [
        _pinhole(f"c{i}", np.array([x, 0.0, 0.0]), [0, 3, 0]) for i, x in enumerate((-0.5, 0.5))
    ]
    points = np.array([[0.0, 3.0, 0.0], [0.3, 3.2, 0.1]])
    keypoints = [project_points(c, points)[0] for c in cams]
    # keypoint 0 of camera 0 matched to both keypoints of camera 1: one track, two in camera 1
    matches = [(0, 1, np.array([[0, 0], [0, 1]]))]
    assert len(triangulate_tracks(cams, keypoints, matches).points) == 0


def test_surface_point_on_a_crease_takes_the_nearer_plane():
    rng = np.random.default_rng(2)
    cam = _pinhole("v", np.array([0.0, -3.0, 1.0]), [0.0, 0.0, 1.0])
    wall = np.column_stack([rng.uniform(-2, 0.02, 300), np.zeros(300), rng.uniform(0, 2, 300)])
    side = np.column_stack([np.full(300, 0.02), rng.uniform(-1.5, 0, 300), rng.uniform(0, 2, 300)])
    pts = np.concatenate([wall, side])
    pixels, _ = project_points(cam, pts)
    target = np.array([-0.3, 0.0, 1.2])
    pixel, _ = project_points(cam, target[None])
    found = surface_point_from_pixel(cam, pixel[0], pixels, pts, rng)
    assert np.linalg.norm(found.point_in_world - target) < 1e-6
    with pytest.raises(ScaleError, match="fewer than"):
        surface_point_from_pixel(cam, pixel[0], pixels[:3], pts[:3], rng)


def test_markers_scale_from_exact_corners_and_detection():
    side = 0.2
    corners = np.array([[-1, 0, 1], [1, 0, 1], [1, 0, -1], [-1, 0, -1]]) * side / 2 + [0, 2.0, 0]
    cams = {
        n: _pinhole(n, np.array([x, 0.0, 0.3]), [0, 2, 0]) for n, x in (("a", -0.4), ("b", 0.5))
    }
    scale_true = 2.5  # metres per model unit: the model's marker is side / 2.5 long
    model_corners = corners / scale_true
    detections = {n: {3: project_points(c, model_corners)[0]} for n, c in cams.items()}
    fit = scale_from_markers(cams, detections, side)
    assert fit.scale == pytest.approx(scale_true, rel=1e-9)
    with pytest.raises(ScaleError, match="seen only in a"):
        scale_from_markers(cams, {"a": detections["a"]}, side)
    # Detection on a marker image (the texture, unflipped, at 2 px per texel): corners in the
    # bundle's pixel convention, OpenCV's within a pixel, edge-refined within 0.1 px
    texture = np.flipud(marker_texture(5)[:, :, 0])
    image = np.round(np.kron(texture, np.ones((2, 2))) * 255).astype(np.uint8)
    pad = (image.shape[0] - 240) / 2  # 120-texel marker, doubled
    box = np.array([[pad, pad], [pad + 240, pad], [pad + 240, pad + 240], [pad, pad + 240]])
    dictionary = aruco_dictionary("DICT_4X4_50")
    found = detect_markers(image, dictionary)
    refined = detect_markers(image, dictionary, luminance=image / 255.0)
    assert set(found) == set(refined) == {5}
    assert np.abs(found[5] - box).max() < 1.0
    assert np.abs(refined[5] - box).max() < 0.1


def test_floor_frame_puts_the_floor_at_zero():
    rng = np.random.default_rng(3)
    # A tilted box room: floor z = 0, walls, seen by cameras at 1.5 m looking level
    floor = np.column_stack([rng.uniform(0, 4, 800), rng.uniform(0, 3, 800), np.zeros(800)])
    wall = np.column_stack([np.zeros(500), rng.uniform(0, 3, 500), rng.uniform(0, 2.5, 500)])
    top = np.column_stack([rng.uniform(0, 4, 300), rng.uniform(0, 3, 300), np.full(300, 2.5)])
    pts = np.concatenate([floor, wall, top]) + rng.normal(0, 0.003, (1600, 3))
    cams = [
        _pinhole(f"c{i}", np.array([2 + np.cos(a), 1.5 + np.sin(a), 1.5]), [0, 1.5, 1.5])
        for i, a in enumerate((0.3, 1.0, 2.0))
    ]
    tilt = np.array(
        [[1, 0, 0], [0, math.cos(0.3), -math.sin(0.3)], [0, math.sin(0.3), math.cos(0.3)]]
    )
    centers = np.array([c.center_in_world for c in cams]) @ tilt.T
    rotations = np.array([c.R_cam_from_world @ tilt.T for c in cams])
    frame = floor_frame(pts @ tilt.T, centers, rotations, 0.02, 50, rng)
    assert frame is not None and frame.x_from == "wall"
    new_floor = frame.sim.apply(floor @ tilt.T)
    assert np.abs(new_floor[:, 2]).max() < 1e-2
    assert frame.sim.apply(centers)[:, 2] == pytest.approx(1.5, abs=1e-2)


def test_every_parameter_reaches_colmap():
    """The parameters COLMAP reads are the stage's declared fields, with the camera models
    the pipeline can load as the only choices."""
    from typing import get_args

    from relight.capture.reconstruct_cameras import (
        CameraModel,
        ReconstructCamerasParams,
        _sfm_options,
    )
    from relight.core.cameras import SUPPORTED_MODELS

    assert set(get_args(CameraModel)) == set(SUPPORTED_MODELS)
    p = ReconstructCamerasParams(
        max_image_size=800,
        max_num_features=1000,
        peak_threshold=0.002,
        matcher="sequential",
        camera_model="PINHOLE",
        shared_intrinsics=False,
        seed=3,
    )
    options = _sfm_options(p)
    for name in ("max_image_size", "max_num_features", "peak_threshold", "matcher", "seed"):
        assert getattr(options, name) == getattr(p, name)
    assert (options.camera_model, options.shared_intrinsics) == ("PINHOLE", False)
    with pytest.raises(ValueError, match="camera_model"):
        ReconstructCamerasParams(camera_model="FISHEYE")
