"""Checks without a server (issue 7): the checked-in OpenAPI document matches the app; the
Alembic migrations build exactly the models' schema on SQLite and PostgreSQL; docker/ is
consistent with the code (no Docker engine runs here, so the files are parsed and their
commands fed to the real CLI parser); pinned dependency floors; the small pure helpers
(image headers, JSON depth, webhook signatures, back-off, keys)."""

from __future__ import annotations

import json
import random
import re
import shlex
import time
import tomllib
from importlib.metadata import version
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import yaml
from sqlalchemy import create_engine

from relight.service import db as db_mod
from relight.service.auth import KeyVerifier, create_key, revoke_key, store_key
from relight.service.db import Base, Database, migrate
from relight.service.imagehdr import image_sizes
from relight.service.limits import json_depth
from relight.service.server import openapi_document
from relight.service.settings import settings_from
from relight.service.webhooks import backoff_seconds, sign, verify_signature
from tests import test_service_harness as harness

REPO = Path(__file__).resolve().parents[1]
postgres_admin = harness.postgres_admin


def test_checked_in_openapi_matches_the_app():
    checked_in = json.loads((REPO / "docs" / "openapi.json").read_text())
    assert checked_in == json.loads(json.dumps(openapi_document())), (
        "docs/openapi.json is stale: "
        "run `python -m relight.service.server openapi docs/openapi.json`"
    )
    ids = [op["operationId"] for path in checked_in["paths"].values() for op in path.values()]
    assert len(ids) == len(set(ids)) == 20
    for name in ("JobCreate", "JobPublic", "JobsPublic", "ErrorPublic", "Render"):
        assert name in checked_in["components"]["schemas"]


def _schema_diff(url: str) -> list:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    migrate(url)
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return compare_metadata(MigrationContext.configure(conn), Base.metadata)
    finally:
        engine.dispose()


def test_migrations_build_the_models_schema_on_sqlite(tmp_path):
    from alembic.script import ScriptDirectory

    url = f"sqlite:///{tmp_path / 'm.db'}"
    cfg = db_mod.alembic_config(url)
    assert ScriptDirectory.from_config(cfg).get_current_head() == db_mod.HEAD_REVISION
    assert _schema_diff(url) == []
    assert db_mod.current_revision(url) == db_mod.HEAD_REVISION
    with Database(url).engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"


def test_migrations_build_the_models_schema_on_postgresql(postgres_admin):
    url, drop = harness.create_pg_database()
    try:
        assert _schema_diff(url) == []
        migrate(url)  # a second start is a no-op
    finally:
        drop()


def _cli(command: list[str]):
    from relight.service.cli import build_parser

    return build_parser().parse_args(command[1:])


def test_compose_file_is_consistent_with_the_code():
    compose = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) >= {"api", "scheduler", "worker", "postgres"}
    api = _cli(services["api"]["command"])
    assert api.command == "serve" and api.host == "0.0.0.0"
    settings = settings_from(api, env={})
    assert settings.database_url.startswith("postgresql+psycopg://")
    db = urlsplit(api.database)
    pg = services["postgres"]["environment"]
    assert (db.hostname, db.username, db.password, db.path[1:]) == (
        "postgres",
        pg["POSTGRES_USER"],
        pg["POSTGRES_PASSWORD"],
        pg["POSTGRES_DB"],
    )
    scheduler = services["scheduler"]["command"]
    port = scheduler[scheduler.index("--port") + 1]
    assert api.executor == f"dask://scheduler:{port}"
    assert services["worker"]["command"][:3] == ["dask", "worker", f"tcp://scheduler:{port}"]
    assert f"{api.port}:{api.port}" in services["api"]["ports"]
    # the artifact store is at the same path in every container that runs stages
    mounts = {
        name: dict(v.split(":")[::-1] for v in services[name]["volumes"])
        for name in ("api", "worker")
    }
    assert mounts["api"][str(api.data)] == mounts["worker"][str(api.data)]
    allowed = services["scheduler"]["environment"]["DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES"]
    assert int(allowed) + 1 == settings.max_worker_crashes


def test_dockerfile_is_consistent_with_the_code():
    lines = (REPO / "docker" / "Dockerfile").read_text().splitlines()
    instructions = [line for line in lines if line and not line.startswith((" ", "#"))]
    copies = [shlex.split(line)[1:-1] for line in instructions if line.startswith("COPY ")]
    for sources in copies:
        for source in sources:
            if source != "README.md":  # written by the lead for the top level
                assert (REPO / source).exists(), source
    cmd = json.loads(next(line for line in instructions if line.startswith("CMD "))[4:])
    args = _cli(cmd)
    assert args.command == "serve" and str(args.data) == "/data"
    expose = next(line for line in instructions if line.startswith("EXPOSE "))
    assert int(expose.split()[1]) == args.port
    assert any(line.startswith("FROM python:3.11") for line in instructions)


