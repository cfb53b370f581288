"""Structured logs: one JSON object per line, from the API process and its stage workers.

Every line has ``time`` (UTC, ISO 8601, milliseconds), ``level``, ``logger`` and
``message``, and ``request_id``, ``job_id``, ``tenant`` where they are known; a line may
carry more fields (the access log's ``method``, ``path``, ``status``, ``duration_ms``, a
worker's ``stage``) and, for an exception, ``exc`` (its traceback). The context comes from
:data:`request_context` (set by :mod:`relight.service.access` for a request) and
:data:`job_context` (set by the runner for a job's thread) and the pipeline's
``task_labels`` (a stage task's stage, job and tenant, in its worker), so code that logs
never passes ids by hand.

Python warnings go to the log (logger ``py.warnings``) as ``Category: message``, without
the library file path and source line ``warnings`` would print on stderr.

``configure(json_lines=False)`` is the command line's plain form (``LEVEL logger: message``).
"""

from __future__ import annotations

import contextvars
import datetime as dt
import json
import logging
import sys
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import IO, Any, TextIO

from relight.pipeline.executor import task_labels

request_context: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar(
    "relight_request", default=None
)
"""The current request's mutable record: ``request_id`` and, once authenticated, ``tenant``."""

job_context: contextvars.ContextVar[Mapping[str, str] | None] = contextvars.ContextVar(
    "relight_job", default=None
)
"""The job (``job_id``, ``tenant``, maybe ``render_id``) the current thread works for."""

CONTEXT_FIELDS = ("request_id", "job_id", "render_id", "tenant", "stage")
_RESERVED = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


def note_tenant(tenant: str) -> None:
    """Record the authenticated tenant on the current request (for its log lines)."""
    record = request_context.get()
    if record is not None:
        record["tenant"] = tenant


@contextmanager
def job_scope(**labels: str | None) -> Iterator[None]:
    """Log lines of this thread carry ``labels`` (job_id, tenant, ...) until the block ends."""
    token = job_context.set({k: v for k, v in labels.items() if v is not None})
    try:
        yield
    finally:
        job_context.reset(token)


class ContextFilter(logging.Filter):
    """Adds the request and job context to every record that does not name its own."""

    def filter(self, record: logging.LogRecord) -> bool:
        for source in (request_context.get(), job_context.get(), task_labels.get()):
            for key, value in (source or {}).items():
                if value is not None and getattr(record, key, None) is None:
                    setattr(record, key, value)
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per record: the fixed fields, the context, then any ``extra``."""

    def format(self, record: logging.LogRecord) -> str:
        when = dt.datetime.fromtimestamp(record.created, dt.UTC)
        out: dict[str, Any] = {
            "time": when.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        for key in CONTEXT_FIELDS:
            value = getattr(record, key, None)
            if value is not None:
                out[key] = value
        for key, value in vars(record).items():
            if key in _RESERVED or key in out or key.startswith("_") or value is None:
                continue
            if key not in CONTEXT_FIELDS:
                out[key] = value
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str, ensure_ascii=False)


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: IO[str] | None = None,
    line: str | None = None,
) -> None:
    """``warnings.showwarning`` for the log: the category and message, no file path."""
    logging.getLogger("py.warnings").warning("%s: %s", category.__name__, message)


class _CurrentStderr(logging.StreamHandler):
    """A handler writing to whatever ``sys.stderr`` is when a record comes (a caller, a test's
    capture, may replace and close the one there was when logging was configured)."""

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, value: TextIO) -> None:
        pass


def configure(
    json_lines: bool = True, level: int = logging.INFO, stream: TextIO | None = None
) -> None:
    """Route every logger and Python warning to ``stream`` (default stderr), as JSON lines
    or as plain ``LEVEL logger: message`` lines."""
    handler = logging.StreamHandler(stream) if stream is not None else _CurrentStderr()
    handler.addFilter(ContextFilter())
    if json_lines:
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    logging.getLogger("alembic").setLevel(max(level, logging.WARNING))  # no migration chatter
    logging.captureWarnings(True)
    warnings.showwarning = _show_warning


def configure_worker_json() -> None:
    """A service stage worker's logging (run in the worker process when it starts)."""
    configure(json_lines=True)


def configure_worker_plain() -> None:
    """A command-line stage worker's logging: warnings and errors, plain lines."""
    configure(json_lines=False, level=logging.WARNING)
