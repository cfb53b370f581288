"""Errors as real HTTP errors with a message that names the problem: one JSON shape
(:class:`~service.schemas.ErrorPublic`) for every 4xx and 5xx, never a traceback."""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from relight.pipeline.bundle import BundleError
from relight.pipeline.params import ParamError

log = logging.getLogger(__name__)

BINARY = {"type": "string", "format": "binary"}
"""OpenAPI schema of a file body."""

_DESCRIPTIONS = {
    400: "Malformed request (bad JSON, multipart, header or range)",
    401: "Missing or invalid X-API-Key",
    404: "No such resource for this tenant",
    409: "Conflict with the resource's state or an earlier request",
    410: "The files were deleted (retention period over)",
    413: "Request body too large",
    415: "Unsupported media type",
    416: "Range not satisfiable",
    422: "Invalid input: every problem, each naming where it is",
    503: "Service not ready",
}


class ApiError(Exception):
    """An HTTP error with a message and optional ``(where, message)`` problems."""

    def __init__(
        self,
        status: int,
        detail: str,
        problems: list[tuple[str, str]] | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.problems = problems or []
        self.headers = headers


_ABSOLUTE_PATH = re.compile(r"(?<![\w.~:/-])(?:/[^\s'\"():,;<>/]+){2,}")
_BUNDLE_ROOTS = re.compile(r"^.*?/(?:bundle|renders/[0-9a-f-]{36}|run)/")


def relative_paths(text: str) -> str:
    """``text`` with every absolute server path replaced by the part a client knows: the
    path inside the bundle, render request or run (``photos/view0.exr``), else the file name.
    Stage errors quote the files they read by absolute path; a client must never see
    where the server keeps them."""

    def shorten(match: re.Match[str]) -> str:
        path = match.group(0)
        inside = _BUNDLE_ROOTS.sub("", path, count=1)
        return inside if inside != path else path.rsplit("/", 1)[-1]

    return _ABSOLUTE_PATH.sub(shorten, text)


def public_error(data: dict[str, Any] | None) -> dict[str, Any] | None:
    """A stored job/render error as a client may see it: server paths made relative."""
    if data is None:
        return None
    problems = [
        {"where": relative_paths(str(p.get("where", ""))), "message": relative_paths(str(m))}
        for p in data.get("problems", [])
        for m in [p.get("message", "")]
    ]
    return {"detail": relative_paths(str(data.get("detail", ""))), "problems": problems}


def not_found(what: str) -> ApiError:
    return ApiError(404, f"{what} not found")


def bundle_error(exc: BundleError) -> ApiError:
    problems = [(p.where, p.message) for p in exc.problems]
    return ApiError(422, f"invalid bundle: {len(problems)} problem(s): {exc}", problems)


def param_error(exc: ParamError) -> ApiError:
    return ApiError(422, f"invalid parameter: {exc}", [("params", str(exc))])


ERROR_CONTENT = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorPublic"}}}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for these error codes (each an ErrorPublic as JSON, whatever
    the route's own media type), plus 400 (malformed request) which any route can answer."""
    return {
        c: {"description": _DESCRIPTIONS[c], "content": ERROR_CONTENT}
        for c in sorted({400, *codes})
    }


def error_body(detail: str, problems: list[tuple[str, str]] | None = None) -> dict[str, Any]:
    return {"detail": detail, "problems": [{"where": w, "message": m} for w, m in problems or []]}


def _json(status: int, body: dict[str, Any], headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(body, status_code=status, headers=headers)


def validation_problems(errors: Sequence[Mapping[str, Any]]) -> list[tuple[str, str]]:
    """(where, message) of pydantic / FastAPI validation errors."""
    out = []
    for err in errors[:50]:
        loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body",)) or "body"
        message = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        if err.get("type") == "extra_forbidden":
            message = "unknown key"
        out.append((loc, message))
    return out


def allowed_methods(request: Request) -> list[str]:
    """Every method some route offers for this path (Starlette names only the first)."""
    methods: set[str] = set()
    for route in request.app.routes:
        match, _ = route.matches(request.scope)
        if match != Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


def install(app: FastAPI) -> None:
    """Exception handlers turning every error into an ErrorPublic."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return _json(exc.status, error_body(exc.detail, exc.problems), exc.headers)

    @app.exception_handler(BundleError)
    async def _bundle_error(request: Request, exc: BundleError) -> JSONResponse:
        err = bundle_error(exc)
        return _json(err.status, error_body(err.detail, err.problems))

    @app.exception_handler(ParamError)
    async def _param_error(request: Request, exc: ParamError) -> JSONResponse:
        err = param_error(exc)
        return _json(err.status, error_body(err.detail, err.problems))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = validation_problems(list(exc.errors()))
        summary = "; ".join(f"{w}: {m}" for w, m in problems[:5])
        return _json(422, error_body(f"invalid request: {summary}", problems))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else "request rejected"
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            headers["Allow"] = ", ".join(allowed_methods(request))
        return _json(exc.status_code, error_body(detail), headers or None)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return _json(500, error_body(f"internal error ({type(exc).__name__}); it was logged"))
