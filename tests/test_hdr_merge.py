"""Tests of stages.hdr_merge: response calibration, merge, clipping flags, alignment, errors.

Real stacks: Debevec & Malik's memorial church (against Debevec's own radiance map), the
Taipei night stack, and the example room's brackets (against Mitsuba's radiance). Synthetic
stacks: a known radiance through a known response (gamma 1/2.2, clipping, noise).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from relight.capture.hdr_align import align_mtb, detect_registration_border
from relight.capture.hdr_brackets import (
    HdrMergeError,
    estimate_black_level,
    resolve_exposure_times,
)
from relight.capture.hdr_response import CameraResponse, calibrate_response, plot_response
from relight.capture.radiance_map import merge_hdr, merge_hdr_opencv
from relight.core import imageio

LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)

# Named tolerances (measured values in the comments).
MEMORIAL_MIN_CORR = 0.99  # brief; measured 0.9994 (Debevec), 0.998 (Robertson)
MEMORIAL_MAX_MEDIAN_REL = 0.03  # measured 1.8 %
ROOM_MIN_CORR = 0.995  # measured 0.9996
ROOM_MAX_MEDIAN_REL = 0.03  # measured 0.9 % (luminance), 1.2 % (RGB)
SYNTH_MAX_MEDIAN_REL = 0.02  # measured 0.7 %
SYNTH_MAX_P95_REL = 0.05  # measured 2.4 %
SYNTH_WELL_EXPOSED_WEIGHT = 20.0  # pixels with at least this total hat weight ...
SYNTH_MAX_P99_REL_WELL_EXPOSED = 0.05  # ... have a 99th percentile error below (measured 3.5 %)
SYNTH_MAX_CURVE_RMS = 0.03  # ln units over Z in [20, 240]; measured 0.014
OPENCV_RTOL = 1e-4  # float32 accumulation order
ORDER_RTOL = 1e-3  # calibration with the brackets reversed
BOUND_RTOL = 1e-5  # exp(log(x)) in float32
MTB_TEXTURE_SIGMA = 4.0  # px; MTB fails on finer (sigma 2) random texture

GAMMA = 2.2
SYNTH_TIMES = (1 / 64, 1 / 16, 1 / 4, 1.0, 4.0)


def log_luminance(rgb: np.ndarray) -> np.ndarray:
    return np.log(rgb @ LUMA)


def agreement(radiance: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Pearson correlation of log luminance, and the median relative error of luminance
    after the best (median) scale, over ``mask``."""
    a, b = log_luminance(radiance[mask]), log_luminance(reference[mask])
    corr = float(np.corrcoef(a, b)[0, 1])
    scale = np.median(a - b)
    return corr, float(np.median(np.abs(np.exp(a - b - scale) - 1)))


