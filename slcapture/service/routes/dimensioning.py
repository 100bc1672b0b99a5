"""Dimensioning stations: the station resources, measure a box, tare the floor, the
measurements; overlays."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Header, Query, Response
from fastapi.responses import FileResponse
from pydantic import Field, model_validator

from slcapture.service import measure, stations, verification, workflows
from slcapture.service.deps import DevicesDep, OperatorKey, ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES, ApiError
from slcapture.service.imaging import PNGResponse
from slcapture.service.listing import DEFAULT_LIMIT, MAX_LIMIT
from slcapture.service.models import Roi, StrictBody
from slcapture.service.schemas import Attempt, Measurement, Page, Station, Tare, VerificationOut

router = APIRouter(tags=["dimensioning"], responses=ERROR_RESPONSES)

Limit = Annotated[int, Query(ge=1, le=MAX_LIMIT, description="items per page")]
Cursor = Annotated[str | None, Query(max_length=200,
                                     description="next_cursor of the previous page")]


MAX_FRAMES = 16


class FrameSource(StrictBody):
    recording_id: str | None = Field(None, max_length=40)
    frame: int = Field(0, ge=0)
    device_id: str | None = Field(
        None, max_length=80, description="capture now from this device (default: the "
                                         "station's device)")
    roi: Roi | None = Field(
        None, description="pixel rectangle [x, y, w, h] to look in (the box is in it, the "
                          "floor is sought everywhere)")

    @model_validator(mode="after")
    def _one_source(self):
        if self.recording_id is not None and self.device_id is not None:
            raise ValueError("give either recording_id (+ frame) or device_id (capture now), "
                             "not both")
        return self


class DimensionBody(FrameSource):
    calibration_id: str | None = Field(
        None, max_length=40, description="default: the device's active calibration")
    station_id: str | None = Field(
        None, max_length=80, description="the station: its device and roi are the defaults "
                                         "(a key bound to a station: that one)")
    refine_projector_f: bool = Field(
        False, description="refine the projector focal length from the floor too (a laser "
                           "wavelength drift since the calibration)")
    force: bool = Field(
        False, description="measure with a calibration of another camera (another serial, "
                           "or other intrinsics) anyway; the result's calibration_forced "
                           "says why")
    frames: int = Field(
        1, ge=1, le=MAX_FRAMES,
        description="frames of one measurement: captured one after another from the device, "
                    "or the recording's frames frame … frame + frames − 1; the box is refined "
                    "against all of them jointly (their mean IR image) and sigma_m is the "
                    "combined σ")


class TareBody(FrameSource):
    """Where the empty floor's frame comes from (a recording or a capture; default: the
    station's device), and its roi (default: the whole image)."""


class StationBody(StrictBody):
    device_id: str | None = Field(None, max_length=80,
                                  description="the camera that measures at this station")
    roi: Roi | None = Field(None, description="[x, y, w, h] where the box stands")
    division_m: float | None = Field(None, gt=0, le=1.0,
                                     description="the station's scale division, metres")
    min_size_m: float | None = Field(None, gt=0, le=10.0,
                                     description="the smallest box dimension it measures "
                                                 "(smaller: refused box_too_small)")
    max_size_m: float | None = Field(None, gt=0, le=10.0,
                                     description="the largest box dimension it measures "
                                                 "(larger: refused box_too_large)")
    sigma_share: float | None = Field(
        None, gt=0, le=10.0, description="a box is refused (uncertainty_too_high) when a "
                                         "dimension's σ exceeds this share of the division "
                                         "(default 0.5; the division 5 mm when unset)")


def _source(devices, body: FrameSource, station) -> tuple[str | None, str | None]:
    """``(recording_id, device_id)`` of the request, the station's device by default."""
    if body.recording_id is not None or body.device_id is not None:
        return body.recording_id, body.device_id
    if station is not None and station.device_id is not None:
        return None, station.device_id
    raise ApiError(422, "invalid_request",
                   "give recording_id (+ frame) or device_id, or bind the station to a device "
                   "with PUT /v1/stations/{id} {\"device_id\": …}",
                   [{"field": "device_id", "problem": "no frame source"}])


def _frame_source(services, devices, recording_id, frame_index, device_id):
    """A function giving the request's frame (a recorded one, or a capture with emitter on)."""
    if recording_id is not None:
        return lambda: services.caches.frame(recording_id, frame_index)
    handle = devices.get(device_id)
    handle.require()
    return lambda: handle.capture(emitter=True, timeout_s=services.settings.frame_timeout_s)


