"""GET /v1/health."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from slcapture import __version__

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str
    version: str


@router.get("/v1/health", response_model=Health)
def health() -> Health:
    """Liveness: answers while the service runs; needs no key."""
    return Health(status="ok", version=__version__)