def read_image_list(folder: Path) -> tuple[list[np.ndarray], list[float]]:
    """Debevec's image_list.txt: file name, exposure time in seconds, ..."""
    rows = [
        line.split()
        for line in (folder / "image_list.txt").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    return [imageio.read_ldr_u8(folder / r[0]) for r in rows], [float(r[1]) for r in rows]


# ---- Synthetic stacks ------------------------------------------------------------------------


def synthetic_radiance(height: int = 96, width: int = 128) -> np.ndarray:
    """Smooth radiance spanning 4 decades (0.005 .. 150), three different channel gains."""
    x = np.geomspace(1e-2, 1e2, width)
    y = 1.0 + 0.5 * np.sin(np.linspace(0.0, 6.0, height))
    return (y[:, None, None] * x[None, :, None] * np.array([1.0, 0.8, 0.6])).astype(np.float64)


def synthetic_brackets(
    radiance: np.ndarray, times, rng: np.random.Generator, noise: float = 0.5
) -> list[np.ndarray]:
    """Z = round(255 clip(E t, 0, 1)^(1/2.2) + N(0, noise)), clipped to 0..255."""
    out = []
    for t in times:
        z = 255.0 * np.clip(radiance * t, 0.0, 1.0) ** (1.0 / GAMMA)
        z = z + rng.normal(0.0, noise, radiance.shape)
        out.append(np.clip(np.round(z), 0, 255).astype(np.uint8))
    return out


@pytest.fixture(scope="module")
def synthetic():
    rng = np.random.default_rng(20030101)
    radiance = synthetic_radiance()
    return radiance, synthetic_brackets(radiance, SYNTH_TIMES, rng)


def test_synthetic_stack_recovers_radiance_and_response(synthetic, record_property) -> None:
    radiance, images = synthetic
    response = calibrate_response(images, SYNTH_TIMES)
    result = merge_hdr(images, SYNTH_TIMES, response)
    assert result.radiance.shape == radiance.shape and result.radiance.dtype == np.float32
    assert np.isfinite(result.radiance).all()

    # Radiance up to one scale
    ratio = result.radiance[result.valid] / radiance[result.valid]
    rel = np.abs(ratio / np.median(ratio) - 1)
    well = result.weight[result.valid] >= SYNTH_WELL_EXPOSED_WEIGHT
    record_property("synthetic_median_rel", float(np.median(rel)))
    record_property("synthetic_p95_rel", float(np.percentile(rel, 95)))
    assert np.median(rel) < SYNTH_MAX_MEDIAN_REL
    assert np.percentile(rel, 95) < SYNTH_MAX_P95_REL
    assert np.percentile(rel[well], 99) < SYNTH_MAX_P99_REL_WELL_EXPOSED

    # Response up to one offset in log: ln X = 2.2 ln(Z / 255)
    z = np.arange(20, 241)
    error = response.log_curve[z] - GAMMA * np.log(z / 255.0)[:, None]
    error -= error.mean(axis=0)
    record_property("synthetic_curve_rms_ln", float(np.sqrt(np.mean(error**2))))
    assert np.sqrt(np.mean(error**2)) < SYNTH_MAX_CURVE_RMS
    assert response.monotonic()
    assert response.curve[128] == pytest.approx([1, 1, 1])
    assert 0 < response.residual_log_rms < 0.1
    assert response.samples >= 256


def test_calibration_is_deterministic(synthetic) -> None:
    _, images = synthetic
    a = calibrate_response(images, SYNTH_TIMES)
    b = calibrate_response(images[::-1], SYNTH_TIMES[::-1])
    np.testing.assert_array_equal(a.curve, calibrate_response(images, SYNTH_TIMES).curve)
    # The order of the brackets doesn't matter (up to float32 SVD round-off where the curve
    # is well constrained).
    np.testing.assert_allclose(a.curve[20:241], b.curve[20:241], rtol=ORDER_RTOL)


def test_merge_matches_opencv_reference() -> None:
    """With black level 0 and saturation 255 our hat is OpenCV 5's ``min(Z, 255 - Z)``; on a
    grey stack OpenCV's channel-averaged weight equals our per-channel one."""
    rng = np.random.default_rng(7)
    grey = synthetic_radiance(40, 60)[:, :, :1].repeat(3, axis=2)
    images = synthetic_brackets(grey, SYNTH_TIMES, rng, noise=0.0)
    response = calibrate_response(images, SYNTH_TIMES)
    ours = merge_hdr(images, SYNTH_TIMES, response, black_level=0, saturation_level=255)
    reference = merge_hdr_opencv(images, SYNTH_TIMES, response)
    assert ours.valid.mean() > 0.9
    np.testing.assert_allclose(ours.radiance[ours.valid], reference[ours.valid], rtol=OPENCV_RTOL)


def test_robertson_merge_formula(synthetic) -> None:
    """The Robertson estimate (sum w t X / sum w t^2) with a good response is as accurate as
    Debevec's. (OpenCV's Robertson *calibration* is poor on this stack: see the report.)"""
    radiance, images = synthetic
    response = calibrate_response(images, SYNTH_TIMES)
    result = merge_hdr(images, SYNTH_TIMES, response, method="robertson")
    assert result.method == "robertson"
    ratio = result.radiance[result.valid] / radiance[result.valid]
    assert np.median(np.abs(ratio / np.median(ratio) - 1)) < SYNTH_MAX_MEDIAN_REL
    robertson = calibrate_response(images, SYNTH_TIMES, method="robertson")
    assert robertson.method == "robertson" and robertson.lambda_ is None
    assert np.isfinite(robertson.residual_log_rms)


def test_pixels_clipped_in_every_frame_get_flagged_bounds(synthetic) -> None:
    _, images = synthetic
    images = [im.copy() for im in images]
    for im in images:
        im[:8, :8] = 255  # a lamp: saturated in every frame
        im[-8:, :8] = 0  # a hole: black in every frame
    ignore = np.zeros(images[0].shape[:2], dtype=bool)
    ignore[40:44, 60:64] = True  # masked in every frame
    response = calibrate_response(images, SYNTH_TIMES, ignore=ignore)
    result = merge_hdr(images, SYNTH_TIMES, response, ignore=ignore)
    assert np.isfinite(result.radiance).all() and result.radiance.min() >= 0
    assert result.saturated[:8, :8].all() and result.black[-8:, :8].all()
    assert not result.valid[:8, :8].any()
    # Lamp: the tightest lower bound, curve[255] / shortest time; hole: curve[0] / longest.
    lamp = np.broadcast_to(response.curve[255] / min(SYNTH_TIMES), (8, 8, 3))
    hole = np.broadcast_to(response.curve[0] / max(SYNTH_TIMES), (8, 8, 3))
    np.testing.assert_allclose(result.radiance[:8, :8], lamp, rtol=BOUND_RTOL)
    np.testing.assert_allclose(result.radiance[-8:, :8], hole, rtol=BOUND_RTOL)
    assert result.no_data[40:44, 60:64].all() and (result.radiance[40:44, 60:64] == 0).all()
    assert result.n_saturated >= 64 and result.n_black >= 64
    # Every frame says "at least curve[255] / t"; the lamp gets the largest of these bounds.
    every_frame = response.curve[255] / np.array(SYNTH_TIMES)[:, None]  # (P, 3)
    assert (result.radiance[:8, :8].reshape(-1, 1, 3) >= every_frame * (1 - BOUND_RTOL)).all()


def test_log_std_measures_frame_disagreement(synthetic) -> None:
    _, images = synthetic
    response = calibrate_response(images, SYNTH_TIMES)
    clean = merge_hdr(images, SYNTH_TIMES, response)
    # Lie about one exposure time by a factor 2: frames now disagree by ln 2.
    wrong_times = list(SYNTH_TIMES)
    wrong_times[2] *= 2
    wrong = merge_hdr(images, wrong_times, response)
    assert clean.rms_log_std < 0.1
    assert wrong.rms_log_std > clean.rms_log_std + 0.1


def test_align_mtb_recovers_a_shift(synthetic) -> None:
    rng = np.random.default_rng(11)
    # Smooth random texture: MTB needs structure at its coarse pyramid levels.
    log_texture = ndimage.gaussian_filter(rng.normal(0.0, 1.0, (140, 170)), MTB_TEXTURE_SIGMA)
    texture = np.exp(log_texture / log_texture.std())
    texture = np.repeat(texture[:, :, None], 3, axis=2) * np.array([1.0, 0.9, 0.8])
    dx, dy = 5, -3
    base = texture[10:-10, 10:-10]
    moved = texture[10 - dy : texture.shape[0] - 10 - dy, 10 - dx : texture.shape[1] - 10 - dx]
    times = (0.05, 0.2, 0.8)
    images = [
        synthetic_brackets(base, times[:1], rng, noise=0)[0],
        synthetic_brackets(base, times[1:2], rng, noise=0)[0],
        synthetic_brackets(moved, times[2:], rng, noise=0)[0],
    ]
    alignment = align_mtb(images, reference=1)
    assert alignment.shifts[1].tolist() == [0, 0]
    assert alignment.shifts[0].tolist() == [0, 0]
    assert np.abs(alignment.shifts[2]).tolist() == [abs(dx), abs(dy)]
    expected = synthetic_brackets(base, times[2:], rng, noise=0)[0]
    keep = ~alignment.ignore[2]
    assert keep.sum() == (base.shape[0] - abs(dy)) * (base.shape[1] - abs(dx))
    np.testing.assert_array_equal(alignment.images[2][keep], expected[keep])


def test_detect_registration_border() -> None:
    image = np.full((20, 30, 3), 90, dtype=np.uint8)
    image[:3] = (0, 0, 255)  # fill along the top edge
    image[10:12, 10:12] = (0, 0, 255)  # a blue object inside the picture
    image[15, 0] = (0, 0, 254)  # almost blue: not fill
    border = detect_registration_border(image)
    assert border[:3].all() and border.sum() == 90
    assert detect_registration_border(image, edge_connected=False).sum() == 94


def test_resolve_exposure_times(tmp_path: Path) -> None:
    with_exif = tmp_path / "a.png"
    without = tmp_path / "b.png"
    imageio.write_png(with_exif, np.zeros((2, 2, 3), np.uint8), exposure_time_s=0.5)
    imageio.write_png(without, np.zeros((2, 2, 3), np.uint8))
    times = resolve_exposure_times([with_exif, without], [None, 0.25])
    np.testing.assert_allclose(times, [0.5, 0.25])
    assert resolve_exposure_times([with_exif], [2.0])[0] == 2.0  # the manifest wins
    with pytest.raises(HdrMergeError, match="b.png"):
        resolve_exposure_times([with_exif, without])


def test_plot_response(synthetic, tmp_path: Path) -> None:
    _, images = synthetic
    response = calibrate_response(images, SYNTH_TIMES)
    path = tmp_path / "plots" / "response.png"
    plot_response(response, path)
    assert imageio.image_size(path)[:2] == (400, 600)


# ---- Degenerate stacks -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_stack():
    rng = np.random.default_rng(2)
    radiance = synthetic_radiance(24, 32)
    times = [0.25, 1.0, 4.0]
    images = synthetic_brackets(radiance, times, rng)
    return images, times, calibrate_response(images, times)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda ims, ts: (ims[:1], ts[:1]), "at least two"),
        (lambda ims, ts: (ims, [ts[0], ts[0], ts[2]]), "same exposure time"),
        (lambda ims, ts: (ims, [ts[0], 0.0, ts[2]]), "must be > 0"),
        (lambda ims, ts: (ims, [ts[0], -1.0, ts[2]]), "must be > 0"),
        (lambda ims, ts: (ims, [ts[0], float("nan"), ts[2]]), "must be > 0"),
        (lambda ims, ts: (ims, ts[:2]), "3 images but 2 exposure times"),
        (lambda ims, ts: ([ims[0], ims[1][:-1], ims[2]], ts), "same size"),
        (lambda ims, ts: ([ims[0], ims[1].astype(np.float32), ims[2]], ts), "uint8"),
        (lambda ims, ts: ([np.full_like(im, 255) for im in ims], ts), "all 3 frames are saturated"),
        (lambda ims, ts: ([np.zeros_like(im) for im in ims], ts), "all 3 frames are black"),
    ],
    ids=[
        "one-exposure",
        "duplicate-times",
        "zero-time",
        "negative-time",
        "nan-time",
        "count-mismatch",
        "different-sizes",
        "not-uint8",
        "all-saturated",
        "all-black",
    ],
)
def test_degenerate_stacks_raise(small_stack, change, message) -> None:
    images, times, response = small_stack
    images, times = change(images, times)
    with pytest.raises(HdrMergeError, match=message):
        merge_hdr(images, times, response)
    with pytest.raises(HdrMergeError, match=message):
        calibrate_response(images, times)