def _frames_source(services, devices, recording_id, frame_index, device_id, n: int):
    """A function giving the request's ``n`` frames: the recording's frames from
    ``frame_index`` on, or ``n`` captures one after another (each newer than the last)."""
    if recording_id is not None:
        def recorded():
            size = len(services.caches.recording(recording_id))
            if frame_index + n > size:
                raise ApiError(422, "invalid_request",
                               f"frames {frame_index}…{frame_index + n - 1} are out of range: "
                               f"recording {recording_id} has {size} frame(s), numbered from 0",
                               [{"field": "frames", "problem": "beyond the recording"}])
            return [services.caches.frame(recording_id, frame_index + k) for k in range(n)]
        return recorded
    one = _frame_source(services, devices, recording_id, frame_index, device_id)
    return lambda: [one() for _ in range(n)]


@router.post("/v1/dimensioning", response_model=Measurement)
def dimension(body: DimensionBody, services: ServicesDep, devices: DevicesDep, who: StationKey,
              idempotency_key: Annotated[str | None, Header(max_length=200)] = None) -> dict:
    """Measure the box on the floor: ``size_m`` = [l, w, h] (l ≥ w, h the height) and its σ
    ``sigma_m``, its pose, the initial (detection) and refined boxes, the checks' verdicts;
    with ``frames`` > 1 refined against several frames at once. Refused (422 with the
    code, the attempt logged in ``GET /v1/attempts``, nothing stored as a measurement):
    ``no_box``, ``no_floor``, ``box_touches_border``, ``several_boxes``, ``too_few_dots``,
    ``refinement_worse_than_start``, ``not_converged``, ``cost_too_high``,
    ``implausible_height``, ``box_too_small`` / ``box_too_large``, ``floor_moved_since_tare``,
    ``uncertainty_too_high`` (at a station: σ above the station's share of its division).
    ``{"station_id": "st1"}`` alone measures with the station's device and roi. With
    ``Idempotency-Key`` (per station) a retry returns the first result and records nothing
    twice."""
    station_id = stations.station_for(who, body.station_id)
    station = stations.station_row(services, station_id)
    recording_id, device_id = _source(devices, body, station)
    roi = body.roi if body.roi is not None else (None if station is None else station.roi)
    cal_id = body.calibration_id
    if cal_id is None and device_id is not None:
        devices.get(device_id)
        cal_id = workflows.active_calibration_id(services, device_id)
    if cal_id is None:
        raise ApiError(422, "no_calibration",
                       "no calibration: give calibration_id, or activate one for the device "
                       "with PUT /v1/devices/{id}/calibration")
    calibration = services.caches.calibration(cal_id)
    forced = workflows.calibration_for_frames(services, cal_id, calibration, recording_id,
                                              device_id, body.force)
    resolved = body.model_dump() | {"calibration_id": cal_id, "station_id": station_id,
                                    "device_id": device_id, "roi": roi}
    try:
        out = measure.dimension(
            services,
            frame_source=_frames_source(services, devices, recording_id, body.frame, device_id,
                                        body.frames),
            calibration=calibration, calibration_id=cal_id, station_id=station_id, roi=roi,
            idempotency_key=idempotency_key, body=resolved, device_id=device_id,
            key_id=who.key_id, calibration_forced=forced,
            cache_key=None if recording_id is None else (recording_id, body.frame),
            frame_ref=None if recording_id is None else {"recording_id": recording_id,
                                                         "frame": body.frame})
    except ApiError as exc:
        services.metrics.measurements.labels(exc.code).inc()
        raise
    services.metrics.measurements.labels("stored").inc()
    return out


@router.get("/v1/stations", response_model=Page[Station])
def list_stations(services: ServicesDep, who: StationKey, limit: Limit = DEFAULT_LIMIT,
                  cursor: Cursor = None) -> dict:
    """The stations by id (a key bound to a station sees only its own)."""
    return stations.list_stations(services, who, limit, cursor)


@router.get("/v1/stations/{station_id}", response_model=Station)
def get_station(station_id: str, services: ServicesDep, who: StationKey) -> dict:
    return stations.get_station(services, stations.station_for(who, station_id))


@router.put("/v1/stations/{station_id}", response_model=Station,
            responses={201: {"model": Station, "description": "created"}})
def put_station(station_id: str, body: StationBody, services: ServicesDep, devices: DevicesDep,
                _: OperatorKey, response: Response) -> dict:
    """Create a station or replace its settings: ``device_id``, ``roi``, ``division_m`` (its
    tare is kept). 201 when created, 200 when replaced."""
    if body.device_id is not None:
        devices.get(body.device_id)  # 404 for an unknown device
    created, out = stations.put_station(services, station_id, body.device_id, body.roi,
                                        body.division_m, body.min_size_m, body.max_size_m,
                                        body.sigma_share)
    response.status_code = 201 if created else 200
    return out


