"""Helpers and fixtures for the service tests (no tests here): a real server (``relight
serve``: uvicorn in a subprocess on a free loopback port), HTTP clients with httpx, toy
bundles as zips, a throw-away PostgreSQL database, a real Dask ``LocalCluster``.

Test modules import the fixtures they use from here."""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.test_engine import write_toy_bundle

REPO = Path(__file__).resolve().parents[1]
TOY_PLUGINS = "tests.toy_stages,tests.test_service_plugin"
KEYS = {"alice": "alice-key-0123456789abcdef", "bob": "bob-key-0123456789abcdef"}
TERMINAL = ("succeeded", "failed", "cancelled")
PG_ADMIN = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``relight serve`` in its own process group (so SIGKILL takes its workers too)."""

    def __init__(
        self,
        data: Path,
        database: str | None = None,
        executor: str = "local",
        env: dict[str, str] | None = None,
    ) -> None:
        self.data = data
        self.database = database
        self.executor = executor
        self.extra_env = dict(env or {})
        self.port = free_port()
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = data.parent / f"{data.name}-server.log"
        self.starts = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update(
            RELIGHT_PLUGINS=TOY_PLUGINS,
            RELIGHT_BOOTSTRAP_KEYS=",".join(f"{t}={k}" for t, k in KEYS.items()),
            RELIGHT_WEBHOOK_ALLOW_PRIVATE="1",
            RELIGHT_POLL_SECONDS="0.2",
            RELIGHT_HEARTBEAT_SECONDS="0.5",
            RELIGHT_WEBHOOK_BACKOFF_SECONDS="0.3",
            PYTHONPATH=str(REPO) + os.pathsep + env.get("PYTHONPATH", ""),
        )
        env.update(self.extra_env)
        return env

    def start(self, timeout: float = 60) -> Server:
        cmd = [sys.executable, "-m", "relight.service.cli", "serve", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), "--data", str(self.data), "--executor", self.executor]
        if self.database:
            cmd += ["--database", self.database]
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, env=self.env(), stdout=log, stderr=log, start_new_session=True
        )
        log.close()
        self.starts += 1
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}):\n{self.log_text()}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.kill()
        raise RuntimeError(f"server did not start in {timeout} s:\n{self.log_text()}")

    def kill(self) -> None:
        """SIGKILL the server and its worker processes."""
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                pass
        self.kill()

    def children(self) -> list[int]:
        """The server's child processes (its stage workers)."""
        if self.proc is None:
            return []
        pids = []
        for task in Path(f"/proc/{self.proc.pid}/task").glob("*"):
            try:
                pids += [int(p) for p in (task / "children").read_text().split()]
            except OSError:
                continue
        return pids

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")[-6000:] if self.log_path.exists() else ""

    def client(self, tenant: str = "alice", timeout: float = 30) -> httpx.Client:
        headers = {"X-API-Key": KEYS[tenant]} if tenant else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=timeout)


def zip_dir(root: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(root.rglob("*")):
            if path.is_file():
                zf.write(path, path.relative_to(root).as_posix())
    return buf.getvalue()


def toy_zip(render: bool = True, views: int = 1) -> bytes:
    """A toy bundle (tests/test_engine.py's) as zip bytes; ``views`` > 1 changes its content."""
    with tempfile.TemporaryDirectory() as tmp:
        root = write_toy_bundle(Path(tmp) / "b", render=render)
        if views > 1:
            manifest = json.loads((root / "scene.json").read_text())
            manifest["views"] = [
                {"name": f"view{i}", "hdr": "photos/view0.exr"} for i in range(views)
            ]
            (root / "scene.json").write_text(json.dumps(manifest))
        return zip_dir(root)


def submit(
    client: httpx.Client,
    bundle: bytes,
    params: dict[str, Any] | None = None,
    key: str | None = None,
    **fields: str,
) -> httpx.Response:
    data = dict(fields)
    if params is not None:
        data["params"] = json.dumps(params)
    headers = {"Idempotency-Key": key} if key else {}
    return client.post(
        "/v1/jobs",
        files={"bundle": ("scene.zip", bundle, "application/zip")},
        data=data,
        headers=headers,
    )


def wait_job(client: httpx.Client, job_id: str, timeout: float = 60) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in TERMINAL:
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['state']} after {timeout} s: {job}")
        time.sleep(0.1)


