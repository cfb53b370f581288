"""Request limits enforced before any parsing: body size per route (checked on the
declared ``Content-Length`` and again while bytes arrive, so a lying client is cut off), and
the nesting depth of JSON bodies (checked by a scanner that never recurses, so a
``[[[[...`` body cannot exhaust the parser's stack)."""

from __future__ import annotations

import json
import re
from typing import Any

import anyio.to_thread
from fastapi import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from relight.service.settings import Limits

_PARTS = re.compile(r"^/v1/uploads/[^/]+/parts$")
_RENDERS = re.compile(r"^/v1/jobs/[^/]+/renders$")


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int, what: str) -> None:
        super().__init__(413, f"{what} larger than the limit of {limit} bytes")


def json_depth(body: bytes) -> int:
    """The deepest nesting of objects/arrays in a JSON text (strings skipped correctly)."""
    depth = deepest = 0
    in_string = escaped = False
    for byte in body:
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:  # backslash
                escaped = True
            elif byte == 0x22:  # quote
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in (0x5B, 0x7B):  # [ {
            depth += 1
            deepest = max(deepest, depth)
        elif byte in (0x5D, 0x7D):
            depth -= 1
    return deepest


def check_json_depth(text: str | bytes, limit: int, where: str) -> Any:
    """Parse JSON text after checking its depth; raises HTTPException 400/422 naming ``where``."""
    raw = text.encode() if isinstance(text, str) else text
    if json_depth(raw) > limit:
        raise HTTPException(400, f"{where}: JSON nested deeper than the limit of {limit}")
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise HTTPException(422, f"{where}: invalid JSON ({exc})") from None


class LimitsMiddleware:
    """Pure ASGI middleware applying :class:`~service.settings.Limits` to request bodies."""

    def __init__(self, app: ASGIApp, limits: Limits) -> None:
        self.app = app
        self.limits = limits

    def _limit(self, scope: Scope, is_json: bool) -> tuple[int, str]:
        """The byte limit of this request's body: a JSON body is bounded by
        ``max_json_bytes`` on every route (a render request's 512 MiB are for meshes sent as
        multipart, never for JSON that is parsed in memory)."""
        path, method = scope.get("path", ""), scope.get("method", "GET")
        if is_json:
            return self.limits.max_json_bytes, "the JSON request body"
        if method == "POST" and path == "/v1/jobs":
            return self.limits.max_upload_bytes, "the upload"
        if method == "PUT" and _PARTS.match(path):
            return self.limits.max_part_bytes, "the part"
        if method == "POST" and _RENDERS.match(path):
            return self.limits.max_render_request_bytes, "the render request"
        return self.limits.max_json_bytes, "the request body"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        content_type = headers.get("content-type", "").split(";")[0].strip().lower()
        is_json = content_type == "application/json" or content_type.endswith("+json")
        limit, what = self._limit(scope, is_json)
        declared = headers.get("content-length")
        if declared is not None:
            if not declared.isdigit():
                await _reject(send, 400, "Content-Length is not a number")
                return
            if int(declared) > limit:
                await _reject(send, 413, f"{what} larger than the limit of {limit} bytes")
                return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit, what)
            return message

        if not is_json or scope.get("method") in ("GET", "HEAD", "DELETE", "OPTIONS"):
            await self.app(scope, limited_receive, send)
            return
        # Buffer a JSON body (it is small: max_json_bytes) and check its depth first.
        chunks = []
        more = True
        while more:
            try:
                message = await limited_receive()
            except BodyTooLarge as exc:
                await _reject(send, 413, exc.detail)
                return
            if message["type"] == "http.disconnect":
                return
            chunks.append(message.get("body", b""))
            more = message.get("more_body", False)
        body = b"".join(chunks)
        depth_limit = self.limits.max_json_depth
        # The scan is a Python loop over up to max_json_bytes: off the event loop, so a
        # large body never stalls the other requests.
        if await anyio.to_thread.run_sync(json_depth, body) > depth_limit:
            await _reject(send, 400, f"JSON body nested deeper than the limit of {depth_limit}")
            return
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


async def _reject(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail, "problems": []}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
