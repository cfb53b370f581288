"""One run of the DAG on a bundle, and a re-render from a finished run: what the CLI and the
service both call.

A run directory holds what the spec says a run writes (``report.json``, ``light.json``,
``light.ies``, ``materials.json``, ``geometry.ply``, ``cameras/``, ``render_N.*``) and
``.relight/run.json``, the references (store root, source digests, parameters) that let
``relight render`` ask for a new insertion while every upstream stage is a cache hit.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from relight.pipeline.bundle import Bundle, BundleError, Problem, open_bundle
from relight.pipeline.executor import DEFAULT_PLUGINS, Executor, plugin_stages
from relight.pipeline.manifest import Render
from relight.pipeline.params import resolve_params
from relight.pipeline.runner import DagRunner, RunResult, StageOutcome
from relight.pipeline.sources import put_sources, render_sources
from relight.pipeline.stage import SceneFacts
from relight.pipeline.store import ArtifactStore, Lease

RUN_META = Path(".relight") / "run.json"
REPORT_FORMAT = "relight-report/1"


def default_store_root() -> Path:
    """``$RELIGHT_CACHE``, else ``~/.cache/relight``."""
    env = os.environ.get("RELIGHT_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "relight"


@dataclass
class Prepared:
    runner: DagRunner
    sources: dict[str, str]
    facts: SceneFacts
    overrides: dict[str, dict[str, Any]]


def prepare(
    store: ArtifactStore,
    bundle: Bundle,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    plugins: tuple[str, ...] = DEFAULT_PLUGINS,
    on_event: Callable[[StageOutcome], None] | None = None,
) -> Prepared:
    """Store the bundle's sources and resolve every stage's parameters."""
    specs = plugin_stages(plugins)
    resolved = resolve_params(specs, overrides or {})
    sources = put_sources(store, bundle)
    facts = SceneFacts(frozenset(sources), bundle.manifest.model_dump(mode="json"))
    runner = DagRunner(store, specs, resolved, plugins=plugins, on_event=on_event)
    return Prepared(runner, sources, facts, {k: dict(v) for k, v in (overrides or {}).items()})


def _copy(src: Path, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp")
    shutil.copyfile(src, tmp)
    os.chmod(tmp, 0o644)
    os.replace(tmp, dest)


def export_artifacts(
    store: ArtifactStore,
    artifacts: Mapping[str, str],
    out_dir: Path,
    render_index: int,
    plugins: tuple[str, ...] = DEFAULT_PLUGINS,
) -> list[str]:
    """Copy the files that stages export into the run directory; returns what was written."""
    written = []
    for spec in plugin_stages(plugins).values():
        for source, target in spec.exports.items():
            artifact, _, filename = source.partition("/")
            if artifact not in artifacts:
                continue
            tree = store.tree_path(artifacts[artifact])
            target = target.format(render_index=render_index)
            if filename == "":
                dest_dir = out_dir / target
                for entry in store.tree_files(artifacts[artifact]):
                    _copy(tree / entry["path"], dest_dir / entry["path"])
                written.append(target)
            elif (tree / filename).is_file():
                _copy(tree / filename, out_dir / target)
                written.append(target)
    return written


def _write_json_atomic(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def render_figures(result: RunResult) -> dict[str, Any] | None:
    insert = next((o for o in result.outcomes if o.name == "insert_objects"), None)
    if insert is None or insert.status not in ("ran", "cached"):
        return None
    return {"seconds": insert.seconds, "status": insert.status, **insert.figures}


def write_run(
    out_dir: Path,
    store: ArtifactStore,
    prepared: Prepared,
    result: RunResult,
    bundle_source: str,
    plugins: tuple[str, ...] = DEFAULT_PLUGINS,
) -> dict[str, Any]:
    """Export artifacts and write ``report.json`` and ``.relight/run.json`` (last)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    renders = []
    figures = render_figures(result)
    if figures is not None:
        renders.append(figures)
    written = export_artifacts(store, result.artifacts, out_dir, 0, plugins)
    report = {
        "format": REPORT_FORMAT,
        "bundle": bundle_source,
        "ok": result.ok,
        "stages": [o.to_json() for o in result.outcomes],
        "renders": renders,
        "files": sorted(set(written)),
        "missing_stages": sorted(
            o.name for o in result.outcomes if o.error and o.error.startswith("not implemented")
        ),
    }
    _write_json_atomic(out_dir / "report.json", report)
    meta = {
        "store": str(store.root),
        "sources": prepared.sources,
        "overrides": prepared.overrides,
        "plugins": list(plugins),
        "manifest": dict(prepared.facts.manifest),
        "artifacts": result.artifacts,
    }
    _write_json_atomic(out_dir / RUN_META, meta)
    return report


