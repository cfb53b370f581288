"""Benchmark of the REST service: job-status latency (p50/p99) under 50 concurrent pollers,
and a render request's overhead over the bare insertion call.

Starts a real server (``relight serve``, SQLite, local pool) on a free loopback port, runs
one job, then

1. 50 asyncio pollers ``GET /v1/jobs/{id}`` for ``SECONDS`` each; prints p50/p99 latency
   and requests/second, and the same for ``/healthz`` (one ``SELECT 1``: the floor set by
   the machine, uvicorn and the client);
2. ``RENDERS`` renders, each timed from ``POST .../renders`` to the moment polling sees it
   succeeded, against the same ``render_run`` called in this process on a copy of the
   job's run directory (inline executor): the difference is the service's overhead
   (HTTP, database, queueing, worker dispatch, polling).

Uses the example room and the real DAG when every stage is implemented, else the toy DAG
of ``tests/toy_stages.py`` (the overhead is then almost all of the time). Run with
``.venv/bin/python bench/service.py [POLLERS] [SECONDS]``.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relight.pipeline.executor import InlineExecutor  # noqa: E402
from relight.pipeline.workflow import render_run  # noqa: E402
from tests.test_service_e2e import unimplemented_stages  # noqa: E402
from tests.test_service_harness import (  # noqa: E402
    Server,
    submit,
    toy_zip,
    wait_job,
    zip_dir,
)

ROOM = Path(__file__).resolve().parents[2] / "shared" / "data" / "scenes" / "example-room"
RENDERS = 8
POLL_S = 0.005


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100 * (len(ordered) - 1))))]


async def poll(url: str, headers: dict[str, str], path: str, pollers: int, seconds: float):
    latencies: list[float] = []
    limits = httpx.Limits(max_connections=pollers, max_keepalive_connections=pollers)
    async with httpx.AsyncClient(base_url=url, headers=headers, limits=limits, timeout=30) as c:

        async def poller() -> None:
            deadline = time.perf_counter() + seconds
            while time.perf_counter() < deadline:
                start = time.perf_counter()
                response = await c.get(path)
                latencies.append(time.perf_counter() - start)
                assert response.status_code == 200

        await asyncio.gather(*(poller() for _ in range(pollers)))
    return latencies


def placement_for(real: bool, i: int) -> dict:
    if real:
        render = json.loads((ROOM / "bundle" / "scene.json").read_text())["render"]
        render["objects"][0]["transform"][0][3] += 0.05 * (i + 1)
        return render
    albedo = [round(0.1 + 0.1 * (i % 8), 2), 0.5, 0.5]
    return {
        "view": "view0",
        "objects": [{"name": "cube", "mesh": "objects/cube.obj", "albedo": albedo}],
    }


def main(pollers: int = 50, seconds: float = 10.0) -> None:
    real = ROOM.is_dir() and not unimplemented_stages()
    tmp = Path(tempfile.mkdtemp(prefix="relight-bench-"))
    env = {"RELIGHT_PLUGINS": "stages"} if real else {}
    server = Server(tmp / "data", env=env).start()
    try:
        client = server.client(timeout=600)
        bundle = zip_dir(ROOM / "bundle") if real else toy_zip()
        job = wait_job(client, submit(client, bundle).json()["id"], timeout=3600)
        assert job["state"] == "succeeded", job["error"]
        dag = "real DAG, example room" if real else "toy DAG (real stages not implemented yet)"
        print(f"service benchmark ({dag}), server {server.url}")

        print(f"{pollers} concurrent pollers for {seconds:.0f} s each:")
        for what, path in (
            ("job status", f"/v1/jobs/{job['id']}"),
            ("/healthz (floor)", "/healthz"),
        ):
            latencies = asyncio.run(poll(server.url, dict(client.headers), path, pollers, seconds))
            ms = [x * 1000 for x in latencies]
            print(
                f"  {what:17s} {len(ms) / seconds:6.0f} req/s   latency p50 "
                f"{percentile(ms, 50):7.1f} ms  p99 {percentile(ms, 99):7.1f} ms"
            )

        run_dir = server.data / "jobs" / job["id"] / "run"
        bare, end_to_end, in_server = [], [], []
        for i in range(RENDERS):
            placement = placement_for(real, i)
            copy = tmp / f"bare-{i}"
            shutil.copytree(run_dir, copy)
            mesh_dir = server.data / "jobs" / job["id"] / "bundle"
            (copy / "placement.json").write_text(json.dumps(placement))
            for obj in placement["objects"]:
                target = copy / obj["mesh"]
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(mesh_dir / obj["mesh"], target)
            start = time.perf_counter()
            render_run(copy, copy / "placement.json", InlineExecutor())
            bare.append(time.perf_counter() - start)

            placement = placement_for(real, i + RENDERS)  # not cached by the bare run
            start = time.perf_counter()
            created = client.post(f"/v1/jobs/{job['id']}/renders", json=placement).json()
            render = poll_render(client, job["id"], created["id"])
            end_to_end.append(time.perf_counter() - start)
            in_server.append(render["run_seconds"])
        b, e, s = (statistics.median(x) * 1000 for x in (bare, end_to_end, in_server))
        print(f"render request vs bare insertion call (median of {RENDERS}):")
        print(f"  bare render_run (inline, this process) {b:8.1f} ms")
        print(f"  render_run inside the server           {s:8.1f} ms")
        print(f"  POST -> succeeded seen by polling       {e:8.1f} ms")
        print(f"  overhead over the bare call             {e - b:8.1f} ms")
    finally:
        server.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def poll_render(client: httpx.Client, job_id: str, render_id: str) -> dict:
    while True:
        render = client.get(f"/v1/jobs/{job_id}/renders/{render_id}").json()
        if render["state"] in ("succeeded", "failed"):
            assert render["state"] == "succeeded", render["error"]
            return render
        time.sleep(POLL_S)


if __name__ == "__main__":
    args = sys.argv[1:]
    main(int(args[0]) if args else 50, float(args[1]) if len(args) > 1 else 10.0)
