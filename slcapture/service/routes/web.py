"""GET / — the workbench page (static files, no build step)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import FileResponse

from slcapture.service.app import STATIC

router = APIRouter(tags=["web"])


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html")
