"""Content-addressed artifact store and the run records that commit stage results.

Layout under the store root::

    trees/ab/<digest>/...   immutable artifact trees (a directory of files)
    runs/<cache_key>.json   run records: the commit marker of one stage execution
    tmp/                    staging area; anything here is garbage after a crash
    leases/<owner>-<id>.txt what a running job or render uses (one digest or key a line)
    gc.lock                 flock: shared while a record is looked up or a tree re-used,
                            exclusive while the collector (``store_gc.py``) sweeps

An artifact tree's digest is the SHA-256 of a canonical listing of its files (relative path,
size, SHA-256 of the bytes), so two stages that write identical bytes produce the same
digest, and a downstream stage whose inputs did not change is a cache hit even if its
upstream re-ran.

Writes are crash-safe: a tree is assembled in ``tmp/``, fsynced, then renamed into place
in one ``rename`` (atomic on POSIX); a run record is written the same way, *last*. A run
record is trusted only if every tree it names exists, so a process killed at any moment
leaves at worst garbage in ``tmp/`` and trees that no record names.

Collection (``relight/pipeline/store_gc.py``) needs to know what is in use: a record's
file time is its last use (a cache hit touches it, under the shared lock), a tree's is its
last commit (a second commit of the same bytes touches it), and a running job lists what
it uses in its lease.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import socket
import tempfile
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_CHUNK = 1 << 20
TREE_LISTING = ".tree.json"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def canonical_json(data: Any) -> bytes:
    """Deterministic JSON bytes (sorted keys, no whitespace) for hashing."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _listing(directory: Path) -> list[dict[str, Any]]:
    files = []
    for path in sorted(directory.rglob("*")):
        if path.is_symlink():
            raise ValueError(f"artifact trees may not contain links: {path}")
        if path.is_file() and path.name != TREE_LISTING:
            files.append(
                {
                    "path": path.relative_to(directory).as_posix(),
                    "size": path.stat().st_size,
                    "sha256": sha256_file(path),
                }
            )
    return files


def tree_digest(listing: list[dict[str, Any]]) -> str:
    return hashlib.sha256(canonical_json(listing)).hexdigest()


@dataclass(frozen=True)
class RunRecord:
    """The commit marker of one stage execution."""

    key: str
    stage: str
    version: str
    params: dict[str, Any]
    inputs: dict[str, str]
    outputs: dict[str, str]
    figures: dict[str, Any]
    seconds: float
    libraries: dict[str, str]

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


