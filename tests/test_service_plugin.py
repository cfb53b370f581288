"""A stage plugin for the service tests (no tests here): ``toy_crash`` follows ``toy_c`` in
the toy DAG and, when asked, kills its own worker process with SIGKILL, to check that a
stage that kills its worker three times fails its job with that reason.

Servers started by the service tests load ``RELIGHT_PLUGINS=tests.toy_stages,
tests.test_service_plugin``.
"""

from __future__ import annotations

import json
import os
import signal

from pydantic import Field

from relight.pipeline.stage import StageContext, StageParams, stage


class ToyCrashParams(StageParams):
    crash: bool = Field(False, description="SIGKILL the worker process running this stage")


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
    (ctx.output("toy.crash") / "crash.json").write_text(json.dumps({"crashed": False}))
