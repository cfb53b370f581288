"""The browser side of the service, all of it served from this process's own files.

* ``/`` — the web app (``relight/service/webapp/``: plain HTML, CSS and JavaScript, no build
  step). It talks to the same ``/v1`` API with the API key the user enters.
* ``/docs`` (Swagger UI) and ``/redoc`` (ReDoc) — the API documentation, from the npm packages
  vendored in ``webapp/vendor/`` (see its README), so both work with no network: FastAPI's
  defaults would load them from a CDN.
* ``/app/{path}`` — the app's and the vendored libraries' files.

None of these routes is in the OpenAPI document: they are pages, not API.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse

from relight.service.errors import not_found

WEBAPP = Path(__file__).resolve().parents[1] / "webapp"
ASSETS = "/app"
OPENAPI_URL = "/openapi.json"
_MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".txt": "text/plain; charset=utf-8",
    ".md": "text/plain; charset=utf-8",
}

router = APIRouter(tags=["webapp"], include_in_schema=False)


def asset_path(relative: str) -> Path:
    """The file under ``webapp/`` that ``relative`` names, or 404 (no ``..``, no other file)."""
    root = WEBAPP.resolve()
    candidate = (root / relative).resolve()
    if not candidate.is_relative_to(root) or not candidate.is_file():
        raise not_found("asset")
    if candidate.suffix not in _MEDIA_TYPES and candidate.name not in ("LICENSE", "NOTICE"):
        raise not_found("asset")
    return candidate


@router.get("/", response_class=HTMLResponse)
def index() -> FileResponse:
    """The web app's single page."""
    return FileResponse(WEBAPP / "index.html", media_type=_MEDIA_TYPES[".html"])


@router.get(ASSETS + "/{relative:path}")
def asset(relative: str) -> FileResponse:
    """One of the app's files (``no-cache``: revalidated by ETag, so an upgrade shows at once)."""
    path = asset_path(relative)
    media = _MEDIA_TYPES.get(path.suffix, "text/plain; charset=utf-8")
    return FileResponse(path, media_type=media, headers={"Cache-Control": "no-cache"})


@router.get("/docs", response_class=HTMLResponse)
def swagger_ui() -> HTMLResponse:
    """Swagger UI from the vendored ``swagger-ui-dist`` (no validator badge: it calls out)."""
    return get_swagger_ui_html(
        openapi_url=OPENAPI_URL,
        title="relight API",
        swagger_js_url=f"{ASSETS}/vendor/swagger-ui/swagger-ui-bundle.js",
        swagger_css_url=f"{ASSETS}/vendor/swagger-ui/swagger-ui.css",
        swagger_favicon_url=f"{ASSETS}/vendor/swagger-ui/favicon-32x32.png",
        swagger_ui_parameters={"validatorUrl": None},
    )


@router.get("/redoc", response_class=HTMLResponse)
def redoc() -> HTMLResponse:
    """ReDoc from the vendored ``redoc`` standalone bundle, without Google Fonts."""
    return get_redoc_html(
        openapi_url=OPENAPI_URL,
        title="relight API",
        redoc_js_url=f"{ASSETS}/vendor/redoc/redoc.standalone.js",
        redoc_favicon_url=f"{ASSETS}/vendor/swagger-ui/favicon-32x32.png",
        with_google_fonts=False,
    )
