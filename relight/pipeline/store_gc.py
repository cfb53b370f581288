"""Collecting the artifact store: what nothing references any more is removed, and the
stage cache is kept under a size cap by evicting its least recently used records.

What is kept:

- **roots**: the digests and record keys the caller names (the service: every job's and
  render's run directory: its sources, artifacts and stage keys), and every digest or key
  in the lease of a live run (``ArtifactStore.lease``: a job or render still running);
- every record named by a root, and the output trees of every record kept;
- anything younger than ``grace_s`` (a tree committed, a record written or found in the
  cache within that time): a run lists what it uses in its lease right after it commits or
  finds it, so the grace only has to outlast that moment.

The rest of the records are the cache: kept while the store's live bytes are within
``cap_bytes``, else evicted oldest last-use first (a cache hit touches its record). Trees no
kept record or root references are removed.

The race with a running job that is about to use a cached record: the job's look-up
(``read_record``) touches the record under the store's shared lock, and this collector
holds the exclusive lock from the moment it reads the file times until it has removed what
it chose. So a look-up either comes first (the record is young now, and kept) or waits and
finds nothing (the stage runs again): never a record whose trees are gone. Trees are
removed by renaming them into ``tmp/`` first, so ``has_tree`` is false at once.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from relight.pipeline.store import TREE_LISTING, ArtifactStore

log = logging.getLogger(__name__)


@dataclass
class Collected:
    """What one collection did (``skipped``: another collector held the lock)."""

    trees_removed: int = 0
    records_removed: int = 0
    bytes_freed: int = 0
    bytes_kept: int = 0
    skipped: bool = False
    evicted: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class _Record:
    key: str
    path: Path
    last_used: float
    outputs: list[str]


def _trees(store: ArtifactStore) -> dict[str, tuple[Path, int, float]]:
    """digest -> (folder, bytes, commit time) of every committed tree."""
    out = {}
    for shard in (store.root / "trees").iterdir():
        for folder in shard.iterdir():
            try:
                listing = json.loads((folder / TREE_LISTING).read_text())
                mtime = folder.stat().st_mtime
            except (FileNotFoundError, json.JSONDecodeError, NotADirectoryError):
                continue  # not committed: the rename that commits a tree is atomic
            out[folder.name] = (folder, sum(int(f["size"]) for f in listing), mtime)
    return out


def _records(store: ArtifactStore) -> tuple[list[_Record], list[Path]]:
    """Every run record, and the record files that cannot be read (garbage)."""
    records, broken = [], []
    for path in (store.root / "runs").glob("*.json"):
        try:
            data = json.loads(path.read_text())
            records.append(
                _Record(path.stem, path, path.stat().st_mtime, list(data["outputs"].values()))
            )
        except (FileNotFoundError, json.JSONDecodeError, KeyError, AttributeError):
            broken.append(path)
    return records, broken


def _remove_tree(store: ArtifactStore, folder: Path) -> None:
    doomed = store.root / "tmp" / f"gc-{uuid.uuid4().hex}"
    try:
        os.rename(folder, doomed)
    except FileNotFoundError:
        return
    shutil.rmtree(doomed, ignore_errors=True)


def collect(
    store: ArtifactStore,
    roots: Iterable[str],
    cap_bytes: int,
    grace_s: float = 3600.0,
) -> Collected:
    """One collection of ``store``; see the module docstring."""
    with store.exclusive_lock() as locked:
        if not locked:
            return Collected(skipped=True)
        return _collect_locked(store, set(roots) | store.leased(), cap_bytes, grace_s)


def _collect_locked(
    store: ArtifactStore, roots: set[str], cap_bytes: int, grace_s: float
) -> Collected:
    now = time.time()
    trees = _trees(store)
    records, broken = _records(store)
    done = Collected()

    # Mark: roots, young things, and the outputs of every record (kept or cache)
    refs: dict[str, int] = {d: 1 for d in roots if d in trees}
    for digest, (_, _, mtime) in trees.items():
        if now - mtime < grace_s:
            refs[digest] = refs.get(digest, 0) + 1
    pinned = {r.key for r in records if r.key in roots or now - r.last_used < grace_s}
    for record in records:
        for digest in record.outputs:
            refs[digest] = refs.get(digest, 0) + 1
    live_bytes = sum(trees[d][1] for d in refs if d in trees)

    # Evict cache records, least recently used first, while over the cap
    for record in sorted(records, key=lambda r: r.last_used):
        if live_bytes <= cap_bytes:
            break
        if record.key in pinned:
            continue
        record.path.unlink(missing_ok=True)
        done.records_removed += 1
        done.evicted.append(record.key)
        for digest in record.outputs:
            refs[digest] -= 1
            if refs[digest] == 0 and digest in trees:
                live_bytes -= trees[digest][1]

    # Sweep: unreferenced trees, records whose trees are gone, unreadable record files
    for digest, (folder, size, mtime) in trees.items():
        if refs.get(digest, 0) == 0 and now - mtime >= grace_s:
            _remove_tree(store, folder)
            done.trees_removed += 1
            done.bytes_freed += size
    evicted = set(done.evicted)
    for record in records:
        if record.key not in evicted and not all(d in trees for d in record.outputs):
            record.path.unlink(missing_ok=True)
            done.records_removed += 1
    for path in broken:
        try:
            old = now - path.stat().st_mtime >= grace_s
        except FileNotFoundError:
            continue
        if old:
            path.unlink(missing_ok=True)
            done.records_removed += 1
    done.bytes_kept = live_bytes
    return done
