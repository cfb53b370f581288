"""Tests of stages.imageio: reading, writing, header checks, metadata and previews."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from relight.core import imageio
from relight.core.imageio import ImageReadError, ImageWriteError

MEMORIAL = Path("hdr_brackets") / "memorial_debevec"
SRGB_TOL = 1  # code values: rounding of the closed-form sRGB value


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def _black_png(path: Path, width: int, height: int, data_rows: int | None = None) -> None:
    """A valid RGB8 PNG of zeros, compressed row by row (a 5000 x 5000 one is ~75 kB);
    with ``data_rows`` only that many rows of data follow the header (a lying header)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    compressor = zlib.compressobj(9)
    row = bytes(1 + 3 * width)  # filter byte 0, then the pixels
    idat = b"".join(compressor.compress(row) for _ in range(data_rows or height))
    idat += compressor.flush()
    data = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat)
    path.write_bytes(data + _png_chunk(b"IEND", b""))


# ---- Radiance .hdr with a VIEW= line (Debevec's memorial.hdr) --------------------------------


def test_memorial_hdr_reads_as_linear_float(shared_data: Path) -> None:
    path = shared_data / MEMORIAL / "memorial.hdr"
    assert not path.read_bytes().startswith(b"#?"), "the trap: VIEW= comes before #?RADIANCE"
    radiance = imageio.read_image(path)
    assert radiance.shape == (768, 512, 3)
    assert radiance.dtype == np.float32
    assert np.isfinite(radiance).all() and radiance.min() >= 0
    # An HDR map: far more than the 8-bit range between its bright and dark parts.
    lo, hi = np.percentile(radiance.mean(axis=2), [1, 99.9])
    assert hi / max(lo, 1e-6) > 1000
    assert imageio.image_size(path) == (768, 512, 3, "float")


