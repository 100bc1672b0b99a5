"""GET /v1/health (no key) and GET /v1/me (who the key is)."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from slcapture import __version__
from slcapture.service.deps import ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str
    version: str
    keys_required: bool = Field(description="whether this server needs an API key")


class Me(BaseModel):
    key_id: str | None = Field(description="null: no key sent (the open loopback mode)")
    scope: str
    station_id: str | None = Field(description="the station a station key is bound to")


@router.get("/v1/health", response_model=Health)
def health(services: ServicesDep) -> Health:
    """Liveness: answers while the service runs; needs no key."""
    return Health(status="ok", version=__version__,
                  keys_required=services.settings.keys_required)


@router.get("/v1/me", response_model=Me, responses=ERROR_RESPONSES)
def me(who: StationKey) -> Me:
    """The caller's key: its id, scope and station (the page hides what the key cannot do)."""
    return Me(key_id=who.key_id, scope=who.scope, station_id=who.station_id)
