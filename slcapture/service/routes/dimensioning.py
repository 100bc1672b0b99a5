"""Dimensioning stations: measure a box, tare the floor, list measurements; overlays."""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Header, Query
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field, model_validator

from slcapture.service import measure, workflows
from slcapture.service.deps import DevicesDep, ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES, ApiError

router = APIRouter(tags=["dimensioning"], responses=ERROR_RESPONSES)
STATION_RE = re.compile(r"^[A-Za-z0-9_.-]{1,80}$")


class FrameSource(BaseModel):
    recording_id: str | None = Field(None, max_length=40)
    frame: int = Field(0, ge=0)
    device_id: str | None = Field(None, max_length=80)
    roi: tuple[int, int, int, int] | None = Field(
        None, description="pixel rectangle [x, y, w, h] to look in (dimensioning: the box is "
                          "in it, the floor is sought everywhere)")

    @model_validator(mode="after")
    def _one_source(self):
        if (self.recording_id is None) == (self.device_id is None):
            raise ValueError("give either recording_id (+ frame) or device_id (capture now)")
        return self


class DimensionBody(FrameSource):
    calibration_id: str | None = Field(
        None, max_length=40, description="default: the device's active calibration")
    station_id: str | None = Field(None, max_length=80)
    refine_projector_f: bool = Field(
        False, description="refine the projector focal length from the floor too (a laser "
                           "wavelength drift since the calibration)")


class TareBody(FrameSource):
    """Where the empty floor's frame comes from (a recording or a capture), and its roi."""


def _station_id(value: str | None) -> str | None:
    if value is not None and not STATION_RE.match(value):
        raise ApiError(422, "invalid_request",
                       "station_id must be 1–80 letters, digits, '_', '.' or '-'")
    return value


def _frame_source(services, devices, body: FrameSource):
    """A function giving the request's frame (a recorded one, or a capture with emitter on)."""
    if body.recording_id is not None:
        return lambda: services.caches.frame(body.recording_id, body.frame)
    handle = devices.get(body.device_id)
    handle.require()
    return lambda: handle.capture(emitter=True, timeout_s=services.settings.frame_timeout_s)


@router.post("/v1/dimensioning")
def dimension(body: DimensionBody, services: ServicesDep, devices: DevicesDep, _: StationKey,
              idempotency_key: Annotated[str | None, Header(max_length=200)] = None) -> dict:
    """Measure the box on the floor: ``size_m`` = [l, w, h] (l ≥ w, h the height), its pose,
    the initial (detection) and refined boxes. 422 ``no_box_found`` when there is none,
    ``box_touches_border`` / ``several_boxes`` when it is not one whole box in view.
    With ``Idempotency-Key`` a retry returns the first result and records nothing twice."""
    station_id = _station_id(body.station_id)
    cal_id = body.calibration_id
    if cal_id is None and body.device_id is not None:
        devices.get(body.device_id)
        cal_id = workflows.active_calibration_id(services, body.device_id)
    if cal_id is None:
        raise ApiError(422, "no_calibration",
                       "no calibration: give calibration_id, or activate one for the device "
                       "with PUT /v1/devices/{id}/calibration")
    calibration = services.caches.calibration(cal_id)
    return measure.dimension(services, frame_source=_frame_source(services, devices, body),
                             calibration=calibration, calibration_id=cal_id,
                             station_id=station_id, roi=body.roi,
                             idempotency_key=idempotency_key,
                             body=body.model_dump() | {"calibration_id": cal_id},
                             cache_key=None if body.recording_id is None
                             else (body.recording_id, body.frame))


@router.post("/v1/stations/{station_id}/tare")
def tare(station_id: str, body: TareBody, services: ServicesDep, devices: DevicesDep,
         _: StationKey) -> dict:
    """Store the empty floor's plane for the station (from a recorded frame or a capture)."""
    _station_id(station_id)
    frame = _frame_source(services, devices, body)()
    return measure.tare(services, station_id, frame, body.roi)


@router.get("/v1/measurements")
def list_measurements(
    services: ServicesDep, _: StationKey,
    station_id: Annotated[str | None, Query(max_length=80)] = None,
    since: Annotated[datetime | None, Query(description="ISO 8601 time")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 50,
) -> dict:
    """Measurements, newest first, optionally of one station and since a time."""
    return {"items": measure.list_measurements(services, station_id, since, limit)}


@router.get("/v1/overlays/{overlay_id}.png",
            responses={200: {"content": {"image/png": {}}}})
def overlay(overlay_id: str, services: ServicesDep, _: StationKey) -> FileResponse:
    """The overlay image of a measurement or refinement (IR with the outlines drawn)."""
    path = services.data.overlay(overlay_id)
    if not path.is_file():
        raise ApiError(404, "not_found", f"no overlay {overlay_id!r}")
    return FileResponse(path, media_type="image/png")