def test_bad_arguments_raise(small_stack) -> None:
    images, times, response = small_stack
    with pytest.raises(HdrMergeError, match="ignore mask"):
        merge_hdr(images, times, response, ignore=np.zeros((3, 3), dtype=bool))
    with pytest.raises(HdrMergeError, match="unknown merge method"):
        merge_hdr(images, times, response, method="mertens")
    with pytest.raises(HdrMergeError, match="black_level"):
        merge_hdr(images, times, response, black_level=250)
    with pytest.raises(HdrMergeError, match="masked everywhere"):
        calibrate_response(images, times, ignore=np.ones(images[0].shape[:2], dtype=bool))
    with pytest.raises(HdrMergeError, match="N \\(P - 1\\) > 255"):
        calibrate_response(images[:2], times[:2], samples=100)
    with pytest.raises(HdrMergeError, match="non-positive"):
        CameraResponse(np.zeros((256, 3)), 0.0, "debevec", 1)
    assert issubclass(HdrMergeError, ValueError)


# ---- Real stacks -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def memorial(shared_data: Path):
    folder = shared_data / "hdr_brackets" / "memorial_debevec"
    images, times = read_image_list(folder)
    ignore = np.stack([detect_registration_border(im) for im in images])
    return images, times, ignore, imageio.read_image(folder / "memorial.hdr")


