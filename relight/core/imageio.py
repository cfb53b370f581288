"""Image files in and out, over OpenImageIO: the only module of the project that imports it.

The relighting pipeline (Grosch, Müller, Kresse 2003, "Consistent interactive augmentation of
live camera images with correct near-field illumination") works on *linear* radiance: an HDR
photograph (OpenEXR, Radiance ``.hdr``, float TIFF) or one merged from LDR exposure brackets
(:mod:`relight.capture.radiance_map`). This module reads and writes those files and nothing else:

=============================  ===========================================================
function                       what it does
=============================  ===========================================================
:func:`read_image`             any image as float32 (H, W, C); float files are linear
                               radiance as stored, 8/16-bit files are their raw code values
                               scaled to [0, 1] -- **no colour conversion** (an LDR bracket
                               is camera-response encoded; only the HDR merge may decode it)
:func:`read_ldr_u8`            an 8-bit bracket as uint8 (H, W, 3) RGB, for the HDR merge
:func:`image_size`             width, height, channels from the header only (cheap; used to
                               reject decompression bombs before any pixel is decoded)
:func:`exposure_time_from_metadata`  EXIF exposure time (OIIO attribute ``ExposureTime``), s
:func:`write_exr`              linear float RGB(A) to OpenEXR (atomic: temp file + rename)
:func:`write_png`              uint8, or float in [0, 1], to 8-bit PNG (atomic)
:func:`tonemap_preview`        linear RGB -> uint8 sRGB preview (global Reinhard operator)
=============================  ===========================================================

Decisions worth knowing:

- Every reader checks the header against ``max_pixels`` (default :data:`DEFAULT_MAX_PIXELS`)
  before decoding, so a 60000 x 60000 PNG of a few kB is refused without allocating 10 GB.
- PNG alpha is read and written *unassociated* (OIIO's hint ``oiio:UnassociatedAlpha``):
  by default OIIO premultiplies RGB by alpha on read, which would change the raw code values.
- Radiance ``.hdr`` files may carry lines (``VIEW=``, comments) before their ``#?RADIANCE``
  magic line, as Debevec's ``memorial.hdr`` does. OIIO 3.2 reads that one, but refuses a
  header with many lines before ``FORMAT=``; whenever OIIO refuses a Radiance file, its
  header is rewritten to the magic line plus the decoding variables, into a temporary file,
  and read again (:func:`radiance_header_fixed`). ``EXPOSURE=`` values are *not* divided
  out: HDR photographs are in relative units anyway.
- Errors are :class:`ImageReadError` / :class:`ImageWriteError` (``ValueError`` subclasses)
  whose message names the file and the likely cause.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np
import OpenImageIO as oiio

log = logging.getLogger(__name__)

DEFAULT_MAX_PIXELS = 120_000_000
"""Largest width x height any reader decodes unless told otherwise (a 120-megapixel photo)."""

REINHARD_KEY = 0.18
"""Middle-grey key of the preview operator: the log-average luminance is mapped to this."""

_RADIANCE_MAGICS = (b"#?RADIANCE", b"#?RGBE")
_RADIANCE_SUFFIXES = {".hdr", ".pic", ".rgbe", ".xyze"}
_RADIANCE_KEPT_VARIABLES = (
    b"FORMAT=",
    b"EXPOSURE=",
    b"COLORCORR=",
    b"PRIMARIES=",
    b"PIXASPECT=",
    b"GAMMA=",
)
_HEADER_SCAN_BYTES = 65536
"""How far into a Radiance file to look for the end of its header."""

# Rec. 709 / sRGB primaries luminance weights (linear RGB -> Y).
_LUMA_709 = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


class ImageReadError(ValueError):
    """An image file could not be read: missing, not an image, truncated, too large, or of a
    layout this project does not accept. The message names the file."""


class ImageWriteError(ValueError):
    """An image could not be written: bad array (shape, dtype, range, NaN) or I/O failure."""


class ImageSize(NamedTuple):
    """What an image header says, without decoding pixels."""

    height: int
    """rows, pixels"""
    width: int
    """columns, pixels"""
    channels: int
    """number of channels (3 for RGB, 4 for RGBA, 1 for grey)"""
    dtype: str
    """storage type of the file's pixels as OIIO names it (``uint8``, ``uint16``, ``half``,
    ``float``)"""

    @property
    def pixels(self) -> int:
        return self.height * self.width


# --------------------------------------------------------------------------------------------
# Reading


def _read_config() -> oiio.ImageSpec:
    """Open-time hints: keep PNG/TIFF alpha unassociated so RGB code values stay raw."""
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    return config


def radiance_header_fixed(data: bytes) -> bytes | None:
    """Rewrite a Radiance RGBE file's header into the plainest form readers accept.

    The header becomes the ``#?RADIANCE`` magic line followed only by the header variables
    that change how pixels decode (``FORMAT``, ``EXPOSURE``, ``COLORCORR``, ``PRIMARIES``,
    ``PIXASPECT``, ``GAMMA``), in their original order; ``VIEW=`` lines, comments and the
    commands that made the file are dropped. Files such as Debevec's ``memorial.hdr`` start
    with a ``VIEW=`` line before the magic, which some readers refuse; OIIO refuses headers
    with many lines before ``FORMAT``. The resolution line and pixel data are untouched.

    Parameters
    ----------
    data : bytes
        The whole file.

    Returns
    -------
    bytes or None
        The rewritten file, or ``None`` when ``data`` is not a Radiance file (no magic line
        or ``FORMAT=`` line in a header that ends with a blank line).
    """
    head = data[:_HEADER_SCAN_BYTES]
    end = head.find(b"\n\n")
    if end < 0:
        return None
    lines = [line.rstrip(b"\r") for line in head[:end].split(b"\n")]
    is_radiance = any(
        line.strip().startswith(_RADIANCE_MAGICS) or line.startswith(b"FORMAT=") for line in lines
    )
    if not is_radiance:
        return None
    kept = [line for line in lines if line.startswith(_RADIANCE_KEPT_VARIABLES)]
    return b"\n".join([_RADIANCE_MAGICS[0], *kept]) + data[end:]


def _open_input(path: Path) -> tuple[oiio.ImageInput, Path | None]:
    """Open ``path`` for reading; returns the input and a temporary file to delete after use
    (when a Radiance header had to be rewritten). Raises :class:`ImageReadError`."""
    if not path.is_file():
        raise ImageReadError(f"{path}: no such file")
    inp = oiio.ImageInput.open(str(path), _read_config())
    if inp is not None:
        return inp, None
    first_error = oiio.geterror() or "unknown OpenImageIO error"
    if path.suffix.lower() in _RADIANCE_SUFFIXES:
        # Retry a Radiance file whose magic line is not first (e.g. a leading VIEW= line).
        fixed = radiance_header_fixed(path.read_bytes())
        if fixed is not None:
            fd, tmp_name = tempfile.mkstemp(suffix=".hdr", prefix="relight-rgbe-")
            with os.fdopen(fd, "wb") as tmp:
                tmp.write(fixed)
            tmp_path = Path(tmp_name)
            inp = oiio.ImageInput.open(str(tmp_path), _read_config())
            if inp is not None:
                log.info("%s: read after rewriting its Radiance header", path)
                return inp, tmp_path
            tmp_path.unlink(missing_ok=True)
            first_error += f"; also after rewriting the Radiance header: {oiio.geterror()}"
    raise ImageReadError(f"{path}: cannot open as an image ({first_error})")


def _check_spec(path: Path, spec: oiio.ImageSpec, max_pixels: int | None) -> ImageSize:
    size = ImageSize(int(spec.height), int(spec.width), int(spec.nchannels), str(spec.format))
    if size.width <= 0 or size.height <= 0 or size.channels <= 0:
        raise ImageReadError(f"{path}: header gives an empty image ({size})")
    if spec.deep:
        raise ImageReadError(f"{path}: deep images are not supported")
    if max_pixels is not None and size.pixels > max_pixels:
        raise ImageReadError(
            f"{path}: header says {size.width} x {size.height} = {size.pixels} pixels, more "
            f"than the limit of {max_pixels} (a decompression bomb, or raise max_pixels)"
        )
    window = (spec.x, spec.y, spec.width, spec.height)
    display = (spec.full_x, spec.full_y, spec.full_width, spec.full_height)
    if window != display:
        raise ImageReadError(
            f"{path}: data window {window} differs from display window {display}; "
            "crop or pad the image so that pixels map one-to-one to the camera"
        )
    return size


def image_size(path: str | os.PathLike[str]) -> ImageSize:
    """Read only the header of an image file.

    Returns
    -------
    ImageSize
        ``(height, width, channels, dtype)``; no pixel is decoded.
    """
    path = Path(path)
    inp, tmp = _open_input(path)
    try:
        return _check_spec(path, inp.spec(), max_pixels=None)
    finally:
        inp.close()
        if tmp is not None:
            tmp.unlink(missing_ok=True)


def _read_pixels(path: Path, max_pixels: int | None, as_type: str | None) -> tuple[np.ndarray, str]:
    """Decode the first subimage after checking its header. ``as_type`` None = file's type."""
    inp, tmp = _open_input(path)
    try:
        spec = inp.spec()
        size = _check_spec(path, spec, max_pixels)
        pixels = inp.read_image(format=as_type if as_type is not None else spec.format)
        if pixels is None:
            raise ImageReadError(
                f"{path}: decoding failed, the file is probably truncated or corrupt "
                f"({inp.geterror() or oiio.geterror()})"
            )
    finally:
        inp.close()
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.shape != (size.height, size.width, size.channels):
        raise ImageReadError(f"{path}: decoded shape {pixels.shape} does not match its header")
    return pixels, size.dtype


