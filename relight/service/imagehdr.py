"""Image sizes from file headers alone, so a decompression bomb (a tiny PNG that claims
100 000 x 100 000 pixels) is refused before any decoder allocates for it.

Reads PNG (IHDR), JPEG (SOFn), OpenEXR (every part's ``dataWindow``), Radiance HDR
(resolution line) and TIFF (every IFD's ImageWidth/ImageLength). Pure Python: the service
must not hand hostile bytes to a native decoder just to learn a size.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO


class ImageHeaderError(ValueError):
    """A file whose header is too damaged to read its size."""


def sniff_kind(head: bytes) -> str | None:
    """'png', 'jpeg', 'exr', 'hdr', 'tiff' or None, from the first bytes of a file."""
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if head.startswith(b"\x76\x2f\x31\x01"):
        return "exr"
    if head.startswith((b"#?RADIANCE", b"#?RGBE")) or head.startswith(b"VIEW="):
        return "hdr"
    if head.startswith((b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")):
        return "tiff"
    return None


def _png(f: BinaryIO) -> list[tuple[int, int]]:
    f.seek(8)
    length, kind = struct.unpack(">I4s", f.read(8))
    if kind != b"IHDR" or length < 8:
        raise ImageHeaderError("PNG without an IHDR chunk first")
    width, height = struct.unpack(">II", f.read(8))
    return [(width, height)]


def _jpeg(f: BinaryIO) -> list[tuple[int, int]]:
    f.seek(2)
    for _ in range(10_000):
        byte = f.read(1)
        while byte == b"\xff":
            byte = f.read(1)
        if not byte:
            break
        marker = byte[0]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue
        if marker == 0xD9:
            break
        raw = f.read(2)
        if len(raw) < 2:
            break
        (length,) = struct.unpack(">H", raw)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            data = f.read(5)
            if len(data) < 5:
                break
            height, width = struct.unpack(">HH", data[1:5])
            return [(width, height)]
        f.seek(length - 2, 1)
    raise ImageHeaderError("JPEG without a frame header (SOF)")


def _cstring(f: BinaryIO, limit: int = 256) -> bytes:
    out = bytearray()
    while len(out) <= limit:
        byte = f.read(1)
        if not byte:
            raise ImageHeaderError("EXR header ends inside a name")
        if byte == b"\x00":
            return bytes(out)
        out += byte
    raise ImageHeaderError("EXR header name too long")


def _exr(f: BinaryIO) -> list[tuple[int, int]]:
    f.seek(4)
    (version,) = struct.unpack("<I", f.read(4))
    multipart = bool(version & 0x1000)
    sizes = []
    for _part in range(1024):
        name = _cstring(f)
        if name == b"":  # end of this header
            if not multipart:
                break
            if f.read(1) == b"\x00":  # an empty header ends the list of parts
                break
            f.seek(-1, 1)
            continue
        _cstring(f)
        (size,) = struct.unpack("<i", f.read(4))
        if size < 0 or size > 1 << 24:
            raise ImageHeaderError("EXR attribute with an impossible size")
        value = f.read(size)
        if name == b"dataWindow":
            if len(value) != 16:
                raise ImageHeaderError("EXR dataWindow is not a box2i")
            xmin, ymin, xmax, ymax = struct.unpack("<iiii", value)
            sizes.append((xmax - xmin + 1, ymax - ymin + 1))
    if not sizes:
        raise ImageHeaderError("EXR without a dataWindow")
    return sizes


def _hdr(f: BinaryIO) -> list[tuple[int, int]]:
    f.seek(0)
    for _ in range(200):
        line = f.readline(4096)
        if not line:
            break
        fields = line.split()
        if len(fields) == 4 and fields[0] in (b"-Y", b"+Y", b"-X", b"+X"):
            a, b = int(fields[1]), int(fields[3])
            return [(b, a)] if fields[0].endswith(b"Y") else [(a, b)]
    raise ImageHeaderError("Radiance HDR without a resolution line")


def _tiff(f: BinaryIO) -> list[tuple[int, int]]:
    f.seek(0)
    head = f.read(16)
    order = "<" if head[:2] == b"II" else ">"
    big = struct.unpack(order + "H", head[2:4])[0] == 43
    if big:
        offset = struct.unpack(order + "Q", head[8:16])[0]
    else:
        offset = struct.unpack(order + "I", head[4:8])[0]
    sizes = []
    for _ in range(256):  # IFDs
        if offset == 0:
            break
        f.seek(offset)
        raw = f.read(8 if big else 2)
        if len(raw) < (8 if big else 2):
            raise ImageHeaderError("TIFF IFD offset beyond the end of the file")
        count = struct.unpack(order + ("Q" if big else "H"), raw)[0]
        if count > 4096:
            raise ImageHeaderError("TIFF IFD with too many entries")
        width = height = 0
        entry_size = 20 if big else 12
        entries = f.read(count * entry_size)
        for i in range(count):
            e = entries[i * entry_size : (i + 1) * entry_size]
            if len(e) < entry_size:
                raise ImageHeaderError("TIFF IFD cut short")
            tag, kind = struct.unpack(order + "HH", e[:4])
            value = e[12:20] if big else e[8:12]
            if kind == 3:
                number = struct.unpack(order + "H", value[:2])[0]
            elif kind == 4:
                number = struct.unpack(order + "I", value[:4])[0]
            elif kind == 16:
                number = struct.unpack(order + "Q", value[:8])[0]
            else:
                continue
            if tag == 256:
                width = number
            elif tag == 257:
                height = number
        sizes.append((width, height))
        raw = f.read(8 if big else 4)
        if len(raw) < (8 if big else 4):
            break
        offset = struct.unpack(order + ("Q" if big else "I"), raw)[0]
    if not sizes:
        raise ImageHeaderError("TIFF without an image directory")
    return sizes


_READERS = {"png": _png, "jpeg": _jpeg, "exr": _exr, "hdr": _hdr, "tiff": _tiff}


def image_sizes(path: Path) -> tuple[str, list[tuple[int, int]]] | None:
    """(kind, [(width, height) of every image/part]) for an image file, None otherwise."""
    with open(path, "rb") as f:
        kind = sniff_kind(f.read(16))
        if kind is None:
            return None
        try:
            return kind, _READERS[kind](f)
        except (struct.error, ValueError, OSError) as exc:
            if isinstance(exc, ImageHeaderError):
                raise
            raise ImageHeaderError(f"{kind.upper()} header unreadable ({exc})") from None
