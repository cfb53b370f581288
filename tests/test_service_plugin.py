"""A stage plugin for the service tests (no tests here): ``toy_crash`` follows ``toy_c`` in
the toy DAG and, when asked, kills its own worker process with SIGKILL, to check that a
stage that kills its worker three times fails its job with that reason, or logs a warning
and makes numpy warn (the worker's structured log lines). Its bundle check kills the
checker process on a marker file (a decoder crashing on a hostile file).

Servers started by the service tests load ``RELIGHT_PLUGINS=tests.toy_stages,
tests.test_service_plugin``.
"""

from __future__ import annotations

import json
import logging
import os
import signal

import numpy as np
from pydantic import Field

from relight.pipeline.bundle import Bundle, Problem, register_bundle_check
from relight.pipeline.stage import StageContext, StageParams, stage


class ToyCrashParams(StageParams):
    crash: bool = Field(False, description="SIGKILL the worker process running this stage")
    warn: bool = Field(False, description="log a warning and overflow a numpy float")


@stage(
    name="toy_crash",
    version="1",
    inputs={"c": "toy.c"},
    outputs=("toy.crash",),
    params=ToyCrashParams,
)
def toy_crash(ctx: StageContext) -> None:
    """Kill the worker when asked, else write a small file."""
    if ctx.params.crash:
        os.kill(os.getpid(), signal.SIGKILL)
    if ctx.params.warn:
        logging.getLogger(__name__).warning("toy_crash was asked to warn")
        np.float64(1e308) * np.float64(10.0)  # RuntimeWarning: overflow encountered
    (ctx.output("toy.crash") / "crash.json").write_text(json.dumps({"crashed": False}))


@register_bundle_check("toy_checker_crash")
def check_crashes_on_marker(bundle: Bundle) -> list[Problem]:
    """A file check that dies like a decoder on a hostile file: SIGKILL when the bundle holds
    ``crash-the-checker``; ``$TOY_CHECK_MARKER`` (a file) records the pid of each check."""
    if (bundle.root / "crash-the-checker").exists():
        os.kill(os.getpid(), signal.SIGKILL)
    marker = os.environ.get("TOY_CHECK_MARKER")
    if marker:
        with open(marker, "a") as f:
            f.write(f"{os.getpid()}\n")
    return []
