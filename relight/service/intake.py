"""Accepting an uploaded bundle archive: every check that protects the service runs here,
before a job exists, and every rejection is a :class:`~pipeline.bundle.BundleError` whose
problems name the entry, key or file.

Order (cheapest first, nothing decoded before its size is known):

1. the archive kind from its magic bytes (``.zip`` or uncompressed ``.tar``);
2. entry count, file count, sizes and compression ratios, ``..``/absolute names and links
   (``relight.pipeline.bundle`` with the service's limits), before anything is written;
3. the manifest and the files it names (``open_bundle(deep=False)``);
4. image sizes from headers (:mod:`relight.service.imagehdr`), mesh sizes, and mesh references
   that leave the bundle (OBJ ``mtllib``, MTL maps, glTF ``uri``);
5. the stages' own file checks (``open_bundle(deep=True)``), which decode every photograph
   in full (a damaged file is refused here, naming its bundle path, not when a stage reads it),
   in a checker process (``pipeline/checked_bundle.py``: no native library in the API process);
6. the render section's ``place.on`` pixels against its view's image size.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import struct
import tarfile
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from urllib.parse import unquote

from relight.pipeline.bundle import BundleError, BundleLimits, Problem, open_bundle
from relight.pipeline.checked_bundle import open_checked_bundle
from relight.pipeline.manifest import Manifest, PixelPoint
from relight.pipeline.manifest import Render as Placement
from relight.service.imagehdr import ImageHeaderError, image_sizes
from relight.service.settings import Limits

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
_MTL_MAP = re.compile(rb"^\s*(map_\w+|bump|disp|decal|refl|norm)\s+(.+?)\s*$", re.I)


@dataclass
class Accepted:
    """A validated bundle, moved to ``root``."""

    root: Path
    manifest: Manifest
    files: int
    bytes: int
    sha256: str


def bundle_limits(limits: Limits) -> BundleLimits:
    return BundleLimits(
        max_entries=limits.max_zip_entries,
        max_total_bytes=limits.max_unpacked_bytes,
        max_file_bytes=limits.max_unpacked_bytes,
        max_compression_ratio=limits.max_compression_ratio,
        max_json_depth=limits.max_json_depth,
    )


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def archive_kind(path: Path) -> str:
    """'zip' or 'tar' from the magic bytes; BundleError for anything else."""
    with open(path, "rb") as f:
        head = f.read(512)
    if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "zip"
    if len(head) >= 262 and head[257:262] == b"ustar":
        return "tar"
    if head.startswith((b"\x1f\x8b", b"BZh", b"\xfd7zXZ", b"(\xb5/\xfd")):
        why = "a compressed tar; upload a .zip (its entries are checked before unpacking)"
    else:
        why = "not a .zip or .tar archive"
    raise BundleError([Problem("upload", why)])


def _count_files(archive: Path, kind: str, limits: Limits) -> list[Problem]:
    try:
        if kind == "zip":
            with zipfile.ZipFile(archive) as zf:
                files = sum(1 for i in zf.infolist() if not i.is_dir())
        else:
            with tarfile.open(archive, "r:") as tf:
                files = sum(1 for m in tf.getmembers() if not m.isdir())
    except (zipfile.BadZipFile, tarfile.TarError, OSError) as exc:
        return [Problem("upload", f"unreadable {kind} archive ({exc})")]
    if files > limits.max_bundle_files:
        return [Problem("upload", f"{files} files; the limit is {limits.max_bundle_files}")]
    return []


def _escapes(root: Path, base: Path, ref: str) -> str | None:
    """Why a file reference leaves the bundle, or None."""
    if "://" in ref or ref.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", ref):
        return "absolute path or URL"
    if ".." in PurePosixPath(ref.replace("\\", "/")).parts:
        target = (base / ref.replace("\\", "/")).resolve()
        if not target.is_relative_to(root.resolve()):
            return "path leaves the bundle ('..')"
    return None


def _obj_problems(path: Path, root: Path, rel: str, limits: Limits) -> list[Problem]:
    problems = []
    elements = 0
    with open(path, "rb") as f:
        for line in f:
            stripped = line.lstrip()
            if stripped[:2] in (b"v ", b"f "):
                elements += 1
            elif stripped.startswith(b"mtllib"):
                for ref in stripped[6:].decode("utf-8", "replace").split():
                    why = _escapes(root, path.parent, ref)
                    if why:
                        problems.append(Problem(rel, f"mtllib {ref!r}: {why}"))
    if elements > limits.max_mesh_elements:
        problems.append(
            Problem(rel, f"{elements} vertices+faces; the limit is {limits.max_mesh_elements}")
        )
    return problems


def _mtl_problems(path: Path, root: Path, rel: str) -> list[Problem]:
    problems = []
    with open(path, "rb") as f:
        for line in f:
            match = _MTL_MAP.match(line)
            if match:
                ref = match.group(2).decode("utf-8", "replace").split()[-1]
                why = _escapes(root, path.parent, ref)
                if why:
                    problems.append(Problem(rel, f"{match.group(1).decode()} {ref!r}: {why}"))
    return problems


def _gltf_json(path: Path) -> bytes:
    data = path.read_bytes()
    if path.suffix.lower() == ".gltf":
        return data
    if len(data) < 20 or data[:4] != b"glTF":
        raise ValueError("not a glTF binary (bad magic)")
    chunk_length, chunk_type = struct.unpack("<II", data[12:20])
    if chunk_type != 0x4E4F534A or 20 + chunk_length > len(data):
        raise ValueError("glTF binary without a JSON chunk first")
    return data[20 : 20 + chunk_length]


def _gltf_problems(path: Path, root: Path, rel: str, limits: Limits) -> list[Problem]:
    from relight.service.limits import json_depth

    try:
        raw = _gltf_json(path)
        if json_depth(raw) > limits.max_json_depth:
            return [Problem(rel, f"glTF JSON nested deeper than {limits.max_json_depth}")]
        doc = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        return [Problem(rel, f"unreadable glTF ({exc})")]
    if not isinstance(doc, dict):
        return [Problem(rel, "glTF JSON is not an object")]
    problems = []
    for key in ("buffers", "images"):
        items = doc.get(key, [])
        for i, item in enumerate(items if isinstance(items, list) else []):
            uri = item.get("uri") if isinstance(item, dict) else None
            if not isinstance(uri, str) or uri.startswith("data:"):
                continue
            why = _escapes(root, path.parent, unquote(uri))
            if why:
                problems.append(Problem(f"{rel}: {key}[{i}].uri", f"{uri[:80]!r}: {why}"))
    return problems


def _ply_problems(path: Path, rel: str, limits: Limits) -> list[Problem]:
    elements = 0
    with open(path, "rb") as f:
        for _ in range(1000):
            line = f.readline(1024)
            if not line or line.strip() == b"end_header":
                break
            fields = line.split()
            if len(fields) == 3 and fields[0] == b"element" and fields[2].isdigit():
                elements += int(fields[2])
    if elements > limits.max_mesh_elements:
        return [Problem(rel, f"{elements} elements; the limit is {limits.max_mesh_elements}")]
    return []


def mesh_problems(path: Path, root: Path, limits: Limits) -> list[Problem]:
    """Size and out-of-bundle references of one mesh or material file."""
    rel = path.relative_to(root).as_posix()
    suffix = path.suffix.lower()
    if suffix == ".mtl":
        return _mtl_problems(path, root, rel)
    if path.stat().st_size > limits.max_mesh_bytes:
        return [Problem(rel, f"mesh larger than {limits.max_mesh_bytes} bytes")]
    if suffix == ".obj":
        return _obj_problems(path, root, rel, limits)
    if suffix in (".gltf", ".glb"):
        return _gltf_problems(path, root, rel, limits)
    if suffix == ".ply":
        return _ply_problems(path, rel, limits)
    return []


def file_problems(root: Path, limits: Limits) -> list[Problem]:
    """Image pixel counts (from headers) and mesh checks of every file under ``root``."""
    problems: list[Problem] = []
    for path in sorted(root.rglob("*")):
        if path.is_symlink():
            problems.append(Problem(path.relative_to(root).as_posix(), "links are not allowed"))
            continue
        if not path.is_file():
            continue
        rel = path.relative_to(root).as_posix()
        try:
            sized = image_sizes(path)
        except ImageHeaderError as exc:
            problems.append(Problem(rel, str(exc)))
            continue
        if sized is not None:
            kind, sizes = sized
            for width, height in sizes:
                if width <= 0 or height <= 0:
                    problems.append(Problem(rel, f"{kind} of {width}x{height} pixels"))
                elif width * height > limits.max_image_pixels:
                    problems.append(
                        Problem(
                            rel,
                            f"{kind} of {width}x{height} = {width * height} pixels; "
                            f"the limit is {limits.max_image_pixels} (decompression bomb?)",
                        )
                    )
        if path.suffix.lower() in (*MESH_SUFFIXES, ".mtl"):
            problems.extend(mesh_problems(path, root, limits))
    return problems


def view_sizes(manifest: Manifest, root: Path) -> dict[str, tuple[int, int] | None]:
    """Each view's (width, height) from its photograph's header (its HDR, else its first
    bracket); None for a view whose image size cannot be read (the file checks name those)."""
    sizes: dict[str, tuple[int, int] | None] = {}
    for view in manifest.views:
        rel = view.hdr or (view.exposures[0].file if view.exposures else None)
        sizes[view.name] = None
        try:
            sized = image_sizes(root / rel) if rel is not None else None
        except (ImageHeaderError, OSError):
            continue
        if sized is not None and sized[1]:
            sizes[view.name] = sized[1][0]
    return sizes


def place_problems(
    render: Placement, sizes: dict[str, tuple[int, int] | None], where: str = "render"
) -> list[Problem]:
    """Every ``place.on`` pixel outside its view's image (u in [0, width], v in [0, height],
    the upper-left pixel's centre at (0.5, 0.5)), or in a view that does not exist."""
    problems = []
    for i, obj in enumerate(render.objects):
        on = obj.place.on if obj.place is not None else None
        if not isinstance(on, PixelPoint):
            continue
        key = f"{where}.objects[{i}].place.on"
        if on.view not in sizes:
            problems.append(Problem(f"{key}.view", f"unknown view {on.view!r}"))
            continue
        size = sizes[on.view]
        if size is None:
            continue
        width, height = size
        u, v = on.pixel
        if not (0.0 <= u <= width and 0.0 <= v <= height):
            problems.append(
                Problem(
                    f"{key}.pixel",
                    f"({u}, {v}) is outside the {width}x{height} image of view {on.view!r}",
                )
            )
    return problems


