"""``relight serve``: run the API with uvicorn, or manage keys.

    relight serve [--host H] [--port P] [--data DIR] [--database URL] [--executor E]
    relight serve --data DIR --create-key TENANT     print a new API key and exit

One uvicorn process per instance: the runner lives in it (several instances may share one
PostgreSQL database and artifact store; each takes queued jobs).
``python -m relight.service.server openapi [FILE]`` writes the OpenAPI document
(docs/openapi.json).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from relight.service.settings import Settings, settings_from

log = logging.getLogger(__name__)


def create_key_for(settings: Settings, tenant: str) -> str:
    """A new API key for ``tenant`` (migrating the database first)."""
    from relight.service.auth import create_key
    from relight.service.db import Database, migrate

    settings.data.mkdir(parents=True, exist_ok=True)
    migrate(settings.database_url)
    db = Database(settings.database_url)
    try:
        return create_key(db, tenant)
    finally:
        db.dispose()


def _graceful_server_class() -> type[Any]:
    """uvicorn's Server, except that a SIGTERM is a requested stop: uvicorn drains the
    in-flight requests (up to ``timeout_graceful_shutdown``), the lifespan stops the runner
    and its workers, and the process exits 0 (uvicorn would re-raise the signal, exit 143)."""
    import uvicorn

    class GracefulServer(uvicorn.Server):
        def handle_exit(self, sig: int, frame: Any) -> None:
            if sig == signal.SIGTERM and not self.should_exit:
                log.info("SIGTERM: draining requests, stopping workers")
            super().handle_exit(sig, frame)
            captured = getattr(self, "_captured_signals", None)
            if isinstance(captured, list):
                captured[:] = [s for s in captured if s != signal.SIGTERM]

    return GracefulServer


def serve(args: argparse.Namespace) -> int:
    """Entry point of ``relight serve`` (args: host, port, data, database, executor,
    and optionally create_key)."""
    settings = settings_from(args)
    tenant = getattr(args, "create_key", None)
    if tenant:
        from relight.service.auth import InvalidTenant

        try:
            key = create_key_for(settings, tenant)
        except InvalidTenant as exc:
            print(f"invalid tenant: {exc}", file=sys.stderr)
            return 2
        print(key)
        return 0
    import uvicorn

    from relight.service.app import create_app
    from relight.service.logs import configure

    configure(json_lines=True)  # JSON lines on stderr: ours, uvicorn's, Python warnings
    app = create_app(settings)
    server_class = _graceful_server_class()
    config = uvicorn.Config(
        app,
        host=args.host,
        port=args.port,
        log_level="warning",
        log_config=None,  # uvicorn's loggers propagate to the JSON handler
        access_log=False,  # relight.service.access writes the access log
        timeout_graceful_shutdown=10,
        limit_concurrency=1000,
    )
    server = server_class(config)
    log.info(
        f"relight API on http://{args.host}:{args.port} "
        f"({settings.database_url.split(':', 1)[0]}, executor {settings.executor})",
        extra={"data": str(settings.data)},
    )
    server.run()
    log.info("stopped")
    return 0


def openapi_document() -> dict[str, Any]:
    """The OpenAPI document of the app (independent of settings and environment)."""
    from relight.service.app import create_app

    return create_app(Settings(data=Path("relight-data"), plugins=())).openapi()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["openapi"]:
        # Keys in the app's own order: a media type map lists the one a client should
        # pick first (application/octet-stream for a download) first.
        text = json.dumps(openapi_document(), indent=1) + "\n"
        if len(argv) > 1:
            Path(argv[1]).write_text(text)
        else:
            sys.stdout.write(text)
        return 0
    print("usage: python -m relight.service.server openapi [FILE]", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