def test_memorial_black_level_is_the_film_floor(memorial) -> None:
    images, times, ignore, _ = memorial
    # The scans' shortest exposures read 12 (R), 16 (G), 15 (B) at their low end.
    assert estimate_black_level(images, times, ignore).tolist() == [17, 21, 20]
    assert ignore.any(axis=(1, 2)).sum() == 15  # memorial0065.png has no blue border


@pytest.mark.parametrize("method", ["debevec", "robertson"])
def test_memorial_agrees_with_debevecs_radiance_map(memorial, method, record_property) -> None:
    images, times, ignore, reference = memorial
    response = calibrate_response(images, times, method=method, ignore=ignore)
    result = merge_hdr(images, times, response, method=method, ignore=ignore)
    assert result.radiance.shape == reference.shape
    assert np.isfinite(result.radiance).all()
    # Compare where every channel had a well-exposed frame and memorial.hdr is non-zero.
    mask = result.valid & ~result.saturated & ~result.black & (reference @ LUMA > 0)
    assert mask.mean() > 0.99
    corr, rel = agreement(result.radiance, reference, mask)
    record_property(f"memorial_{method}_log_luminance_corr", corr)
    record_property(f"memorial_{method}_median_rel", rel)
    record_property(f"memorial_{method}_residual_log_rms", response.residual_log_rms)
    assert corr >= MEMORIAL_MIN_CORR
    if method == "debevec":
        assert rel < MEMORIAL_MAX_MEDIAN_REL
        assert response.monotonic()


