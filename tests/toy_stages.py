"""A small DAG of toy stages for testing the engine without the science.

toy_a (views -> toy.a) -> toy_b (toy.a -> toy.b) -> toy_c (toy.b, known_reflectance -> toy.c)

``toy_b`` keeps only the sign of ``toy_a``'s value, so changing ``toy_a.factor`` from 1 to 2
re-runs toy_a and toy_b but toy_b's bytes are identical and toy_c stays cached.
``toy_c`` can write a large file slowly and announce it (for the SIGKILL test).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from pydantic import Field

from relight.pipeline.stage import SceneFacts, StageContext, StageParams, stage


class ToyAParams(StageParams):
    factor: int = Field(1, description="multiplies the view count")


@stage(
    name="toy_a",
    version="1",
    inputs={"views": "scene.views"},
    outputs=("toy.a",),
    params=ToyAParams,
)
def toy_a(ctx: StageContext) -> None:
    """Count the views, times a factor."""
    views = json.loads((ctx.input("views") / "views.json").read_text())["views"]
    (ctx.output("toy.a") / "a.json").write_text(
        json.dumps({"value": ctx.params.factor * len(views)})
    )
    ctx.progress(1.0, "counted")


@stage(name="toy_b", version="1", inputs={"a": "toy.a"}, outputs=("toy.b",))
def toy_b(ctx: StageContext) -> None:
    """Keep the sign of a."""
    value = json.loads((ctx.input("a") / "a.json").read_text())["value"]
    (ctx.output("toy.b") / "b.json").write_text(json.dumps({"positive": value > 0}))


class ToyCParams(StageParams):
    megabytes: int = Field(1, ge=0)
    seconds: float = Field(0.0, ge=0)


@stage(
    name="toy_c",
    version="1",
    inputs={"b": "toy.b", "known": "known_reflectance"},
    outputs=("toy.c",),
    params=ToyCParams,
)
def toy_c(ctx: StageContext) -> None:
    """Write ``megabytes`` of data over ``seconds``; touches $TOY_MARKER when it starts."""
    marker = os.environ.get("TOY_MARKER")
    out = ctx.output("toy.c") / "big.bin"
    chunks = max(ctx.params.megabytes, 1)
    with open(out, "wb") as f:
        for i in range(chunks):
            f.write(bytes([i % 256]) * (1 << 20) if ctx.params.megabytes else b"")
            f.flush()
            if marker and i == 0:
                Path(marker).write_text("writing")
            time.sleep(ctx.params.seconds / chunks)


def _needs_render(facts: SceneFacts) -> str | None:
    return None if "render.request" in facts.provided else "no render in the bundle"


@stage(
    name="toy_render",
    version="1",
    inputs={"c": "toy.c", "request": "render.request"},
    outputs=("toy.render",),
    needed=_needs_render,
)
def toy_render(ctx: StageContext) -> None:
    """Copy the render request."""
    request = (ctx.input("request") / "request.json").read_text()
    (ctx.output("toy.render") / "request.json").write_text(request)
