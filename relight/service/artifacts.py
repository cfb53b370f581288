"""What a job made, listed for download: the files of its run directory (``report.json``,
``light.ies``, ``render_N.exr`` ... as the bundle spec names them) and every file of every
stage output in the content-addressed store (``stages/<stage>/<artifact>/<file>``), each with
its size, SHA-256 and media type. Store files are immutable and their SHA-256 comes from the
tree listing; run-directory files are hashed when the listing is made."""

from __future__ import annotations

import mimetypes
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from relight.pipeline.executor import plugin_stages
from relight.pipeline.store import ArtifactStore, sha256_file
from relight.pipeline.workflow import RUN_META

MEDIA_TYPES = {
    ".exr": "image/x-exr",
    ".hdr": "image/vnd.radiance",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".tif": "image/tiff",
    ".tiff": "image/tiff",
    ".ies": "application/x-ies-lm-63",
    ".ldt": "application/x-eulumdat",
    ".usda": "model/vnd.usda",
    ".py": "text/x-python",
    ".json": "application/json",
    ".ply": "model/x-ply",
    ".obj": "model/obj",
    ".mtl": "model/mtl",
    ".glb": "model/gltf-binary",
    ".gltf": "model/gltf+json",
    ".stl": "model/stl",
    ".txt": "text/plain",
    ".csv": "text/csv",
    ".npy": "application/x-npy",
    ".npz": "application/x-npz",
    ".bin": "application/octet-stream",
}


def media_type(name: str) -> str:
    suffix = Path(name).suffix.lower()
    return MEDIA_TYPES.get(suffix) or mimetypes.guess_type(name)[0] or "application/octet-stream"


def _export_owners(plugins: tuple[str, ...]) -> list[tuple[re.Pattern[str], str]]:
    """(pattern of an exported run-directory path, stage that exports it)."""
    owners = []
    for spec in plugin_stages(plugins).values():
        for target in spec.exports.values():
            pattern = re.escape(target).replace(re.escape("{render_index}"), r"\d+")
            if target.endswith("/"):
                pattern += ".*"
            owners.append((re.compile(f"^{pattern}$"), spec.name))
    return owners


def _render_index(name: str) -> int | None:
    match = re.match(r"^render_(\d+)\.", name)
    return int(match.group(1)) if match else None


def run_files(run_dir: Path, plugins: tuple[str, ...]) -> list[dict[str, Any]]:
    """The exported files of a run directory (hidden files and temporaries left out)."""
    if not run_dir.is_dir():
        return []
    owners = _export_owners(plugins)
    out = []
    for path in sorted(run_dir.rglob("*")):
        rel = path.relative_to(run_dir).as_posix()
        if not path.is_file() or any(part.startswith(".") for part in rel.split("/")):
            continue
        stage = next((s for pattern, s in owners if pattern.match(rel)), "run")
        out.append(
            {
                "name": rel,
                "stage": stage,
                "size": path.stat().st_size,
                "sha256": sha256_file(path),
                "media_type": media_type(rel),
                "render": _render_index(rel),
                "path": str(path),
            }
        )
    return out


def stage_files(
    store: ArtifactStore,
    stages: list[Mapping[str, Any]],
    prefix: str = "stages",
    render: int | None = None,
    exclude_keys: set[str] | frozenset[str] = frozenset(),
) -> list[dict[str, Any]]:
    """Every file of every output of the stages that ran or were cached (``report.json``
    stage entries with a ``key``), named ``<prefix>/<stage>/<artifact>/<file>``."""
    out = []
    for entry in stages:
        key = entry.get("key")
        if entry.get("status") not in ("ran", "cached") or not key or key in exclude_keys:
            continue
        record = store.read_record(key)
        if record is None:
            continue
        for artifact, digest in sorted(record.outputs.items()):
            tree = store.tree_path(digest)
            for file in store.tree_files(digest):
                name = f"{prefix}/{record.stage}/{artifact}/{file['path']}"
                out.append(
                    {
                        "name": name,
                        "stage": record.stage,
                        "size": file["size"],
                        "sha256": file["sha256"],
                        "media_type": media_type(file["path"]),
                        "render": render,
                        "path": str(tree / file["path"]),
                    }
                )
    return out


def job_listing(run_dir: Path, report: Mapping[str, Any], plugins: tuple[str, ...]) -> list:
    """The artifacts of a finished job run (run files + stage outputs)."""
    meta_store = _store_of(run_dir)
    files = [f for f in run_files(run_dir, plugins) if f["render"] in (None, 0)]
    if meta_store is not None:
        files += stage_files(meta_store, list(report.get("stages", [])))
    return files


def render_listing(
    run_dir: Path,
    entry: Mapping[str, Any],
    index: int,
    job_keys: set[str],
    plugins: tuple[str, ...],
) -> list[dict[str, Any]]:
    """The artifacts of one render: its ``render_<index>.*`` files and the outputs of the
    stages whose key differs from the job's run (named ``renders/<index>/...``)."""
    files = [f for f in run_files(run_dir, plugins) if f["render"] == index]
    store = _store_of(run_dir)
    if store is not None:
        files += stage_files(
            store, list(entry.get("stages", [])), f"renders/{index}", index, job_keys
        )
    return files


def _store_of(run_dir: Path) -> ArtifactStore | None:
    import json

    meta = run_dir / RUN_META
    if not meta.is_file():
        return None
    return ArtifactStore(json.loads(meta.read_text())["store"])


def public(files: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Listing entries without the server-side path."""
    return [{k: v for k, v in f.items() if k != "path"} for f in files]
