"""Calibration capture sessions: create, shots with feedback, delete shots, solve."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from pydantic import Field

from slcapture.service import sessions
from slcapture.service.deps import DevicesDep, OperatorKey, ServicesDep
from slcapture.service.errors import ERROR_RESPONSES
from slcapture.service.listing import DEFAULT_LIMIT, MAX_LIMIT
from slcapture.service.models import StrictBody
from slcapture.service.routes.jobs import Job, job_json
from slcapture.service.schemas import Page, Session, SessionInfo, Shot, ShotAnswer
from slcapture.service.tidy import TidyJSONResponse

router = APIRouter(tags=["calibration sessions"], responses=ERROR_RESPONSES)


class CheckerboardBody(StrictBody):
    cols: int = Field(ge=2, le=100, description="inner corners along a row")
    rows: int = Field(ge=2, le=100, description="inner corners along a column")
    square_m: float = Field(gt=0, le=1.0, description="side of one square, metres")


class SessionCreate(StrictBody):
    device_id: str = Field(max_length=80)
    checkerboard: CheckerboardBody | None = None


class ShotCreate(StrictBody):
    reference_plane: dict | None = Field(
        None, description="the known plane {'normal': [x, y, z], 'distance_m': d} (camera "
                          "frame), instead of finding the checkerboard")


class SolveBody(StrictBody):
    """Options of ``core.calibrate.CalibrationOptions`` (defaults: the library's)."""

    pattern_scale: float | None = Field(None, gt=0, le=4)
    center_iterations: int | None = Field(None, ge=0, le=100)
    alternation_iterations: int | None = Field(None, ge=0, le=50)
    free: list[Literal["center", "rotation", "focal"]] | None = Field(None, min_length=1)
    stride_px: int | None = Field(None, ge=1, le=16)
    blur_levels_px: list[float] | None = Field(None, min_length=1, max_length=6)


@router.post("/v1/calibration-sessions", status_code=201, response_model=Session)
def create_session(body: SessionCreate, services: ServicesDep, devices: DevicesDep,
                   _: OperatorKey) -> dict:
    """Start a session on a device, with the checkerboard it will show (or none)."""
    devices.get(body.device_id)
    cb = None if body.checkerboard is None else body.checkerboard.model_dump()
    return sessions.create_session(services, body.device_id, cb)


@router.get("/v1/calibration-sessions", response_model=Page[SessionInfo])
def list_sessions(
    services: ServicesDep, _: OperatorKey,
    device_id: Annotated[str | None, Query(max_length=80)] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = DEFAULT_LIMIT,
    cursor: Annotated[str | None, Query(max_length=200)] = None,
) -> dict:
    """The calibration sessions, newest first, with their number of shots (the page
    reopens the latest of its device after a reload)."""
    return sessions.list_sessions(services, device_id, limit, cursor)


@router.get("/v1/calibration-sessions/{sid}", response_model=Session)
def get_session(sid: str, services: ServicesDep, _: OperatorKey) -> dict:
    """The session with its shots and how they cover the working range."""
    return sessions.session_json(services, sid)


@router.post("/v1/calibration-sessions/{sid}/shots", status_code=201, response_model=ShotAnswer,
             responses={200: {"model": ShotAnswer,
                              "description": "not accepted (e.g. board not found): feedback only"}})
def take_shot(sid: str, services: ServicesDep, devices: DevicesDep, _: OperatorKey,
              body: ShotCreate | None = None):
    """Capture one pose and answer at once with feedback (board found, distance, tilt,
    coverage, what to do next). 201 when the shot was kept, 200 when it was not."""
    row = sessions.session_json(services, sid)
    plane = None if body is None else body.reference_plane
    accepted, answer = sessions.take_shot(services, devices.get(row["device_id"]), sid, plane)
    return TidyJSONResponse(answer, status_code=201 if accepted else 200)


@router.get("/v1/calibration-sessions/{sid}/shots", response_model=list[Shot])
def list_shots(sid: str, services: ServicesDep, _: OperatorKey) -> list[dict]:
    return sessions.list_shots(services, sid)


@router.get("/v1/calibration-sessions/{sid}/shots/{shot_id}", response_model=Shot)
def get_shot(sid: str, shot_id: str, services: ServicesDep, _: OperatorKey) -> dict:
    return sessions.get_shot(services, sid, shot_id)


@router.delete("/v1/calibration-sessions/{sid}/shots/{shot_id}", response_model=Session)
def delete_shot(sid: str, shot_id: str, services: ServicesDep, _: OperatorKey) -> dict:
    """Drop a shot; answers with the session as it is now."""
    return sessions.delete_shot(services, sid, shot_id)


@router.post("/v1/calibration-sessions/{sid}/solve", status_code=202, response_model=Job)
def solve(sid: str, services: ServicesDep, _: OperatorKey, body: SolveBody | None = None) -> dict:
    """Queue the calibration over the session's shots; poll GET /v1/jobs/{id}. The finished
    job's result names the new calibration (``calibration_id``)."""
    options = {} if body is None else body.model_dump(exclude_none=True)
    return job_json(sessions.submit_solve(services, sid, options))