def _to_rgb(path: Path, pixels: np.ndarray) -> np.ndarray:
    """(H, W, C) -> (H, W, 3): grey is replicated, alpha (4th / 2nd channel) dropped."""
    channels = pixels.shape[2]
    if channels in (1, 2):
        return np.repeat(pixels[:, :, :1], 3, axis=2)
    if channels >= 3:
        if channels > 4:
            log.warning("%s: %d channels, keeping the first three as RGB", path, channels)
        return np.ascontiguousarray(pixels[:, :, :3])
    raise ImageReadError(f"{path}: {channels} channels")  # pragma: no cover - guarded above


def read_image(
    path: str | os.PathLike[str],
    *,
    max_pixels: int | None = DEFAULT_MAX_PIXELS,
    rgb: bool = False,
) -> np.ndarray:
    """Read an image as float32, checking its header against ``max_pixels`` first.

    Parameters
    ----------
    path : path of an image file OIIO can read (EXR, HDR, TIFF, PNG, JPEG, ...).
    max_pixels : refuse files whose header claims more than this many pixels (None: no limit).
    rgb : if True return exactly 3 channels (grey replicated, alpha dropped).

    Returns
    -------
    float32 array (H, W, C)
        Float files (EXR, HDR, float TIFF): the stored values, linear radiance in the file's
        units. Integer files: raw code values / (2**bits - 1), in [0, 1], without any colour
        conversion (sRGB or camera response is *not* undone).

    Raises
    ------
    ImageReadError
        Missing, unreadable, truncated, too large, or non-finite float pixels.
    """
    path = Path(path)
    pixels, dtype = _read_pixels(path, max_pixels, "float")
    pixels = pixels.astype(np.float32, copy=False)
    if dtype in ("half", "float", "double") and not np.isfinite(pixels).all():
        bad = int((~np.isfinite(pixels)).sum())
        raise ImageReadError(f"{path}: {bad} non-finite (NaN/inf) values in a float image")
    return _to_rgb(path, pixels) if rgb else pixels