class ArtifactStore:
    """A local directory holding artifact trees and run records (safe for several
    processes on one machine, or several machines sharing one filesystem)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root).resolve()
        for sub in ("trees", "runs", "tmp", "index", "leases"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    # ---- trees -------------------------------------------------------------------------
    def tree_path(self, digest: str) -> Path:
        return self.root / "trees" / digest[:2] / digest

    def has_tree(self, digest: str) -> bool:
        return (self.tree_path(digest) / TREE_LISTING).is_file()

    @contextlib.contextmanager
    def staging_dir(self) -> Iterator[Path]:
        """A fresh directory under tmp/ that is removed on exit (committed trees are moved out)."""
        path = Path(tempfile.mkdtemp(prefix=f"{_owner()}-", dir=self.root / "tmp"))
        try:
            yield path
        finally:
            shutil.rmtree(path, ignore_errors=True)

    def commit_tree(self, directory: Path) -> str:
        """Move a filled staging directory into the store; returns its digest."""
        listing = _listing(directory)
        digest = tree_digest(listing)
        with self.shared_lock():  # re-used: touched, so the collector sees it as new
            if self.has_tree(digest):
                os.utime(self.tree_path(digest))
                shutil.rmtree(directory, ignore_errors=True)
                return digest
        for path in directory.rglob("*"):
            if path.is_file():
                with open(path, "rb") as f:
                    os.fsync(f.fileno())
                path.chmod(0o444)
        (directory / TREE_LISTING).write_text(json.dumps(listing, indent=1))
        with open(directory / TREE_LISTING, "rb") as f:
            os.fsync(f.fileno())
        final = self.tree_path(digest)
        final.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(directory, final)
        except OSError:
            if not self.has_tree(digest):
                raise
            shutil.rmtree(directory, ignore_errors=True)
        os.utime(final)  # committed now (the staging folder may be hours old)
        _fsync_dir(final.parent)
        return digest

    def put_tree_from(self, source: Path) -> str:
        """Copy a directory (or one file, as a one-file tree) into the store."""
        with self.staging_dir() as stage_dir:
            target = stage_dir / "t"
            if source.is_dir():
                shutil.copytree(source, target, symlinks=False)
            else:
                target.mkdir()
                shutil.copy2(source, target / source.name)
            return self.commit_tree(target)

    def put_files(self, files: Mapping[str, Path | bytes]) -> str:
        """A tree from ``{relative_path: source file or bytes}``."""
        with self.staging_dir() as stage_dir:
            target = stage_dir / "t"
            target.mkdir()
            for rel, content in files.items():
                dest = target / rel
                dest.parent.mkdir(parents=True, exist_ok=True)
                if isinstance(content, bytes):
                    dest.write_bytes(content)
                else:
                    shutil.copyfile(content, dest)
            return self.commit_tree(target)

    def tree_files(self, digest: str) -> list[dict[str, Any]]:
        """The listing of a tree: path, size and sha256 of every file."""
        listing: list[dict[str, Any]] = json.loads(
            (self.tree_path(digest) / TREE_LISTING).read_text()
        )
        return listing

    def verify_tree(self, digest: str) -> bool:
        """Recompute a tree's digest from its bytes."""
        path = self.tree_path(digest)
        if not self.has_tree(digest):
            return False
        return tree_digest(_listing(path)) == digest

    # ---- run records -------------------------------------------------------------------
    def _record_path(self, key: str) -> Path:
        return self.root / "runs" / f"{key}.json"

    def write_record(self, record: RunRecord) -> None:
        """Atomically write a run record; this is the commit of a stage execution."""
        missing = [d for d in record.outputs.values() if not self.has_tree(d)]
        if missing:
            raise RuntimeError(f"refusing to commit {record.stage}: trees missing {missing}")
        path = self._record_path(record.key)
        tmp = self.root / "tmp" / f"{_owner()}-rec-{uuid.uuid4().hex}.json"
        tmp.write_text(json.dumps(record.to_json(), indent=1, sort_keys=True))
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
        index = self.root / "index" / f"{record.stage}.json"
        itmp = self.root / "tmp" / f"{_owner()}-idx-{uuid.uuid4().hex}.json"
        itmp.write_text(json.dumps({"key": record.key}))
        os.replace(itmp, index)

    def read_record(self, key: str) -> RunRecord | None:
        """A committed run record, or None when absent or its trees are gone. A hit
        touches the record (its last use: the collector's LRU order, and no collection
        while a run that just found it records it in its lease)."""
        path = self._record_path(key)
        with self.shared_lock():
            try:
                data = json.loads(path.read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                return None
            record = RunRecord(**data)
            if not all(self.has_tree(d) for d in record.outputs.values()):
                return None
            with contextlib.suppress(FileNotFoundError):
                os.utime(path)
        return record

    def latest_record(self, stage: str) -> RunRecord | None:
        """The last record committed for a stage (to say why a stage re-runs)."""
        try:
            key = json.loads((self.root / "index" / f"{stage}.json").read_text())["key"]
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            return None
        return self.read_record(key)

    # ---- locks and leases (for the collector) ---------------------------------------
    @contextlib.contextmanager
    def shared_lock(self) -> Iterator[None]:
        """Held while a record is looked up or a tree re-used: the collector waits."""
        fd = os.open(self.root / "gc.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)
            yield
        finally:
            os.close(fd)

    @contextlib.contextmanager
    def exclusive_lock(self) -> Iterator[bool]:
        """The collector's lock; yields False (without waiting) when another holds it."""
        fd = os.open(self.root / "gc.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                yield False
                return
            yield True
        finally:
            os.close(fd)

    @contextlib.contextmanager
    def lease(self) -> Iterator[Lease]:
        """A lease for one run: what it adds is kept by the collector until the block ends
        (or its process dies)."""
        path = self.root / "leases" / f"{_owner()}-{uuid.uuid4().hex}.txt"
        path.touch()
        try:
            yield Lease(path)
        finally:
            path.unlink(missing_ok=True)

    def leased(self, foreign_age_s: float = 24 * 3600) -> set[str]:
        """Every digest and key in the leases of live processes (another host's lease counts
        until it is ``foreign_age_s`` old)."""
        refs: set[str] = set()
        for path in (self.root / "leases").iterdir():
            if _stale(path, foreign_age_s):
                continue
            with contextlib.suppress(FileNotFoundError):
                refs.update(filter(None, path.read_text().split()))
        return refs

    def clean_tmp(self, foreign_age_s: float = 24 * 3600) -> int:
        """Remove staging leftovers and leases of this host's dead processes, and those of
        other hosts (a shared store) older than ``foreign_age_s``."""
        removed = 0
        for path in [*(self.root / "tmp").iterdir(), *(self.root / "leases").iterdir()]:
            if not _stale(path, foreign_age_s):
                continue
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed += 1
        return removed


class Lease:
    """What one run uses (tree digests, record keys), appended to its lease file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._refs: set[str] = set()

    def add(self, *refs: str | None) -> None:
        new = sorted({r for r in refs if r} - self._refs)
        if new:
            with open(self.path, "a") as f:
                f.write("".join(f"{r}\n" for r in new))
            self._refs.update(new)


def _stale(path: Path, foreign_age_s: float) -> bool:
    """Whether a ``host~pid-...`` file's owner is gone: a dead process of this host, or a
    file of another host (or unnamed) older than ``foreign_age_s``."""
    owner_host, _, rest = path.name.partition("~")
    pid_text = rest.split("-", 1)[0]
    if owner_host != _host() or not pid_text.isdigit():
        try:
            return time.time() - path.stat().st_mtime >= foreign_age_s
        except FileNotFoundError:
            return False
    return not _pid_alive(int(pid_text))


def _host() -> str:
    return socket.gethostname().replace("~", "_").replace("-", "_")


def _owner() -> str:
    """Staging names start with ``host~pid`` so a shared store knows whose they are."""
    return f"{_host()}~{os.getpid()}"


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie (killed, not yet reaped) holds its pid but is dead
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state not in ("Z", "X")