def _relative_messages(problems: list[Problem], root: Path) -> list[Problem]:
    """The problems with the bundle folder's absolute path cut from their messages, so a
    message names ``photos/view0.exr``, never where the server keeps it."""
    prefixes = sorted({str(root) + "/", str(root.resolve()) + "/"}, key=len, reverse=True)
    out = []
    for p in problems:
        message = p.message
        for prefix in prefixes:
            message = message.replace(prefix, "")
        out.append(Problem(p.where, message))
    return out


def _deep_checks(root: Path, limits: BundleLimits, plugins: tuple[str, ...]) -> Manifest:
    """The stages' own file checks (which decode every photograph) and the render section's
    ``place.on`` pixels; BundleError naming bundle paths only."""
    try:
        checked = open_checked_bundle(root, limits=limits, plugins=plugins)
    except BundleError as exc:
        raise BundleError(_relative_messages(exc.problems, root)) from None
    if checked.manifest.render is not None:
        views = view_sizes(checked.manifest, root)
        problems = place_problems(checked.manifest.render, views)
        if problems:
            raise BundleError(problems)
    return checked.manifest


def _renamed(problem: Problem, internal: str) -> Problem:
    where = problem.where
    if where == internal:
        where = "upload"
    elif where.startswith(internal + ":"):
        where = where[len(internal) + 1 :]
    return Problem(where, problem.message)


