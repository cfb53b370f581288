"""Loading and validating scene bundles: a directory, a ``.zip`` or a ``.tar`` of one.

``open_bundle`` unpacks archives safely (no ``..``, absolute paths, links or devices; limits
on entry count, total size and compression ratio, checked before anything is written),
parses ``scene.json`` into a :class:`~pipeline.manifest.Manifest`, checks that every file it
names exists inside the bundle, and runs the file-level checks the stages register (images
readable, COLMAP model covers every view, geometry has the named polygon, ...). Every
problem found is collected, so ``relight validate`` reports all of them at once.
"""

from __future__ import annotations

import json
import shutil
import stat
import tarfile
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from pydantic import ValidationError

from relight.pipeline.executor import DEFAULT_PLUGINS, load_plugins, stage_package
from relight.pipeline.manifest import Manifest


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a bundle: where (a manifest key or a file) and what."""

    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


class BundleError(ValueError):
    """A bundle that cannot be used; ``problems`` lists everything found wrong."""

    def __init__(self, problems: list[Problem]) -> None:
        self.problems = problems
        super().__init__("; ".join(str(p) for p in problems))


@dataclass(frozen=True)
class BundleLimits:
    """Limits that protect the machine from hostile or accidental uploads."""

    max_entries: int = 2000
    max_total_bytes: int = 4 << 30
    max_file_bytes: int = 1 << 30
    max_compression_ratio: float = 200.0
    max_json_bytes: int = 4 << 20
    max_json_depth: int = 32


@dataclass
class Bundle:
    """A validated bundle on disk. ``root`` is the bundle directory (a temporary one for
    archives, removed by :meth:`close`)."""

    root: Path
    manifest: Manifest
    source: Path
    _tmp: Path | None = field(default=None, repr=False)

    def path(self, rel: str) -> Path:
        return self.root / rel

    def close(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> Bundle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


BundleCheck = Callable[[Bundle], list[Problem]]
_CHECKS: list[tuple[str, BundleCheck]] = []


def register_bundle_check(name: str) -> Callable[[BundleCheck], BundleCheck]:
    """Register a file-level check (stages use this for images, cameras, meshes)."""

    def register(fn: BundleCheck) -> BundleCheck:
        if all(n != name for n, _ in _CHECKS):
            _CHECKS.append((name, fn))
        return fn

    return register


def _safe_member_name(name: str) -> str | None:
    """The problem with an archive member name, or None."""
    path = PurePosixPath(name.replace("\\", "/"))
    if name.startswith("/") or path.is_absolute() or (len(name) > 1 and name[1] == ":"):
        return "absolute path"
    if ".." in path.parts:
        return "path escapes the bundle ('..')"
    return None


@dataclass(frozen=True)
class _Member:
    """An archive entry as the limits see it; ``kind_problem`` (a link, a device) is
    checked before the size, ``ratio_problem`` (a zip bomb) after it."""

    name: str
    size: int
    kind_problem: str | None = None
    ratio_problem: str | None = None


def _member_problems(archive: Path, members: list[_Member], limits: BundleLimits) -> list[Problem]:
    """Every entry of an archive against the bundle limits, before anything is unpacked."""
    if len(members) > limits.max_entries:
        return [Problem(archive.name, f"{len(members)} entries; the limit is {limits.max_entries}")]
    problems: list[Problem] = []
    total = 0
    for m in members:
        where = f"{archive.name}:{m.name}"
        bad = _safe_member_name(m.name) or m.kind_problem
        if bad:
            problems.append(Problem(where, bad))
        elif m.size > limits.max_file_bytes:
            problems.append(Problem(where, f"{m.size} bytes; limit {limits.max_file_bytes}"))
        elif m.ratio_problem:
            problems.append(Problem(where, m.ratio_problem))
        total += m.size
    if total > limits.max_total_bytes:
        problems.append(
            Problem(archive.name, f"unpacks to {total} bytes; limit {limits.max_total_bytes}")
        )
    return problems


def _zip_member(info: zipfile.ZipInfo, limits: BundleLimits) -> _Member:
    link = stat.S_ISLNK(info.external_attr >> 16)
    ratio = info.file_size / info.compress_size if info.compress_size else 0.0
    return _Member(
        info.filename,
        info.file_size,
        "links are not allowed in a bundle" if link else None,
        f"compression ratio {ratio:.0f} looks like a zip bomb"
        if ratio > limits.max_compression_ratio
        else None,
    )


def _extract_zip(archive: Path, dest: Path, limits: BundleLimits) -> list[Problem]:
    try:
        zf = zipfile.ZipFile(archive)
    except zipfile.BadZipFile as exc:
        return [Problem(archive.name, f"not a readable zip file ({exc})")]
    with zf:
        infos = zf.infolist()
        problems = _member_problems(archive, [_zip_member(i, limits) for i in infos], limits)
        if problems:
            return problems
        for info in infos:
            target = dest / info.filename
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(info) as src, open(target, "wb") as out:
                written = 0
                while chunk := src.read(1 << 20):
                    written += len(chunk)
                    if written > info.file_size:
                        return [
                            Problem(f"{archive.name}:{info.filename}", "entry larger than declared")
                        ]
                    out.write(chunk)
    return []


def _extract_tar(archive: Path, dest: Path, limits: BundleLimits) -> list[Problem]:
    try:
        tf = tarfile.open(archive)
    except tarfile.TarError as exc:
        return [Problem(archive.name, f"not a readable tar file ({exc})")]
    with tf:
        try:
            members = tf.getmembers()
        except (tarfile.TarError, OSError, EOFError) as exc:
            return [Problem(archive.name, f"not a readable tar file ({exc})")]
        regular = "only regular files and folders are allowed"
        problems = _member_problems(
            archive,
            [
                _Member(m.name, m.size, None if m.isfile() or m.isdir() else regular)
                for m in members
            ],
            limits,
        )
        if problems:
            return problems
        tf.extractall(dest, filter="data")
    return []


def _root_of(unpacked: Path) -> Path:
    """The bundle root inside an unpacked archive: where scene.json is (top or one folder down)."""
    if (unpacked / "scene.json").is_file():
        return unpacked
    children = [p for p in unpacked.iterdir() if not p.name.startswith("__MACOSX")]
    if len(children) == 1 and children[0].is_dir() and (children[0] / "scene.json").is_file():
        return children[0]
    return unpacked


def _json_depth(data: object, depth: int = 0) -> int:
    if isinstance(data, dict):
        return max([_json_depth(v, depth + 1) for v in data.values()], default=depth + 1)
    if isinstance(data, list):
        return max([_json_depth(v, depth + 1) for v in data], default=depth + 1)
    return depth


def _pydantic_problems(exc: ValidationError) -> list[Problem]:
    problems = []
    for err in exc.errors():
        loc = ".".join(str(p) if isinstance(p, str) else f"[{p}]" for p in err["loc"])
        loc = loc.replace(".[", "[") or "scene.json"
        message = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            message = "unknown key (not in relight-bundle/1)"
        elif err["type"] == "missing":
            message = "required key is missing"
        problems.append(Problem(loc, message))
    return problems


def parse_manifest(path: Path, limits: BundleLimits = BundleLimits()) -> Manifest:
    """Parse and validate ``scene.json``; raises BundleError naming every problem."""
    if not path.is_file():
        raise BundleError([Problem("scene.json", f"not found in {path.parent}")])
    if path.stat().st_size > limits.max_json_bytes:
        raise BundleError([Problem("scene.json", f"larger than {limits.max_json_bytes} bytes")])
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise BundleError([Problem("scene.json", f"not UTF-8 text ({exc.reason})")]) from None
    except json.JSONDecodeError as exc:
        raise BundleError(
            [
                Problem(
                    "scene.json", f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
                )
            ]
        ) from None
    except RecursionError:
        raise BundleError([Problem("scene.json", "JSON nested too deeply")]) from None
    if not isinstance(data, dict):
        raise BundleError([Problem("scene.json", "must be a JSON object")])
    if _json_depth(data) > limits.max_json_depth:
        raise BundleError([Problem("scene.json", f"nested deeper than {limits.max_json_depth}")])
    try:
        manifest = Manifest.model_validate(data)
    except ValidationError as exc:
        raise BundleError(_pydantic_problems(exc)) from None
    problems = [Problem(where, message) for where, message in manifest.cross_reference_problems()]
    if problems:
        raise BundleError(problems)
    return manifest


def _inside(root: Path, rel: str) -> Path | None:
    resolved = (root / rel).resolve()
    return resolved if resolved.is_relative_to(root.resolve()) else None


def check_references(root: Path, manifest: Manifest) -> list[Problem]:
    """Every file and folder the manifest names exists inside the bundle (links resolved)."""
    problems = []
    for key, rel in manifest.referenced_files():
        resolved = _inside(root, rel)
        if resolved is None:
            problems.append(Problem(key, f"{rel!r} resolves outside the bundle (a link?)"))
        elif not resolved.is_file():
            problems.append(Problem(key, f"file {rel!r} not found in the bundle"))
    for key, rel in manifest.referenced_dirs():
        resolved = _inside(root, rel)
        if resolved is None:
            problems.append(Problem(key, f"{rel!r} resolves outside the bundle (a link?)"))
        elif not resolved.is_dir():
            problems.append(Problem(key, f"folder {rel!r} not found in the bundle"))
    return problems


def open_bundle(
    source: Path | str,
    *,
    limits: BundleLimits = BundleLimits(),
    deep: bool = True,
    plugins: tuple[str, ...] = DEFAULT_PLUGINS,
    work_dir: Path | None = None,
) -> Bundle:
    """Open a bundle directory or archive; raises BundleError with every problem found.

    ``deep`` also runs the file-level checks (images, cameras, meshes) that the stage
    packages ``plugins`` registered. Archives are unpacked under ``work_dir`` (default: the
    system's temporary folder) and removed again on any error or on :meth:`Bundle.close`."""
    source = Path(source)
    if deep:
        load_plugins(plugins)
    tmp: Path | None = None
    if not source.exists():
        raise BundleError([Problem(str(source), "no such file or folder")])
    if source.is_dir():
        root = source.resolve()
    else:
        tmp = Path(tempfile.mkdtemp(prefix="relight-bundle-", dir=work_dir))
        name = source.name.lower()
        try:
            if name.endswith(".zip"):
                problems = _extract_zip(source, tmp, limits)
            elif name.endswith((".tar", ".tar.gz", ".tgz", ".tar.xz", ".tar.bz2")):
                problems = _extract_tar(source, tmp, limits)
            else:
                problems = [Problem(source.name, "a bundle is a folder, a .zip or a .tar")]
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if problems:
            shutil.rmtree(tmp, ignore_errors=True)
            raise BundleError(problems)
        root = _root_of(tmp)
    try:
        manifest = parse_manifest(root / "scene.json", limits)
        problems = check_references(root, manifest)
        bundle = Bundle(root=root, manifest=manifest, source=source, _tmp=tmp)
        if deep and not problems:
            packages = [stage_package(p) for p in plugins]
            for name, check in _CHECKS:
                module = check.__module__
                if not any(module == p or module.startswith(p + ".") for p in packages):
                    continue
                try:
                    problems.extend(check(bundle))
                except Exception as exc:  # a check that crashes is itself a problem report
                    problems.append(Problem(name, f"check failed: {type(exc).__name__}: {exc}"))
        if problems:
            raise BundleError(problems)
        return bundle
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