def wait_render(client: httpx.Client, job_id: str, render_id: str, timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        render = client.get(f"/v1/jobs/{job_id}/renders/{render_id}").json()
        if render["state"] in ("succeeded", "failed"):
            return render
        if time.monotonic() > deadline:
            raise AssertionError(f"render {render_id} still {render['state']}: {render}")
        time.sleep(0.1)


def statuses(resource: dict[str, Any]) -> dict[str, str]:
    return {s["name"]: s["status"] for s in resource["stages"]}


# ---- PostgreSQL and Dask ---------------------------------------------------------------
def _pg_reachable() -> str | None:
    try:
        import psycopg

        with psycopg.connect(
            "host=127.0.0.1 port=5432 user=postgres dbname=postgres", connect_timeout=3
        ):
            return None
    except Exception as exc:  # any failure means: skip
        return f"{type(exc).__name__}: {exc}"


@pytest.fixture(scope="session")
def postgres_admin() -> str:
    """The local PostgreSQL server's admin URL (skips when it is unreachable)."""
    why = _pg_reachable()
    if why:
        pytest.skip(f"PostgreSQL at 127.0.0.1:5432 (user postgres) unreachable: {why}")
    return PG_ADMIN


def create_pg_database() -> tuple[str, Any]:
    """A throw-away database; returns (URL, drop function)."""
    import psycopg

    name = f"relight_test_{uuid.uuid4().hex[:12]}"
    dsn = "host=127.0.0.1 port=5432 user=postgres dbname=postgres"
    with psycopg.connect(dsn, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')

    def drop() -> None:
        with psycopg.connect(dsn, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    return f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}", drop


@pytest.fixture(scope="session")
def dask_cluster() -> Iterator[str]:
    """A real distributed.LocalCluster (threads, in this process); yields dask://HOST:PORT."""
    try:
        from distributed import LocalCluster

        cluster = LocalCluster(
            n_workers=1,
            threads_per_worker=2,
            processes=False,
            protocol="tcp",
            host="127.0.0.1",
            dashboard_address=None,
            scheduler_port=0,
        )
    except Exception as exc:
        pytest.skip(f"Dask LocalCluster could not start: {type(exc).__name__}: {exc}")
    address = cluster.scheduler_address.removeprefix("tcp://")
    try:
        yield f"dask://{address}"
    finally:
        cluster.close()


BACKENDS = [("sqlite", "local"), ("postgres", "local"), ("sqlite", "dask"), ("postgres", "dask")]


@pytest.fixture(scope="module", params=BACKENDS, ids=[f"{d}-{e}" for d, e in BACKENDS])
def backend_server(request: pytest.FixtureRequest, tmp_path_factory) -> Iterator[Server]:
    """The same tests on SQLite and PostgreSQL, with the local and the Dask executor."""
    database, executor = request.param
    drop = None
    url = None
    if database == "postgres":
        request.getfixturevalue("postgres_admin")
        url, drop = create_pg_database()
    exec_name = request.getfixturevalue("dask_cluster") if executor == "dask" else "local"
    server = Server(tmp_path_factory.mktemp(f"{database}-{executor}"), url, exec_name)
    try:
        server.start()
        yield server
    finally:
        server.stop()
        if drop is not None:
            drop()


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[Server]:
    """One SQLite + local-pool server for a test module."""
    srv = Server(tmp_path_factory.mktemp("server") / "data").start()
    try:
        yield srv
    finally:
        srv.stop()
