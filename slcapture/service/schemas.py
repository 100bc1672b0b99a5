"""Typed answers, so that ``/openapi.json`` describes what each route returns.

Request bodies live beside their routes (``StrictBody``); these are the
shapes of the answers: lists (``Page[...]``), the summaries in them, stations
and measurements. They allow no field the route does not fill.
"""

from __future__ import annotations

from datetime import datetime
from typing import Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "CalibrationInfo",
    "FloorCheck",
    "Measurement",
    "Page",
    "RecordingInfo",
    "SessionInfo",
    "Station",
]

T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    """One page of a list, newest first; pass ``next_cursor`` as ``?cursor=`` for the next."""

    items: list[T]
    next_cursor: str | None = Field(description="null on the last page")


class CalibrationInfo(BaseModel):
    id: str
    source: Literal["upload", "session", "simulator"]
    session_id: str | None
    created_at: datetime


class RecordingInfo(BaseModel):
    id: str
    frames: int
    source: Literal["upload", "capture", "session"]
    device_id: str | None
    created_at: datetime


class SessionInfo(BaseModel):
    id: str
    device_id: str
    checkerboard: dict | None
    shots: int = Field(description="shots kept so far")
    created_at: datetime


class PlaneJson(BaseModel):
    model_config = ConfigDict(extra="forbid")
    normal: list[float] = Field(min_length=3, max_length=3)
    distance_m: float


class Station(BaseModel):
    id: str
    device_id: str | None = Field(description="the camera that measures at this station")
    roi: list[int] | None = Field(description="[x, y, w, h] where the box stands")
    division_m: float | None = Field(description="the scale division: measurements are "
                                                 "rounded to it")
    floor: PlaneJson | None = Field(description="the tared floor plane")
    tared_at: datetime | None
    created_at: datetime | None
    updated_at: datetime | None


class FloorCheck(BaseModel):
    angle_deg: float
    distance_m: float
    moved: bool


class Measurement(BaseModel):
    """A box measured at a station (or on a recorded frame)."""

    id: str
    station_id: str | None
    size_m: list[float] = Field(description="[l, w, h], l ≥ w, h the height", min_length=3,
                                max_length=3)
    center_m: list[float] = Field(min_length=3, max_length=3)
    rotation: list[list[float]] = Field(description="columns: the box axes, camera frame")
    initial: dict = Field(description="the detected box (cuboid JSON), support_px, rms_m")
    refined: dict = Field(description="the refined box (cuboid JSON), cost, iterations, "
                                      "stop_reason, method (and projector_f)")
    elapsed_s: float
    overlay_url: str
    floor: PlaneJson
    floor_check: FloorCheck | None = Field(None, description="how far the floor moved since "
                                                             "the station's tare")
    division_m: float | None = Field(None, description="the station's scale division")
    device_id: str | None = Field(None, description="the camera, when one captured the frame")
    calibration_id: str | None = Field(None, description="the calibration it was measured with")
    created_at: datetime | None = None