def read_ldr_u8(
    path: str | os.PathLike[str], *, max_pixels: int | None = DEFAULT_MAX_PIXELS
) -> np.ndarray:
    """Read an LDR exposure bracket as its raw 8-bit RGB code values, for the HDR merge.

    16-bit files are reduced to 8 bits by rounding ``v / 257`` (the merge's response curve
    has 256 entries). Float files are refused: they are already HDR.

    Returns
    -------
    uint8 array (H, W, 3), camera-response encoded RGB code values
    """
    path = Path(path)
    pixels, dtype = _read_pixels(path, max_pixels, None)
    if dtype == "uint8":
        out = pixels
    elif dtype == "uint16":
        log.info("%s: 16-bit bracket reduced to 8 bits for the HDR merge", path)
        out = np.round(pixels.astype(np.float32) / 257.0).astype(np.uint8)
    else:
        raise ImageReadError(
            f"{path}: pixel type {dtype}; an exposure bracket must be an 8- or 16-bit image "
            "(a float image is already HDR: give it as the view's 'hdr')"
        )
    return _to_rgb(path, np.asarray(out, dtype=np.uint8))


def exposure_time_from_metadata(path: str | os.PathLike[str]) -> float | None:
    """The exposure time recorded in the file's metadata (EXIF ``ExposureTime``), seconds.

    Returns
    -------
    float or None
        None when the file carries no exposure time.

    Raises
    ------
    ImageReadError
        The file cannot be opened, or its recorded time is not a positive finite number.
    """
    path = Path(path)
    inp, tmp = _open_input(path)
    try:
        value = inp.spec().getattribute("ExposureTime")
    finally:
        inp.close()
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    if value is None:
        return None
    try:
        seconds = float(value)
    except (TypeError, ValueError) as exc:
        raise ImageReadError(f"{path}: EXIF ExposureTime {value!r} is not a number") from exc
    if not math.isfinite(seconds) or seconds <= 0:
        raise ImageReadError(f"{path}: EXIF ExposureTime {seconds} s is not positive")
    return seconds


