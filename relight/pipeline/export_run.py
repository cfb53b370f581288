"""``relight export FORMAT RUN_DIR``: one export format's files out of a finished run.

The ``scene_export`` artifact (made by a stage the plugin declares) lists its formats in
``formats.json`` (``{format: [file, ...]}``); this module finds that artifact for a run --
from the run's own record, or by running the DAG again on the run's sources, every upstream
stage a cache hit -- and copies the format's files. It knows no science: only file names.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from relight.pipeline.bundle import BundleError, Problem
from relight.pipeline.executor import DEFAULT_PLUGINS, Executor, plugin_stages
from relight.pipeline.params import resolve_params
from relight.pipeline.runner import DagRunner
from relight.pipeline.stage import SceneFacts
from relight.pipeline.store import ArtifactStore
from relight.pipeline.workflow import RUN_META

EXPORT_ARTIFACT = "scene_export"
FORMATS_FILE = "formats.json"


def _bad(where: str, message: str) -> BundleError:
    return BundleError([Problem(where, message)])


def _export_tree(run_dir: Path, executor: Executor) -> Path:
    """The run's ``scene_export`` tree, made now (upstream cached) if the run has none."""
    meta_path = run_dir / RUN_META
    if not meta_path.is_file():
        raise _bad(run_dir.name, "not a relight run directory (no .relight/run.json)")
    meta = json.loads(meta_path.read_text())
    store = ArtifactStore(meta["store"])
    digest = meta.get("artifacts", {}).get(EXPORT_ARTIFACT)
    if digest is not None and store.tree_path(digest).is_dir():
        return store.tree_path(digest)
    plugins = tuple(meta.get("plugins", DEFAULT_PLUGINS))
    specs = plugin_stages(plugins)
    resolved = resolve_params(specs, meta.get("overrides", {}))
    facts = SceneFacts(frozenset(meta["sources"]), dict(meta["manifest"]))
    runner = DagRunner(store, specs, resolved, plugins=plugins)
    result = runner.run(dict(meta["sources"]), facts, executor)
    digest = result.artifacts.get(EXPORT_ARTIFACT)
    if digest is None:
        failed = [f"{o.name}: {o.error}" for o in result.outcomes if o.error]
        raise _bad(run_dir.name, f"the run's scene could not be exported ({'; '.join(failed)})")
    return store.tree_path(digest)


def export_run(run_dir: Path, fmt: str, out_dir: Path, executor: Executor) -> list[Path]:
    """Copy the files of export format ``fmt`` of a run into ``out_dir``; returns them."""
    tree = _export_tree(Path(run_dir), executor)
    formats = json.loads((tree / FORMATS_FILE).read_text())
    if fmt not in formats:
        raise _bad("format", f"unknown export format {fmt!r}; formats are {sorted(formats)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in formats[fmt]:
        shutil.copyfile(tree / name, out_dir / name)
        written.append(out_dir / name)
    return written
