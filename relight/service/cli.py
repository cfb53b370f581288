"""``relight``: the command line.

    relight validate BUNDLE            every problem of a bundle, each naming the key or file
    relight plan BUNDLE                what a run would run, find cached or skip, and why
    relight run BUNDLE --out DIR       the whole DAG; writes what the bundle spec says
    relight render RUN_DIR --placement FILE
                                       a new insertion from a finished run (upstream cached)
    relight export {usd,blender} RUN_DIR [--out DIR]
                                       the room as a USD stage or a Blender script
    relight schema                     the JSON Schema of scene.json
    relight serve                      the REST service

``--set STAGE.PARAM=VALUE`` overrides a stage parameter (``relight options`` lists them);
``--cache DIR`` chooses the artifact store (default ``$RELIGHT_CACHE`` or ~/.cache/relight).
Bad input exits with status 2 and a message, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from relight.pipeline.bundle import BundleError, open_bundle
from relight.pipeline.executor import DEFAULT_PLUGINS, load_plugins, make_executor, plugin_stages
from relight.pipeline.export_run import export_run
from relight.pipeline.manifest import Manifest
from relight.pipeline.params import ParamError, describe_params, parse_overrides, resolve_params
from relight.pipeline.runner import RunResult, StageOutcome
from relight.pipeline.workflow import plan_bundle, render_run, run_bundle
from relight.service.logs import configure, configure_worker_plain

EXIT_BAD_INPUT = 2
EXIT_FAILED = 1
EXIT_INCOMPLETE = 3
"""Exit status when the only failures are stages not implemented yet."""


def _only_missing(report: dict[str, Any]) -> bool:
    failed = [s for s in report["stages"] if s["status"] == "failed"]
    return bool(failed) and all(s["stage"] in report.get("missing_stages", []) for s in failed)


class Progress:
    """A bar per stage on a terminal (tqdm), plain lines otherwise."""

    def __init__(self, stream: Any = sys.stderr) -> None:
        self.stream = stream
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.bars: dict[str, Any] = {}

    def stage_progress(self, stage: str, fraction: float, message: str) -> None:
        if self.tty:
            from tqdm import tqdm

            bar = self.bars.get(stage)
            if bar is None:
                bar = self.bars[stage] = tqdm(total=1000, desc=stage, file=self.stream, leave=True)
            bar.n = int(fraction * 1000)
            bar.set_postfix_str(message[:40], refresh=True)
        else:
            print(f"  {stage}: {fraction * 100:5.1f}% {message}", file=self.stream, flush=True)

    def event(self, outcome: StageOutcome) -> None:
        bar = self.bars.pop(outcome.name, None)
        if bar is not None:
            bar.n = 1000
            bar.close()
        if outcome.status == "failed":  # its own message, not the reason it ran
            line = f"{outcome.name:22s} {outcome.status:9s} {outcome.error or outcome.reason}"
        else:
            line = f"{outcome.name:22s} {outcome.status:9s} {outcome.reason}"
        if outcome.status in ("ran", "cached"):
            line += f" ({outcome.seconds:.2f} s)"
        print(line, file=self.stream, flush=True)


def blocked_by(
    report_stages: list[dict[str, Any]], plugins: tuple[str, ...]
) -> dict[str, list[str]]:
    """Each failed stage -> the stages that did not run because of it (directly or through
    another stage that did not run), in the run's order."""
    specs = plugin_stages(plugins)
    producer = {artifact: spec.name for spec in specs.values() for artifact in spec.outputs}
    status = {s["stage"]: s["status"] for s in report_stages}
    causes: dict[str, set[str]] = {}
    for row in report_stages:
        name = row["stage"]
        if row["status"] == "failed":
            causes[name] = {name}
        elif row["status"] == "not run" and name in specs:
            ups = {producer.get(a) for a in specs[name].all_inputs.values()}
            causes[name] = set().union(
                *(causes.get(u, set()) for u in ups if u and status.get(u) in ("failed", "not run"))
            )
    return {
        failed: [
            s["stage"]
            for s in report_stages
            if s["status"] == "not run" and failed in causes.get(s["stage"], set())
        ]
        for failed in (s["stage"] for s in report_stages if s["status"] == "failed")
    }