def run_bundle(
    bundle_path: Path,
    out_dir: Path,
    executor: Executor,
    store_root: Path | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    on_event: Callable[[StageOutcome], None] | None = None,
    plugins: tuple[str, ...] = DEFAULT_PLUGINS,
    deep: bool = True,
) -> tuple[RunResult, dict[str, Any]]:
    """Validate, run and export one bundle (raises BundleError / ParamError on bad input).

    ``deep=False`` skips the stages' file checks (the service ran them at intake, in its
    checker process, and its own process must not load the native readers)."""
    store = ArtifactStore(store_root or default_store_root())
    store.clean_tmp()
    with store.lease() as lease:  # until run.json names them, the lease keeps what it uses
        with open_bundle(bundle_path, plugins=plugins, deep=deep) as bundle:
            prepared = prepare(store, bundle, overrides, plugins, _leased(lease, on_event))
        lease.add(*prepared.sources.values())
        result = prepared.runner.run(prepared.sources, prepared.facts, executor)
        report = write_run(out_dir, store, prepared, result, Path(bundle_path).name, plugins)
    return result, report


def _leased(
    lease: Lease, on_event: Callable[[StageOutcome], None] | None
) -> Callable[[StageOutcome], None]:
    """``on_event`` that first adds each stage's key and outputs to the run's lease."""

    def event(outcome: StageOutcome) -> None:
        lease.add(outcome.key, *outcome.outputs.values())
        if on_event is not None:
            on_event(outcome)

    return event


def plan_bundle(
    bundle_path: Path,
    store_root: Path | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    plugins: tuple[str, ...] = DEFAULT_PLUGINS,
) -> RunResult:
    """What a run of this bundle would do, and why."""
    store = ArtifactStore(store_root or default_store_root())
    with open_bundle(bundle_path, plugins=plugins) as bundle:
        prepared = prepare(store, bundle, overrides, plugins=plugins)
    return prepared.runner.plan(prepared.sources, prepared.facts)


def load_placement(path: Path) -> Render:
    """A placement file: the ``render`` section of scene.json (or a scene.json holding one);
    mesh paths are relative to the file's folder."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise BundleError([Problem(str(path), "placement file not found")]) from None
    except json.JSONDecodeError as exc:
        raise BundleError(
            [Problem(str(path), f"invalid JSON at line {exc.lineno}: {exc.msg}")]
        ) from None
    if isinstance(data, dict) and "render" in data:
        data = data["render"]
    try:
        render = Render.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "render"
        raise BundleError([Problem(f"{path.name}: {loc}", first["msg"])]) from None
    for obj in render.objects:
        if not (path.parent / obj.mesh).resolve().is_relative_to(path.parent.resolve()):
            raise BundleError(
                [Problem(f"{path.name}: objects.{obj.name}.mesh", "escapes the folder")]
            )
        if not (path.parent / obj.mesh).is_file():
            raise BundleError(
                [Problem(f"{path.name}: objects.{obj.name}.mesh", f"{obj.mesh} not found")]
            )
    return render


def render_run(
    run_dir: Path,
    placement: Path,
    executor: Executor,
    on_event: Callable[[StageOutcome], None] | None = None,
) -> tuple[RunResult, dict[str, Any]]:
    """A new insertion from a finished run: only the insertion stages can run."""
    meta_path = run_dir / RUN_META
    if not meta_path.is_file():
        raise BundleError(
            [Problem(str(run_dir), "not a relight run directory (no .relight/run.json)")]
        )
    meta = json.loads(meta_path.read_text())
    render = load_placement(placement)
    views = {v["name"] for v in meta["manifest"]["views"]}
    if render.view not in views:
        raise BundleError([Problem(f"{placement.name}: view", f"unknown view {render.view!r}")])
    store = ArtifactStore(meta["store"])
    plugins = tuple(meta.get("plugins", DEFAULT_PLUGINS))
    specs = plugin_stages(plugins)
    resolved = resolve_params(specs, meta.get("overrides", {}))
    sources = {k: v for k, v in meta["sources"].items() if not k.startswith("render.")}
    sources.update(render_sources(store, render, placement.parent))
    manifest = dict(meta["manifest"])
    manifest["render"] = render.model_dump(mode="json")
    facts = SceneFacts(frozenset(sources), manifest)
    with store.lease() as lease:
        lease.add(*sources.values())
        runner = DagRunner(
            store, specs, resolved, plugins=plugins, on_event=_leased(lease, on_event)
        )
        result = runner.run(sources, facts, executor)
        return _record_render(store, run_dir, placement, result, plugins)


def _record_render(
    store: ArtifactStore,
    run_dir: Path,
    placement: Path,
    result: RunResult,
    plugins: tuple[str, ...],
) -> tuple[RunResult, dict[str, Any]]:
    """Export a render's files and append its entry to the run's report.json."""
    report_path = run_dir / "report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {"renders": []}
    index = len(report.get("renders", []))
    rendered = {k: v for k, v in result.artifacts.items() if k.startswith("render")}
    export_artifacts(store, rendered, run_dir, index, plugins)
    figures = render_figures(result)
    entry = {
        "placement": str(placement),
        "ok": result.ok,
        "stages": [o.to_json() for o in result.outcomes],
        **(figures or {}),
    }
    report.setdefault("renders", []).append(entry)
    _write_json_atomic(report_path, report)
    return result, entry