@router.post("/v1/stations/{station_id}/tare", response_model=Tare)
def tare(station_id: str, services: ServicesDep, devices: DevicesDep, who: StationKey,
         body: TareBody | None = None) -> dict:
    """Store the empty floor's plane for the station (from a recorded frame or a capture;
    default: the station's device)."""
    station_id = stations.station_for(who, station_id)
    body = body or TareBody()
    recording_id, device_id = _source(devices, body, stations.station_row(services, station_id))
    frame = _frame_source(services, devices, recording_id, body.frame, device_id)()
    return measure.tare(services, station_id, frame, body.roi,
                        frame_ref=None if recording_id is None else {"recording_id": recording_id,
                                                                     "frame": body.frame})


class VerifyBody(StrictBody):
    reference_m: list[float] = Field(min_length=3, max_length=3,
                                     description="the reference box's [l, w, h], metres")
    recording_id: str | None = Field(None, max_length=40,
                                     description="frames of the reference box (default: "
                                                 "capture `count` now from the station's "
                                                 "device)")
    frames: list[int] | None = Field(None, max_length=1000,
                                     description="positions in the recording (default all)")
    count: int = Field(5, ge=1, le=100, description="frames to capture (without recording_id)")
    calibration_id: str | None = Field(None, max_length=40,
                                       description="default: the device's active calibration")
    force: bool = Field(False, description="use a calibration of another camera anyway")

    @model_validator(mode="after")
    def _lengths(self):
        if any(not (0 < v <= 10) for v in self.reference_m):
            raise ValueError("reference_m: each length must be above 0 and at most 10 m")
        return self


@router.post("/v1/stations/{station_id}/verify", response_model=VerificationOut)
def verify(station_id: str, body: VerifyBody, services: ServicesDep, who: OperatorKey) -> dict:
    """Verify the station against a reference box of known dimensions: N measurements, the
    error and repeatability per dimension and the smallest division (2, 5, 10, 20 mm) met
    (README "Verification"); stored for the station."""
    stations.check_station_id(station_id)
    return verification.verify_station(
        services, station_id, reference_m=body.reference_m, recording_id=body.recording_id,
        frames=body.frames, count=body.count, calibration_id=body.calibration_id,
        force=body.force, key_id=who.key_id)


@router.get("/v1/stations/{station_id}/verifications", response_model=Page[VerificationOut])
def list_verifications(station_id: str, services: ServicesDep, who: StationKey,
                       limit: Limit = DEFAULT_LIMIT, cursor: Cursor = None) -> dict:
    """The station's verifications, newest first."""
    return verification.list_verifications(services, stations.station_for(who, station_id),
                                           limit, cursor)


@router.get("/v1/measurements", response_model=Page[Measurement])
def list_measurements(
    services: ServicesDep, who: StationKey,
    station_id: Annotated[str | None, Query(max_length=80)] = None,
    since: Annotated[datetime | None, Query(description="ISO 8601 time")] = None,
    limit: Limit = DEFAULT_LIMIT, cursor: Cursor = None,
) -> dict:
    """Measurements, newest first, optionally of one station and since a time (a key bound
    to a station: its own)."""
    return measure.list_measurements(services, stations.station_for(who, station_id), since,
                                     limit, cursor)


@router.get("/v1/attempts", response_model=Page[Attempt])
def list_attempts(
    services: ServicesDep, who: StationKey,
    station_id: Annotated[str | None, Query(max_length=80)] = None,
    limit: Limit = DEFAULT_LIMIT, cursor: Cursor = None,
) -> dict:
    """Refused measurement attempts, newest first: the code, the message, the checks and
    the request's provenance (never measurements; a key bound to a station: its own)."""
    return measure.list_attempts(services, stations.station_for(who, station_id), limit,
                                 cursor)


@router.get("/v1/measurements/{measurement_id}", response_model=Measurement)
def get_measurement(measurement_id: str, services: ServicesDep, who: StationKey) -> dict:
    """One stored measurement, as ``POST /v1/dimensioning`` answered it, with ``created_at``."""
    return measure.get_measurement(services, measurement_id, who.station_id)


@router.get("/v1/overlays/{overlay_id}.png", response_class=PNGResponse,
            responses={200: {"content": {"image/png": {}}}})
def overlay(overlay_id: str, services: ServicesDep, _: StationKey) -> FileResponse:
    """The overlay image of a measurement or refinement (IR with the outlines drawn)."""
    path = services.data.overlay(overlay_id)
    if not path.is_file():
        raise ApiError(404, "not_found", f"no overlay {overlay_id!r}")
    return FileResponse(path, media_type="image/png")