def test_radiance_header_rewrite_keeps_pixels(shared_data: Path, tmp_path: Path) -> None:
    original = (shared_data / MEMORIAL / "memorial.hdr").read_bytes()
    fixed = imageio.radiance_header_fixed(original)
    assert fixed is not None
    assert fixed.startswith(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 768 +X 512\n")
    assert b"VIEW=" not in fixed[:200]
    assert fixed.endswith(original[-4096:])
    assert imageio.radiance_header_fixed(b"\x89PNG\r\n\x1a\n\n\nnot radiance") is None


def test_radiance_file_openimageio_refuses_is_read_after_rewrite(
    shared_data: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """OIIO 3.2 gives up on a header with many lines before FORMAT (here 200 VIEW= lines
    before #?RADIANCE); read_image must still read it, equal to memorial.hdr."""
    original_path = shared_data / MEMORIAL / "memorial.hdr"
    original = original_path.read_bytes()
    crowded = b"VIEW= -vtv\n" * 200 + original[original.index(b"#?RADIANCE") :]
    path = tmp_path / "crowded.hdr"
    path.write_bytes(crowded)
    fixed_only = tmp_path / "fixed.hdr"
    fixed_only.write_bytes(imageio.radiance_header_fixed(crowded))
    with caplog.at_level("INFO", logger="relight.core.imageio"):
        crowded_pixels = imageio.read_image(path)
    assert "rewriting its Radiance header" in caplog.text, "the fallback path was not taken"
    np.testing.assert_array_equal(crowded_pixels, imageio.read_image(original_path))
    np.testing.assert_array_equal(imageio.read_image(fixed_only), crowded_pixels)


# ---- LDR code values without colour conversion ----------------------------------------------


def test_png_code_values_are_raw(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    codes = rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    path = tmp_path / "codes.png"
    imageio.write_png(path, codes)
    np.testing.assert_array_equal(imageio.read_ldr_u8(path), codes)
    as_float = imageio.read_image(path)
    assert as_float.dtype == np.float32
    np.testing.assert_allclose(as_float, codes / 255.0, atol=1e-7)


def test_16_bit_png(tmp_path: Path) -> None:
    values = np.array([[[0, 1000, 25700], [65535, 32768, 257]]], dtype=">u2")  # (1, 2, 3)
    ihdr = struct.pack(">IIBBBBB", 2, 1, 16, 2, 0, 0, 0)  # 2 x 1, 16-bit RGB
    raw = b"\x00" + values.tobytes()  # filter byte 0, big-endian samples
    path = tmp_path / "deep.png"
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(raw))
        + _png_chunk(b"IEND", b"")
    )
    assert imageio.image_size(path) == (1, 2, 3, "uint16")
    np.testing.assert_allclose(imageio.read_image(path), values / 65535.0, atol=1e-7)
    np.testing.assert_array_equal(imageio.read_ldr_u8(path), np.round(values / 257.0))


def test_rgba_png_alpha_is_not_premultiplied(tmp_path: Path) -> None:
    rgba = np.array([[[200, 100, 50, 128], [10, 20, 30, 255]]], dtype=np.uint8)
    path = tmp_path / "rgba.png"
    imageio.write_png(path, rgba)
    back = imageio.read_image(path)
    np.testing.assert_allclose(back * 255.0, rgba, atol=1e-4)
    np.testing.assert_array_equal(imageio.read_ldr_u8(path), rgba[:, :, :3])


def test_grey_png_to_rgb(tmp_path: Path) -> None:
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    path = tmp_path / "grey.png"
    imageio.write_png(path, grey)
    assert imageio.read_image(path).shape == (3, 4, 1)
    rgb = imageio.read_image(path, rgb=True)
    assert rgb.shape == (3, 4, 3)
    np.testing.assert_array_equal(rgb[:, :, 0], rgb[:, :, 2])


def test_float_png_is_rounded_and_range_checked(tmp_path: Path) -> None:
    path = tmp_path / "f.png"
    imageio.write_png(path, np.array([[[0.0, 0.5, 1.0]]], dtype=np.float32))
    np.testing.assert_array_equal(imageio.read_ldr_u8(path), [[[0, 128, 255]]])
    with pytest.raises(ImageWriteError, match=r"\[0, 1\]"):
        imageio.write_png(path, np.full((2, 2, 3), 1.5, dtype=np.float32))
    with pytest.raises(ImageWriteError, match="non-finite"):
        imageio.write_png(path, np.full((2, 2, 3), np.nan, dtype=np.float32))
    with pytest.raises(ImageWriteError, match="shape|must be"):
        imageio.write_png(path, np.zeros((2, 2, 5), dtype=np.uint8))


# ---- EXR ------------------------------------------------------------------------------------


def test_exr_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    radiance = np.exp(rng.normal(0.0, 3.0, size=(9, 11, 3))).astype(np.float32)
    path = tmp_path / "sub" / "r.exr"
    imageio.write_exr(path, radiance)
    np.testing.assert_array_equal(imageio.read_image(path), radiance)
    assert not list(path.parent.glob(".r-*")), "temporary file left behind"
    half_path = tmp_path / "h.exr"
    imageio.write_exr(half_path, radiance, half=True)
    assert imageio.image_size(half_path).dtype == "half"
    np.testing.assert_allclose(imageio.read_image(half_path), radiance, rtol=1e-3)


def test_exr_rejects_nan_and_ints(tmp_path: Path) -> None:
    bad = np.ones((4, 4, 3), dtype=np.float32)
    bad[1, 2, 0] = np.inf
    with pytest.raises(ImageWriteError, match="non-finite"):
        imageio.write_exr(tmp_path / "bad.exr", bad)
    with pytest.raises(ImageWriteError, match="float"):
        imageio.write_exr(tmp_path / "int.exr", np.ones((4, 4, 3), dtype=np.uint8))
    assert not (tmp_path / "bad.exr").exists()


def test_example_room_exr(example_room: Path) -> None:
    radiance = imageio.read_image(example_room / "bundle" / "photos" / "view0.exr")
    assert radiance.shape == (240, 320, 3)
    assert np.isfinite(radiance).all() and radiance.min() > 0


# ---- Headers, decompression bombs, bad files -----------------------------------------------


def test_decompression_bomb_is_refused_from_the_header(tmp_path: Path) -> None:
    # 25 megapixels (75 MB decoded) from a ~75 kB file: refused before decoding.
    path = tmp_path / "bomb.png"
    _black_png(path, 5000, 5000)
    assert path.stat().st_size < 200_000
    assert imageio.image_size(path) == (5000, 5000, 3, "uint8")
    with pytest.raises(ImageReadError, match="bomb") as excinfo:
        imageio.read_image(path, max_pixels=10_000_000)
    assert str(path) in str(excinfo.value)
    with pytest.raises(ImageReadError, match="bomb"):
        imageio.read_ldr_u8(path, max_pixels=10_000_000)


def test_lying_header_is_refused(tmp_path: Path) -> None:
    # A header claiming 60000 x 60000 over a few bytes of data (OIIO itself refuses this one).
    path = tmp_path / "liar.png"
    _black_png(path, 60000, 60000, data_rows=1)
    with pytest.raises(ImageReadError) as excinfo:
        imageio.read_image(path)
    assert str(path) in str(excinfo.value)


def test_max_pixels_limit(tmp_path: Path) -> None:
    path = tmp_path / "small.png"
    imageio.write_png(path, np.zeros((10, 20, 3), dtype=np.uint8))
    assert imageio.read_image(path, max_pixels=200).shape == (10, 20, 3)
    with pytest.raises(ImageReadError, match="199"):
        imageio.read_image(path, max_pixels=199)


def test_bad_files_name_the_file(tmp_path: Path, shared_data: Path) -> None:
    missing = tmp_path / "missing.png"
    with pytest.raises(ImageReadError, match="no such file") as excinfo:
        imageio.read_image(missing)
    assert str(missing) in str(excinfo.value)
    text = tmp_path / "text.png"
    text.write_text("hello")
    with pytest.raises(ImageReadError, match="cannot open"):
        imageio.read_image(text)
    data = (shared_data / MEMORIAL / "memorial0061.png").read_bytes()
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError, match="truncated") as excinfo:
        imageio.read_image(truncated)
    assert str(truncated) in str(excinfo.value)
    assert issubclass(ImageReadError, ValueError)


