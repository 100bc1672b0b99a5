"""GET / — the workbench page (static files, no build step); /docs and /redoc with their
assets served by this app (no CDN: they work on an offline plant network)."""

from __future__ import annotations

from importlib.resources import files

from fastapi import APIRouter
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse

from slcapture import __version__
from slcapture.service.app import STATIC

router = APIRouter(tags=["web"])

#: Swagger UI and ReDoc as the fastapi-offline package ships them (mounted by the app factory)
DOCS_ASSETS = files("fastapi_offline") / "static"
DOCS_PREFIX = "/docs-static"
#: the docs pages may load nothing from elsewhere (ReDoc's bundle would fetch its maker's logo
#: from cdn.redoc.ly; blocked, it hides it): inline scripts and styles are the pages' own
DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline'; "
            "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
            "font-src 'self' data:; worker-src 'self' blob:; connect-src 'self'")


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html")


@router.get("/docs", include_in_schema=False)
def swagger_ui() -> HTMLResponse:
    page = get_swagger_ui_html(
        openapi_url="/openapi.json", title=f"slcapture {__version__} — API",
        swagger_js_url=f"{DOCS_PREFIX}/swagger-ui-bundle.js",
        swagger_css_url=f"{DOCS_PREFIX}/swagger-ui.css",
        swagger_favicon_url=f"{DOCS_PREFIX}/favicon.png")
    page.headers["Content-Security-Policy"] = DOCS_CSP
    return page


@router.get("/redoc", include_in_schema=False)
def redoc() -> HTMLResponse:
    page = get_redoc_html(
        openapi_url="/openapi.json", title=f"slcapture {__version__} — API",
        redoc_js_url=f"{DOCS_PREFIX}/redoc.standalone.js",
        redoc_favicon_url=f"{DOCS_PREFIX}/favicon.png", with_google_fonts=False)
    page.headers["Content-Security-Policy"] = DOCS_CSP
    return page