def accept_archive(archive: Path, dest: Path, limits: Limits, plugins: tuple[str, ...]) -> Accepted:
    """Validate an uploaded archive and move the bundle it holds to ``dest``.

    ``archive`` is left in place (the caller removes it). Raises BundleError."""
    kind = archive_kind(archive)
    named = archive.with_name(archive.name + "." + kind)
    archive.rename(named)
    try:
        problems = _count_files(named, kind, limits)
        if problems:
            raise BundleError(problems)
        sha = sha256_of(named)
        blimits = bundle_limits(limits)
        try:
            bundle = open_bundle(named, limits=blimits, deep=False, plugins=plugins)
        except BundleError as exc:  # name the upload, not the server's spool file
            raise BundleError([_renamed(p, named.name) for p in exc.problems]) from None
        except (zipfile.BadZipFile, zlib.error, EOFError, tarfile.TarError) as exc:
            raise BundleError([Problem("upload", f"archive damaged ({exc})")]) from None
        except (NotImplementedError, RuntimeError) as exc:  # unknown method, encrypted
            raise BundleError([Problem("upload", f"archive entry unreadable ({exc})")]) from None
        try:
            problems = file_problems(bundle.root, limits)
            if problems:
                raise BundleError(problems)
            manifest = _deep_checks(bundle.root, blimits, plugins)
            sizes = [p.stat().st_size for p in bundle.root.rglob("*") if p.is_file()]
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(bundle.root), str(dest))
            return Accepted(dest, manifest, len(sizes), sum(sizes), sha)
        finally:
            bundle.close()
    finally:
        named.rename(archive)
