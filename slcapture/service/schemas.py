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
    source: Literal["upload", "capture", "session", "measurement"]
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
    min_size_m: float | None = Field(None, description="the smallest box dimension measured "
                                                       "(smaller: refused box_too_small)")
    max_size_m: float | None = Field(None, description="the largest box dimension measured "
                                                       "(larger: refused box_too_large)")
    sigma_share: float | None = Field(None, description="the share of the division a "
                                                        "dimension's σ may reach (null: 0.5)")
    floor: PlaneJson | None = Field(description="the tared floor plane")
    tared_at: datetime | None
    created_at: datetime | None
    updated_at: datetime | None


class FloorCheck(BaseModel):
    angle_deg: float
    distance_m: float
    moved: bool


class CheckVerdict(BaseModel):
    """One check of ``core.trust`` (refusal code it guards against, passed, value, limit)."""

    code: str
    passed: bool
    value: float | str | None = None
    limit: float | str | None = None
    message: str


class ProvenanceDevice(BaseModel):
    id: str | None = Field(None, description="the device id that captured (None: a recording)")
    vendor: str = ""
    model: str = ""
    serial: str = ""


class Provenance(BaseModel):
    """Where a measurement comes from (README: Provenance)."""

    model_config = ConfigDict(extra="allow")
    device: ProvenanceDevice
    calibration_id: str
    calibration_forced: str | None = None
    recording_id: str | None = Field(None, description="the recording of the frame(s); a "
                                                       "capture-now frame is kept as one")
    frames: list[int] = Field(default_factory=list)
    station_id: str | None = None
    key_id: str | None = Field(None, description="the API key that asked (None: open mode)")
    software_version: str
    roi: list[int] | None = None
    checks: list[CheckVerdict] = Field(default_factory=list)
    sigma: dict | None = None


class VerificationDivision(BaseModel):
    division_m: float
    max_error_m: list[float | None]
    spread_m: list[float | None]
    meets: bool


class VerificationOut(BaseModel):
    """A verification against a reference box (``core.verify``; README "Verification")."""

    model_config = ConfigDict(extra="allow")
    id: str
    station_id: str
    reference_m: list[float]
    n: int
    measured: int
    refused: int
    sizes_m: list[list[float]]
    error_m: list[float | None] = Field(description="mean error (bias) per [l, w, h]")
    max_error_m: list[float | None]
    repeatability_m: list[float | None] = Field(description="standard deviation per [l, w, h]")
    divisions: list[VerificationDivision]
    division_m: float | None = Field(description="the smallest division met (null: none)")
    rule: str
    refusals: list[dict]
    provenance: dict
    created_at: datetime


class Attempt(BaseModel):
    """A refused measurement attempt (logged; never a measurement)."""

    model_config = ConfigDict(extra="allow")
    id: str
    station_id: str | None
    code: str = Field(description="the refusal code (README: Refusals)")
    message: str
    checks: list[CheckVerdict] = Field(default_factory=list)
    created_at: datetime | None = None


class Measurement(BaseModel):
    """A box measured at a station (or on a recorded frame)."""

    id: str
    station_id: str | None
    size_m: list[float] = Field(description="[l, w, h], l ≥ w, h the height", min_length=3,
                                max_length=3)
    sigma_m: list[float] | None = Field(None, description="the σ of [l, w, h] (core."
                                        "uncertainty: noise and the model's floor)",
                                        min_length=3, max_length=3)
    frames: int | None = Field(None, description="the frames it was refined against")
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
    calibration_forced: str | None = Field(None, description="why the calibration is not this "
                                                             "camera's, when forced")
    checks: list[CheckVerdict] = Field(default_factory=list,
                                       description="the verdicts of the checks it passed")
    provenance: Provenance | None = Field(None, description="where it comes from")
    sigma: dict | None = Field(None, description="the refinement's σ, when it gives one")
    created_at: datetime | None = None


class DeviceCamera(BaseModel):
    width: int
    height: int


class Device(BaseModel):
    id: str
    uri: str
    available: bool
    error: str | None = Field(description="why the device is unavailable")
    info: dict | None = Field(None, description="vendor, model, serial, backend, uri …")
    emitter: bool | None = None
    camera: DeviceCamera | None = None
    grabber: dict | None = Field(None, description="the grabber thread's state and counters")
    calibration_id: str | None = Field(description="the active calibration")


class EmitterState(BaseModel):
    id: str
    emitter: bool


class ActiveCalibration(BaseModel):
    id: str
    calibration_id: str
    forced: str | None = Field(None, description="why the calibration is not this camera's, "
                                                 "when the activation was forced")


class Activation(BaseModel):
    """One activation of a calibration on a camera (by its serial)."""

    id: str
    device_id: str
    device_serial: str
    calibration_id: str
    forced: str | None = None
    activated_at: datetime


class RecordingCreated(BaseModel):
    id: str
    frames: int


class RecordingDetail(RecordingInfo):
    recording: dict = Field(description="recording.json as stored")


class CalibrationCreated(BaseModel):
    id: str
    quality: dict


class CalibrationDetail(BaseModel):
    """calibration.json as stored (unknown keys kept) with the service's fields beside it."""

    model_config = ConfigDict(extra="allow")
    format: str
    camera: dict
    projector: dict
    camera_to_projector: dict
    pattern: str
    quality: dict
    id: str
    source: Literal["upload", "session", "simulator"]
    session_id: str | None
    created_at: datetime


class Coverage(BaseModel):
    bins: list[dict] = Field(description="[{from_m, to_m, shots}]")
    shots: int
    tilted: int
    outside_range: int
    ready: bool
    advice: str


class Shot(BaseModel):
    id: str
    session_id: str
    emitter: bool
    reference_plane: dict | None
    feedback: dict = Field(description="board_found, distance_m, tilt_deg, warnings, …")
    created_at: datetime


class Session(BaseModel):
    id: str
    device_id: str
    checkerboard: dict | None
    created_at: datetime
    shots: list[Shot]
    coverage: Coverage


class ShotAnswer(BaseModel):
    accepted: bool
    shot: Shot | None = Field(description="the shot kept (null: not kept)")
    feedback: dict = Field(description="board_found, distance_m, tilt_deg, "
                                       "depth_disagreement_m, warnings, coverage, next")


class Refinement(BaseModel):
    """``slcapture refine --json``'s object, plus ``id`` and ``overlay_url``."""

    id: str
    overlay_url: str
    primitive: Literal["plane", "sphere", "cuboid"]
    initial: dict = Field(description="primitive JSON")
    refined: dict = Field(description="primitive JSON")
    cost: dict = Field(description="{initial, final}")
    iterations: int
    elapsed_s: float
    method: str
    stop_reason: str
    n_pixels: int
    projector_f: float | None = Field(None, description="with refine_projector_f")
    sigma: dict | None = Field(None, description="the refined primitive's 1σ (plane "
                               "{normal_deg, distance_m}, sphere {center_m, radius_m}, cuboid "
                               "{size_m, center_m})")
    mesh_url: str | None = Field(None, description="with \"mesh\": true: the refined "
                                 "primitive's PLY mesh")
    calibration_forced: str | None = Field(None, description="why the calibration is not this "
                                                             "camera's, when forced")
    checks: list[CheckVerdict] = Field(default_factory=list,
                                       description="the verdicts of the checks it passed")


class Tare(BaseModel):
    station_id: str
    floor: PlaneJson
    support_px: int
    rms_m: float
    distance_m: float = Field(description="where the optical axis meets the floor")
    tilt_deg: float
    tared_at: datetime