def test_ldr_reader_refuses_float_files(tmp_path: Path) -> None:
    path = tmp_path / "hdr.exr"
    imageio.write_exr(path, np.ones((2, 2, 3), dtype=np.float32))
    with pytest.raises(ImageReadError, match="already HDR"):
        imageio.read_ldr_u8(path)


# ---- Metadata ------------------------------------------------------------------------------


def test_exposure_time_from_metadata(tmp_path: Path, example_room: Path) -> None:
    path = tmp_path / "bracket.png"
    imageio.write_png(path, np.zeros((4, 4, 3), dtype=np.uint8), exposure_time_s=1 / 250)
    assert imageio.exposure_time_from_metadata(path) == pytest.approx(1 / 250, rel=1e-6)
    no_exif = example_room / "bundle" / "photos" / "view0_bracket0.png"
    assert imageio.exposure_time_from_metadata(no_exif) is None
    with pytest.raises(ImageWriteError, match="not positive"):
        imageio.write_png(path, np.zeros((4, 4, 3), dtype=np.uint8), exposure_time_s=0.0)


# ---- Preview -------------------------------------------------------------------------------


def _srgb_code(linear: float) -> int:
    """IEC 61966-2-1 sRGB encoding of a linear value in [0, 1], as an 8-bit code."""
    v = 12.92 * linear if linear <= 0.0031308 else 1.055 * linear ** (1 / 2.4) - 0.055
    return round(255 * v)


def test_tonemap_preview_closed_form() -> None:
    # A uniform grey image: auto exposure maps it to the key 0.18, Reinhard gives
    # 0.18 / 1.18, then sRGB.
    grey = np.full((4, 5, 3), 7.3, dtype=np.float32)
    preview = imageio.tonemap_preview(grey)
    assert preview.dtype == np.uint8 and preview.shape == (4, 5, 3)
    expected = _srgb_code(imageio.REINHARD_KEY / (1 + imageio.REINHARD_KEY))
    assert np.abs(preview.astype(int) - expected).max() <= SRGB_TOL
    # Fixed exposure: luminance 1 -> 1/2.
    ones = np.ones((2, 2, 3), dtype=np.float32)
    assert abs(int(imageio.tonemap_preview(ones, exposure=1.0)[0, 0, 0]) - _srgb_code(0.5)) <= 1


def test_tonemap_preview_is_monotonic_and_checks_input() -> None:
    ramp = np.geomspace(1e-3, 1e4, 64, dtype=np.float32)[None, :, None].repeat(3, axis=2)
    preview = imageio.tonemap_preview(ramp, exposure=1.0)[0, :, 1].astype(int)
    assert (np.diff(preview) >= 0).all() and preview[-1] == 255 and preview[0] < 5
    with pytest.raises(ValueError, match="non-finite"):
        imageio.tonemap_preview(np.full((2, 2, 3), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="H, W, 3"):
        imageio.tonemap_preview(np.ones((2, 2), dtype=np.float32))