def test_taipei_stack_merges(shared_data: Path, record_property) -> None:
    images, times = read_image_list(shared_data / "hdr_brackets" / "taipei_ssarcandy")
    assert len(images) == 10
    response = calibrate_response(images, times)
    assert response.monotonic()
    assert (np.diff(response.curve[5:251], axis=0) > 0).all()
    result = merge_hdr(images, times, response)
    assert np.isfinite(result.radiance).all() and result.radiance.min() >= 0
    assert result.valid.mean() > 0.99
    record_property("taipei_residual_log_rms", response.residual_log_rms)
    record_property("taipei_saturated", result.n_saturated)
    record_property("taipei_black", result.n_black)


def test_example_room_brackets_match_the_rendered_radiance(example_room: Path, record_property):
    bundle = example_room / "bundle"
    view = json.loads((bundle / "scene.json").read_text())["views"][0]
    files = [bundle / e["file"] for e in view["exposures"]]
    times = resolve_exposure_times(files, [e.get("exposure_time") for e in view["exposures"]])
    images = [imageio.read_ldr_u8(f) for f in files]
    truth = imageio.read_image(bundle / view["hdr"])
    response = calibrate_response(images, times)
    result = merge_hdr(images, times, response)
    assert result.valid.all()
    corr, rel = agreement(result.radiance, truth, result.valid)
    ratio = result.radiance / truth
    rel_rgb = float(np.median(np.abs(ratio / np.median(ratio) - 1)))
    record_property("room_log_luminance_corr", corr)
    record_property("room_median_rel_luminance", rel)
    record_property("room_median_rel_rgb", rel_rgb)
    assert corr >= ROOM_MIN_CORR
    assert rel < ROOM_MAX_MEDIAN_REL
    assert rel_rgb < ROOM_MAX_MEDIAN_REL