# --------------------------------------------------------------------------------------------
# Writing


def _write(path: Path, pixels: np.ndarray, type_name: str, attributes: dict) -> None:
    """Write ``pixels`` (H, W, C) to ``path`` through a temporary file in the same directory,
    renamed into place only when complete (a crash never leaves a half-written image)."""
    height, width, channels = pixels.shape
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(suffix=path.suffix, prefix=f".{path.stem}-", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise ImageWriteError(f"{path}: no writer for this extension ({oiio.geterror()})")
        spec = oiio.ImageSpec(width, height, channels, type_name)
        if channels == 4:
            spec.channelnames = ("R", "G", "B", "A")
            spec.alpha_channel = 3
        spec.attribute("oiio:UnassociatedAlpha", 1)
        for key, value in attributes.items():
            spec.attribute(key, value)
        if not out.open(str(tmp), spec):
            raise ImageWriteError(f"{path}: cannot open for writing ({out.geterror()})")
        ok = out.write_image(np.ascontiguousarray(pixels))
        error = out.geterror()
        out.close()
        if not ok:
            raise ImageWriteError(f"{path}: write failed ({error})")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _as_hwc(path: Path, image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4) or min(image.shape[:2]) < 1:
        raise ImageWriteError(
            f"{path}: image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {image.shape}"
        )
    return image


def write_exr(path: str | os.PathLike[str], rgb: np.ndarray, *, half: bool = False) -> None:
    """Write linear radiance to OpenEXR (zip compression).

    Parameters
    ----------
    rgb : float array (H, W, 3) (or (H, W), (H, W, 1), (H, W, 4)), linear, finite
    half : store 16-bit half floats instead of 32-bit floats

    Raises
    ------
    ImageWriteError
        Wrong shape, non-finite values, or an I/O failure.
    """
    path = Path(path)
    image = _as_hwc(path, rgb)
    if not np.issubdtype(image.dtype, np.floating):
        raise ImageWriteError(f"{path}: EXR data must be float, got {image.dtype}")
    image = image.astype(np.float32, copy=False)
    if not np.isfinite(image).all():
        raise ImageWriteError(f"{path}: {int((~np.isfinite(image)).sum())} non-finite values")
    if half and np.abs(image).max(initial=0.0) > 65504.0:
        raise ImageWriteError(f"{path}: values above 65504 do not fit in half floats")
    _write(path, image, "half" if half else "float", {"compression": "zip"})


def write_png(
    path: str | os.PathLike[str],
    image: np.ndarray,
    *,
    exposure_time_s: float | None = None,
) -> None:
    """Write an 8-bit PNG.

    Parameters
    ----------
    image : uint8 array, or float array in [0, 1] (rounded to code values ``round(255 x)``);
        shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) (alpha unassociated, stored as is)
    exposure_time_s : if given, recorded as EXIF ``ExposureTime`` (for synthetic brackets)

    Raises
    ------
    ImageWriteError
        Wrong shape or dtype, float values outside [0, 1] or NaN, or an I/O failure.
    """
    path = Path(path)
    pixels = _as_hwc(path, image)
    if pixels.dtype != np.uint8:
        if not np.issubdtype(pixels.dtype, np.floating):
            raise ImageWriteError(f"{path}: PNG data must be uint8 or float, got {pixels.dtype}")
        if not np.isfinite(pixels).all():
            raise ImageWriteError(f"{path}: non-finite values in a float image")
        lo, hi = float(pixels.min()), float(pixels.max())
        if lo < 0.0 or hi > 1.0:
            raise ImageWriteError(f"{path}: float values must be in [0, 1], got [{lo}, {hi}]")
        pixels = np.round(pixels * 255.0).astype(np.uint8)
    attributes: dict = {}
    if exposure_time_s is not None:
        if not (math.isfinite(exposure_time_s) and exposure_time_s > 0):
            raise ImageWriteError(f"{path}: exposure time {exposure_time_s} s is not positive")
        attributes["ExposureTime"] = float(exposure_time_s)
    _write(path, pixels, "uint8", attributes)


# --------------------------------------------------------------------------------------------
# Preview


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1) on values clipped to [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def tonemap_preview(rgb: np.ndarray, exposure: float | None = None) -> np.ndarray:
    """Tone-map linear RGB to an 8-bit sRGB preview with Reinhard's global operator.

    With luminance ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` of ``x = exposure * rgb``, each
    pixel is scaled by ``Yd / Y`` with ``Yd = Y / (1 + Y)`` (Reinhard et al. 2002, eq. 3),
    clipped to [0, 1] and sRGB-encoded. Negative inputs are clipped to 0.

    Parameters
    ----------
    rgb : float array (H, W, 3), linear radiance, finite
    exposure : multiplier applied first; None = auto: ``REINHARD_KEY / exp(mean(log(1e-6 +
        Y)))`` (the log-average luminance goes to middle grey 0.18)

    Returns
    -------
    uint8 array (H, W, 3), sRGB encoded
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"tonemap_preview: rgb must be (H, W, 3), got {rgb.shape}")
    if not np.isfinite(rgb).all():
        raise ValueError("tonemap_preview: rgb has non-finite values")
    x = np.maximum(rgb, 0.0)
    luminance = x @ _LUMA_709
    if exposure is None:
        log_average = float(np.exp(np.mean(np.log(1e-6 + luminance, dtype=np.float64))))
        exposure = REINHARD_KEY / log_average
    if not (math.isfinite(exposure) and exposure > 0):
        raise ValueError(f"tonemap_preview: exposure {exposure} is not positive")
    x = x * np.float32(exposure)
    luminance = luminance * np.float32(exposure)
    scale = np.where(luminance > 0, 1.0 / (1.0 + luminance), 0.0).astype(np.float32)
    display = x * scale[:, :, None]
    return np.round(srgb_encode(display) * 255.0).astype(np.uint8)
