"""Dimensioning stations as resources: a camera, where the box stands, a scale division and
the tared floor.

``PUT /v1/stations/{id}`` sets ``device_id``, ``roi`` and ``division_m`` (the
tare is kept); ``POST /v1/stations/{id}/tare`` stores the empty floor. A
measurement naming only its station (``{"station_id": "st1"}``) captures from
the station's device and looks in its roi. A station key may be bound to one
station (``keys create --scope station --station st1``): it then measures,
tares and lists only there, and a measurement without ``station_id`` is its
station's. Idempotency keys are per station (two stations may use the same).
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from sqlalchemy import select

from slcapture.service.db import StationRow, utcnow
from slcapture.service.errors import ApiError
from slcapture.service.listing import page

if TYPE_CHECKING:
    from slcapture.service.app import Services
    from slcapture.service.security import Principal

__all__ = [
    "STATION_RE",
    "check_station_id",
    "get_station",
    "list_stations",
    "put_station",
    "station_for",
    "station_json",
    "station_row",
]

STATION_RE = re.compile(r"^[A-Za-z0-9_.-]{1,80}$")


def check_station_id(value: str | None) -> str | None:
    if value is not None and not STATION_RE.match(value):
        raise ApiError(422, "invalid_request",
                       "station_id must be 1–80 letters, digits, '_', '.' or '-'",
                       [{"field": "station_id", "problem": "not a station id"}])
    return value


def station_for(principal: Principal, station_id: str | None) -> str | None:
    """The station a request acts for: a key bound to a station acts only for it (403 for
    another) and stands for it when the request names none."""
    check_station_id(station_id)
    bound = principal.station_id
    if bound is None:
        return station_id
    if station_id is not None and station_id != bound:
        raise ApiError(403, "forbidden",
                       f"this key is bound to station {bound!r}; it cannot act for "
                       f"station {station_id!r}")
    return bound


def station_json(row: StationRow) -> dict:
    return {"id": row.id, "device_id": row.device_id, "roi": row.roi,
            "division_m": row.division_m, "min_size_m": row.min_size_m,
            "max_size_m": row.max_size_m, "sigma_share": row.sigma_share,
            "floor": row.floor, "tared_at": row.tared_at,
            "created_at": row.created_at, "updated_at": row.updated_at}


def station_row(services: Services, station_id: str | None) -> StationRow | None:
    if station_id is None:
        return None
    return services.db.get(StationRow, check_station_id(station_id))


def get_station(services: Services, station_id: str) -> dict:
    row = station_row(services, station_id)
    if row is None:
        raise ApiError(404, "not_found",
                       f"no station {station_id!r} (create it with PUT /v1/stations/{{id}})")
    return station_json(row)


def put_station(services: Services, station_id: str, device_id: str | None,
                roi: list[int] | None, division_m: float | None,
                min_size_m: float | None = None, max_size_m: float | None = None,
                sigma_share: float | None = None) -> tuple[bool, dict]:
    """Create or replace the station's settings (its tare is kept); ``(created, station)``.
    ``min_size_m`` / ``max_size_m``: the range of box dimensions it measures (outside:
    refused ``box_too_small`` / ``box_too_large``); ``sigma_share``: the share of its
    division a dimension's σ may reach (above: refused ``uncertainty_too_high``)."""
    check_station_id(station_id)
    if min_size_m is not None and max_size_m is not None and min_size_m > max_size_m:
        raise ApiError(422, "invalid_request",
                       f"min_size_m {min_size_m:g} is above max_size_m {max_size_m:g}",
                       [{"field": "min_size_m", "problem": "above max_size_m"}])
    now = utcnow()
    with services.db.session() as s:
        row = s.get(StationRow, station_id)
        created = row is None
        if created:
            row = StationRow(id=station_id, created_at=now)
            s.add(row)
        row.device_id, row.roi, row.division_m, row.updated_at = device_id, roi, division_m, now
        row.min_size_m, row.max_size_m = min_size_m, max_size_m
        row.sigma_share = sigma_share
    return created, get_station(services, station_id)


def list_stations(services: Services, principal: Principal, limit: int,
                  cursor: str | None) -> dict:
    q = select(StationRow)
    if principal.station_id is not None:
        q = q.where(StationRow.id == principal.station_id)
    return page(services.db, q, StationRow, limit=limit, cursor=cursor, to_json=station_json,
                by_id=True)
