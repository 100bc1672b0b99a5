"""GET /v1/health (liveness, no key), GET /readyz (readiness, no key), GET /metrics
(Prometheus, no key) and GET /v1/me (who the key is)."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, Field
from sqlalchemy import text

from slcapture import __version__
from slcapture.service.deps import ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES, ApiError, ErrorBody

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


class Ready(BaseModel):
    status: str
    checks: dict[str, str] = Field(description="each resource: 'ok', or why it failed")


def readiness(services) -> dict[str, str]:
    """Each resource the service needs, reached now: ``ok`` or the error."""
    def check(fn) -> str:
        try:
            fn()
        except Exception as exc:
            return f"{type(exc).__name__}: {exc}"[:300]
        return "ok"

    def database() -> None:
        with services.db.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    checks = {"database": check(database), "data_store": check(services.data.ping)}
    ping = getattr(services.jobs, "ping", None)
    if ping is not None:  # a broker queue
        checks["broker"] = check(ping)
    return checks


@router.get("/readyz", response_model=Ready,
            responses={503: {"model": ErrorBody,
                             "description": "not_ready: details name each check"}})
def readyz(services: ServicesDep) -> Ready:
    """Readiness: the database, the broker (on a broker queue) and the data store are
    reachable; 503 ``not_ready`` naming the ones that are not. Needs no key."""
    checks = readiness(services)
    failed = [k for k, v in checks.items() if v != "ok"]
    if failed:
        raise ApiError(503, "not_ready", "not reachable: " + ", ".join(
            f"{k} ({checks[k]})" for k in failed), checks)
    return Ready(status="ready", checks=checks)


@router.get("/metrics", response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
def metrics(services: ServicesDep) -> Response:
    """Prometheus metrics (text format): request latency by route, the queue depth, job
    durations, measurement outcomes by code. Needs no key."""
    return Response(generate_latest(services.metrics.registry), media_type=CONTENT_TYPE_LATEST)