def print_failures(report: dict[str, Any], plugins: tuple[str, ...], stream: Any) -> None:
    """The last lines of a failed run: every failed stage's message and what it blocked."""
    errors = {s["stage"]: s.get("error") or s.get("reason", "") for s in report["stages"]}
    blocked = blocked_by(report["stages"], plugins)
    if not blocked:
        return
    print(f"run failed: {len(blocked)} stage(s)", file=stream)
    for stage, downstream in blocked.items():
        message = str(errors[stage]).removeprefix(f"{stage}: ")
        print(f"  {stage} failed: {message}", file=stream)
        if downstream:
            print(f"    blocked: {', '.join(downstream)}", file=stream)


def _print_plan(result: RunResult) -> None:
    for o in result.outcomes:
        print(f"{o.name:22s} {o.status:9s} {o.reason}")


def _overrides(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The ``--set`` overrides, checked against every stage's parameters before any work
    (an unknown stage or parameter is a ParamError that lists the valid ones)."""
    overrides = parse_overrides(args.set or [])
    resolve_params(plugin_stages(), overrides)
    return overrides


def cmd_validate(args: argparse.Namespace) -> int:
    load_plugins()
    with open_bundle(args.bundle) as bundle:
        m = bundle.manifest
        print(f"{args.bundle}: valid {m.format} bundle, {len(m.views)} view(s)")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    result = plan_bundle(args.bundle, args.cache, _overrides(args))
    _print_plan(result)
    return 0


def _summary(report: dict[str, Any], out: Path) -> None:
    missing = report.get("missing_stages", [])
    if missing:
        print(f"stages not implemented yet: {', '.join(missing)}", file=sys.stderr)
        print("(their outputs, and everything downstream of them, are missing)", file=sys.stderr)
    print(f"results in {out.resolve()}: {', '.join(report.get('files', [])) or 'no files'}")


def cmd_run(args: argparse.Namespace) -> int:
    progress = Progress()
    executor = make_executor(
        args.executor, progress.stage_progress, args.workers, worker_init=configure_worker_plain
    )
    try:
        result, report = run_bundle(
            args.bundle, args.out, executor, args.cache, _overrides(args), on_event=progress.event
        )
    finally:
        executor.shutdown()
    _summary(report, args.out)
    print_failures(report, DEFAULT_PLUGINS, sys.stderr)
    if result.ok:
        return 0
    return EXIT_INCOMPLETE if _only_missing(report) else EXIT_FAILED


def cmd_render(args: argparse.Namespace) -> int:
    progress = Progress()
    executor = make_executor(
        args.executor, progress.stage_progress, args.workers, worker_init=configure_worker_plain
    )
    try:
        result, entry = render_run(args.run_dir, args.placement, executor, on_event=progress.event)
    finally:
        executor.shutdown()
    print(json.dumps({k: v for k, v in entry.items() if k != "stages"}, indent=1))
    print_failures({"stages": entry["stages"]}, DEFAULT_PLUGINS, sys.stderr)
    return 0 if result.ok else EXIT_FAILED


def cmd_export(args: argparse.Namespace) -> int:
    executor = make_executor(args.executor, Progress().stage_progress, workers=args.workers)
    out = args.out or args.run_dir / "export"
    try:
        written = export_run(args.run_dir, args.format, out, executor)
    finally:
        executor.shutdown()
    print(f"{args.format} export in {out.resolve()}: {', '.join(p.name for p in written)}")
    if args.blend:
        return _save_blend(args, out)
    return 0


def _save_blend(args: argparse.Namespace, out: Path) -> int:
    """Run the exported Blender script with a Python that has ``bpy`` to save ``room.blend``."""
    import os
    import subprocess

    python = args.bpy_python or os.environ.get("RELIGHT_BPY_PYTHON")
    if args.format != "blender" or not python:
        print("--blend needs the blender format and --bpy-python (or RELIGHT_BPY_PYTHON)",
              file=sys.stderr)  # fmt: skip
        return EXIT_BAD_INPUT
    blend = out / "room.blend"
    proc = subprocess.run(
        [python, str(out / "blender_scene.py"), "--save", str(blend)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    if proc.returncode != 0 or not blend.is_file():
        print(f"bpy could not save room.blend: {proc.stderr.strip()[-500:]}", file=sys.stderr)
        return EXIT_FAILED
    print(f"saved {blend.resolve()}")
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    print(json.dumps(Manifest.model_json_schema(), indent=1))
    return 0


def cmd_options(args: argparse.Namespace) -> int:
    for row in describe_params(plugin_stages()):
        rng = ""
        if row["minimum"] is not None or row["maximum"] is not None:
            rng = f" [{row['minimum']}, {row['maximum']}]"
        print(
            f"{row['stage']}.{row['name']} ({row['type']}, default {row['default']}{rng}): "
            f"{row['help']}"
        )
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from relight.service.server import serve  # the web stack only when serving

    return serve(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="relight", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--cache", type=Path, default=None, help="artifact store folder")
        p.add_argument("--set", action="append", metavar="STAGE.PARAM=VALUE", help="override")

    def execution(p: argparse.ArgumentParser) -> None:
        p.add_argument("--executor", default="local", help="inline, local or dask://HOST:PORT")
        p.add_argument("--workers", type=int, default=1, help="local worker processes")

    p = sub.add_parser("validate", help="check a bundle and report every problem")
    p.add_argument("bundle", type=Path)
    p.set_defaults(func=cmd_validate)
    p = sub.add_parser("plan", help="what would run, be cached or be skipped, and why")
    p.add_argument("bundle", type=Path)
    common(p)
    p.set_defaults(func=cmd_plan)
    p = sub.add_parser("run", help="run the whole pipeline on a bundle")
    p.add_argument("bundle", type=Path)
    p.add_argument("--out", type=Path, required=True, help="run directory to write")
    common(p)
    execution(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("render", help="a new object insertion from a finished run")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--placement", type=Path, required=True, help="JSON: the render section")
    execution(p)  # the run's store and parameters are those of RUN_DIR
    p.set_defaults(func=cmd_render)
    p = sub.add_parser("export", help="the room of a finished run for Blender or USD tools")
    p.add_argument("format", choices=("usd", "blender"))
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, default=None, help="folder (default RUN_DIR/export)")
    p.add_argument("--blend", action="store_true", help="also save room.blend (needs bpy)")
    p.add_argument("--bpy-python", default=None, help="a Python with bpy (or RELIGHT_BPY_PYTHON)")
    execution(p)
    p.set_defaults(func=cmd_export)
    p = sub.add_parser("schema", help="print the JSON Schema of scene.json")
    p.set_defaults(func=cmd_schema)
    p = sub.add_parser("options", help="list every stage parameter")
    p.set_defaults(func=cmd_options)
    p = sub.add_parser("serve", help="start the REST service")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data", type=Path, default=Path("relight-data"), help="service data folder")
    p.add_argument("--database", default=None, help="SQLAlchemy URL (default SQLite in --data)")
    p.add_argument("--executor", default="local", help="local or dask://HOST:PORT")
    p.add_argument(
        "--create-key",
        metavar="TENANT",
        default=None,
        help="print a new API key for TENANT and exit",
    )
    p.add_argument(
        "--workers", type=int, default=None, help="local stage worker processes (default 2)"
    )
    p.set_defaults(func=cmd_serve)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # plain lines on stderr; Python warnings as `WARNING py.warnings: Category: message`
    configure(json_lines=False, level=logging.DEBUG if args.verbose else logging.WARNING)
    try:
        command: Callable[[argparse.Namespace], int] = args.func
        return command(args)
    except BundleError as exc:
        print(f"invalid bundle: {len(exc.problems)} problem(s)", file=sys.stderr)
        for problem in exc.problems:
            print(f"  {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ParamError as exc:
        print(f"invalid parameter: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
