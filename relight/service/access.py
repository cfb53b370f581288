"""Request ids and the access log: the outermost layer of the application.

Every HTTP request gets an id: the client's ``X-Request-ID`` when it is 1-128 characters
of ``A-Z a-z 0-9 . _ : -``, else a new one (32 hex digits). The id is set in the log
context for everything the request logs and is returned as ``X-Request-ID`` on every
response, errors and the framework's own 500 included (this layer wraps Starlette's
error middleware).

One access line per request, logger ``relight.access``: ``method``, ``path`` (never the
query string, which could hold a secret), ``status``, ``duration_ms``, ``tenant`` when the
key was valid, ``request_id``, and ``job_id`` for a job's paths (so a job's delete is in
its log). A 4xx is a rejection, logged at WARNING with its ``reason``
(the ``detail`` of the error body); a 5xx is logged at ERROR.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from relight.service.logs import request_context

log = logging.getLogger("relight.access")

REQUEST_ID_HEADER = "x-request-id"
_VALID_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
_JOB_PATH = re.compile(r"^/v1/jobs/([0-9a-fA-F-]{36})(/|$)")
_REASON_BYTES = 8192
"""How much of an error body is read to find its ``detail``."""


def request_id_from(scope: Scope) -> tuple[str, bool]:
    """The request's id and whether it is the client's own (False: made here, because the
    header was absent or not 1-128 safe characters)."""
    for name, value in scope.get("headers", ()):
        if name == b"x-request-id":
            text = value.decode("latin-1")
            if _VALID_ID.match(text):
                return text, True
            return uuid.uuid4().hex, False
    return uuid.uuid4().hex, False


def _reason(body: bytes) -> str | None:
    try:
        detail = json.loads(body).get("detail")
    except (ValueError, AttributeError):
        return None
    return detail[:500] if isinstance(detail, str) else None


class AccessLogMiddleware:
    """Pure ASGI middleware: request id in, request id out, one access line."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id, given = request_id_from(scope)
        record: dict[str, Any] = {"request_id": request_id, "tenant": None}
        token = request_context.set(record)
        start = time.perf_counter()
        seen: dict[str, Any] = {"status": None, "body": b""}

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                seen["status"] = message["status"]
                headers = [
                    (k, v) for k, v in message.get("headers", []) if k.lower() != b"x-request-id"
                ]
                headers.append((b"x-request-id", request_id.encode()))
                message = {**message, "headers": headers}
            elif message["type"] == "http.response.body" and (seen["status"] or 0) >= 400:
                if len(seen["body"]) < _REASON_BYTES:
                    seen["body"] += message.get("body", b"")[:_REASON_BYTES]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            seen["status"] = seen["status"] or 500
            raise
        finally:
            self._log(scope, record, seen, start, given)
            request_context.reset(token)

    @staticmethod
    def _log(
        scope: Scope, record: dict[str, Any], seen: dict[str, Any], start: float, given: bool
    ) -> None:
        status = seen["status"] or 500
        fields: dict[str, Any] = {
            "method": scope.get("method"),
            "path": scope.get("path"),
            "status": status,
            "duration_ms": round((time.perf_counter() - start) * 1000, 2),
            "request_id": record["request_id"],
            "tenant": record.get("tenant"),
        }
        if job := _JOB_PATH.match(fields["path"] or ""):
            fields["job_id"] = job.group(1).lower()  # a job's requests, its delete included
        if not given and any(k == b"x-request-id" for k, _ in scope.get("headers", ())):
            fields["request_id_replaced"] = True  # the client's id was unsafe or too long
        level = logging.INFO
        if status >= 500:
            level = logging.ERROR
        elif status >= 400:
            level = logging.WARNING
            fields["reason"] = _reason(seen["body"])
        message = f"{fields['method']} {fields['path']} {status}"
        log.log(level, message, extra=fields)