def test_dependency_pins_include_the_advisory_fixes():
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]

    def parts(text: str) -> tuple[int, ...]:
        return tuple(int(x) for x in re.findall(r"\d+", text)[:3])

    def floor(name: str) -> tuple[int, ...]:
        spec = next(d for d in deps if re.match(rf"{name}\b", d))
        return parts(spec.split(">=")[1].split(",")[0])

    assert floor("python-multipart") >= (0, 0, 32)
    assert parts(version("python-multipart")) >= (0, 0, 32)
    assert floor("starlette") >= (0, 47)
    assert parts(version("starlette")) >= (0, 47)


# ---- pure helpers ------------------------------------------------------------------------
def test_image_sizes_from_headers_of_real_files(shared_data, example_room):
    bundle = example_room / "bundle" / "photos"
    assert image_sizes(bundle / "view0.exr") == ("exr", [(320, 240)])
    assert image_sizes(bundle / "view0_bracket0.png") == ("png", [(320, 240)])
    memorial = shared_data / "hdr_brackets" / "memorial_debevec"
    pngs = sorted(memorial.glob("*.png"))
    assert pngs and image_sizes(pngs[0]) == ("png", [(512, 768)])
    hdr = next(memorial.glob("*.hdr"))  # starts with a VIEW= line
    assert image_sizes(hdr) == ("hdr", [(512, 768)])
    assert image_sizes(example_room / "bundle" / "scene.json") is None


def test_json_depth_counts_nesting_and_ignores_brackets_in_strings():
    assert json_depth(b"[]") == 1
    assert json_depth(b'{"a": [[{"b": 1}]]}') == 4
    assert json_depth(b'{"a": "[[[[[[", "b": "\\"[["}') == 1
    assert json_depth(b"[" * 10_000 + b"]" * 10_000) == 10_000


def test_webhook_signatures_reject_tampering_and_replays():
    body = b'{"event": "job.succeeded"}'
    header = sign("s" * 20, body)
    assert verify_signature("s" * 20, header, body)
    assert not verify_signature("s" * 20, header, body + b" ")
    assert not verify_signature("t" * 20, header, body)
    old = sign("s" * 20, body, int(time.time()) - 3600)
    assert not verify_signature("s" * 20, old, body, tolerance_s=300)
    assert not verify_signature("s" * 20, "garbage", body)


def test_backoff_doubles_with_jitter_and_is_capped():
    rng = random.Random(3)
    delays = [backoff_seconds(n, 2.0, 60.0, rng) for n in range(1, 10)]
    for n, delay in enumerate(delays, start=1):
        nominal = min(2.0 * 2 ** (n - 1), 60.0)
        assert 0.8 * nominal <= delay <= 1.2 * nominal
    assert max(delays) <= 72.0


def test_keys_are_salted_hashes_and_revocable(tmp_path):
    url = f"sqlite:///{tmp_path / 'k.db'}"
    migrate(url)
    database = Database(url)
    key = create_key(database, "dana")
    with database.session() as session:
        store_key(session, "erin", "bootstrap-key-0123456789")
    verifier = KeyVerifier(database, ttl=0)
    assert verifier.tenant_of(key) == "dana"
    assert verifier.tenant_of("bootstrap-key-0123456789") == "erin"
    assert verifier.tenant_of(key[:-1] + ("A" if key[-1] != "A" else "B")) is None
    assert revoke_key(database, key) and verifier.tenant_of(key) is None
    with pytest.raises(ValueError, match="tenant"):
        create_key(database, "bad tenant name")
    database.dispose()


def test_settings_parse_the_environment_once():
    env = {
        "RELIGHT_BOOTSTRAP_KEYS": "a=0123456789abcdef,b=fedcba9876543210",
        "RELIGHT_LIMIT_MAX_IMAGE_PIXELS": "1000",
        "RELIGHT_EXECUTOR": "dask://h:1",
    }
    settings = settings_from(env=env, data=Path("/tmp/x"))
    assert settings.bootstrap_keys == {"a": "0123456789abcdef", "b": "fedcba9876543210"}
    assert settings.limits.max_image_pixels == 1000 and settings.executor == "dask://h:1"
    assert settings.database_url == "sqlite:////tmp/x/relight.db"
    with pytest.raises(ValueError, match="16"):
        settings_from(env={"RELIGHT_BOOTSTRAP_KEYS": "a=short"}, data=Path("/tmp/x"))
