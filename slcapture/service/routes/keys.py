"""API keys over HTTP (scope admin): create, list, revoke."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from fastapi import APIRouter
from pydantic import BaseModel, Field

from slcapture.service import security
from slcapture.service.deps import AdminKey, ServicesDep
from slcapture.service.errors import ERROR_RESPONSES, ApiError
from slcapture.service.models import StrictBody

router = APIRouter(tags=["keys"], responses=ERROR_RESPONSES)


class KeyCreate(StrictBody):
    scope: Literal["station", "operator", "admin"]
    name: str = Field("", max_length=200)
    station_id: str | None = Field(
        None, max_length=80, pattern=r"^[A-Za-z0-9_.-]{1,80}$",
        description="bind a station key to this station: it measures, tares and lists only "
                    "there")


class KeyInfo(BaseModel):
    id: str
    name: str
    scope: str
    station_id: str | None
    created_at: datetime
    revoked_at: datetime | None


class KeyCreated(KeyInfo):
    key: str = Field(description="the key itself: shown this once, stored only hashed")


def _info(row) -> dict:
    return {"id": row.id, "name": row.name, "scope": row.scope, "station_id": row.station_id,
            "created_at": row.created_at, "revoked_at": row.revoked_at}


@router.post("/v1/keys", response_model=KeyCreated, status_code=201)
def create_key(body: KeyCreate, services: ServicesDep, _: AdminKey) -> dict:
    if body.station_id is not None and body.scope != "station":
        raise ApiError(422, "invalid_request", "only a station key can be bound to a station",
                       [{"field": "station_id", "problem": f"not for a {body.scope} key"}])
    row, key = security.create_key(services.db, body.scope, body.name, body.station_id)
    return {**_info(row), "key": key}


@router.get("/v1/keys", response_model=list[KeyInfo])
def list_keys(services: ServicesDep, _: AdminKey) -> list[dict]:
    return [_info(r) for r in security.list_keys(services.db)]


@router.delete("/v1/keys/{key_id}", response_model=KeyInfo)
def revoke_key(key_id: str, services: ServicesDep, _: AdminKey) -> dict:
    if not security.revoke_key(services.db, key_id):
        raise ApiError(404, "not_found", f"no live API key {key_id!r}")
    return _info(services.db.get(security.ApiKeyRow, key_id))
