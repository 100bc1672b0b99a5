"""Devices: list, latest frame, live preview, emitter, active calibration, capture a recording."""

from __future__ import annotations

import time
from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import Response, StreamingResponse
from pydantic import Field

from drivers.base import CaptureError
from slcapture.service import workflows
from slcapture.service.deps import DevicesDep, OperatorKey, ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES, ApiError
from slcapture.service.imaging import (
    JPEGResponse,
    MJPEGResponse,
    PNGResponse,
    encode_png16,
    preview_with_board,
)
from slcapture.service.listing import DEFAULT_LIMIT, MAX_LIMIT
from slcapture.service.models import StrictBody
from slcapture.service.schemas import (
    Activation,
    ActiveCalibration,
    Device,
    EmitterState,
    Page,
    RecordingCreated,
)

router = APIRouter(tags=["devices"], responses=ERROR_RESPONSES)

Limit = Annotated[int, Query(ge=1, le=MAX_LIMIT, description="items per page")]
Cursor = Annotated[str | None, Query(max_length=200,
                                     description="next_cursor of the previous page")]


class EmitterBody(StrictBody):
    on: bool


class ActivateBody(StrictBody):
    calibration_id: str = Field(max_length=40)
    force: bool = Field(False, description="activate a calibration of another camera (another "
                                           "serial, or other intrinsics) anyway")


class CaptureBody(StrictBody):
    frames: int = Field(1, ge=1, description="how many frames to record (bounded by the server)")


@router.get("/v1/devices", response_model=list[Device])
def list_devices(services: ServicesDep, devices: DevicesDep, _: StationKey) -> list[dict]:
    """The configured devices, each with availability, emitter state, grabber state and the
    active calibration."""
    out = devices.describe()
    for d in out:
        d["calibration_id"] = workflows.active_calibration_id(services, d["id"])
    return out


@router.get("/v1/devices/{device_id}/frame", response_class=PNGResponse,
            responses={200: {"content": {"image/png": {}}, "description": "16-bit PNG"}})
def latest_frame(device_id: str, devices: DevicesDep, _: StationKey,
                 stream: Literal["ir", "depth"] = "ir") -> Response:
    """The latest frame's IR (raw intensity) or depth (device units) as a 16-bit PNG."""
    _, grabber = devices.get(device_id).require()
    frame = grabber.fresh_frame(max_age_s=2.0, timeout_s=10.0)
    image = frame.ir if stream == "ir" else frame.depth
    if image is None:
        raise ApiError(409, "no_stream", f"device {device_id}'s latest frame has no {stream} image "
                       f"(emitter {'on' if frame.emitter else 'off'}); try the other stream")
    return Response(encode_png16(image), media_type="image/png",
                    headers={"X-Frame-Sequence": str(frame.sequence),
                             "X-Emitter": "on" if frame.emitter else "off"})


BoardQuery = Annotated[str | None, Query(
    pattern=r"^[0-9]{1,3}x[0-9]{1,3}$",
    description="COLSxROWS inner corners (e.g. 8x6): draw the checkerboard where it is found "
                "(X-Board-Found: yes|no)")]


def _board_size(board: str | None) -> tuple[int, int] | None:
    if board is None:
        return None
    cols, rows = (int(v) for v in board.split("x"))
    if cols < 2 or rows < 2:
        raise ApiError(422, "invalid_request", "board needs at least 2x2 inner corners",
                       [{"field": "query.board", "problem": "fewer than 2x2 corners"}])
    return cols, rows


def _found(found: bool | None) -> dict:
    return {} if found is None else {"X-Board-Found": "yes" if found else "no"}


@router.get("/v1/devices/{device_id}/preview.jpg", response_class=JPEGResponse,
            responses={200: {"content": {"image/jpeg": {}}}})
def preview_snapshot(device_id: str, devices: DevicesDep, _: StationKey,
                     board: BoardQuery = None) -> Response:
    """The latest IR frame as a display-scaled 8-bit JPEG (with ``board``: the checkerboard
    drawn where it is found)."""
    size = _board_size(board)
    _, grabber = devices.get(device_id).require()
    frame = grabber.fresh_frame(max_age_s=2.0, timeout_s=10.0)
    image = frame.ir if frame.ir is not None else frame.depth
    jpeg, found = preview_with_board(image, size)
    return Response(jpeg, media_type="image/jpeg",
                    headers={"Cache-Control": "no-store", **_found(found)})


@router.get("/v1/devices/{device_id}/preview.mjpg", response_class=MJPEGResponse,
            responses={200: {"content": {"multipart/x-mixed-replace": {}}}})
def preview(device_id: str, devices: DevicesDep, _: StationKey,
            frames: int | None = Query(None, ge=1, le=100000,
                                       description="end the stream after this many frames"),
            fps: float = Query(5.0, gt=0, le=30), board: BoardQuery = None) -> StreamingResponse:
    """Live IR preview as MJPEG (multipart/x-mixed-replace), display-scaled to 8 bit; with
    ``board`` each part has the checkerboard drawn and an ``X-Board-Found`` header."""
    size = _board_size(board)
    handle = devices.get(device_id)
    _, grabber = handle.require()

    def parts():
        sent, last_seq, period = 0, None, 1.0 / fps
        while frames is None or sent < frames:
            t0 = time.monotonic()
            frame = grabber.latest()
            if frame is None or frame.sequence == last_seq:
                try:
                    frame = grabber.wait_frame(
                        newer_than_ns=None if frame is None else frame.host_monotonic_ns,
                        timeout_s=5.0)
                except CaptureError:  # the device stopped: end the stream (the client reconnects)
                    return
            last_seq = frame.sequence
            image = frame.ir if frame.ir is not None else frame.depth
            jpeg, found = preview_with_board(image, size)
            extra = "".join(f"{k}: {v}\r\n" for k, v in _found(found).items()).encode()
            yield (b"--frame\r\nContent-Type: image/jpeg\r\n" + extra + b"Content-Length: "
                   + str(len(jpeg)).encode() + b"\r\n\r\n" + jpeg + b"\r\n")
            sent += 1
            time.sleep(max(0.0, period - (time.monotonic() - t0)))

    return StreamingResponse(parts(), media_type="multipart/x-mixed-replace; boundary=frame")


@router.put("/v1/devices/{device_id}/emitter", response_model=EmitterState)
def set_emitter(device_id: str, body: EmitterBody, devices: DevicesDep,
                _: OperatorKey) -> dict:
    """Switch the device's projector on or off."""
    handle = devices.get(device_id)
    camera, _g = handle.require()
    with handle.lock:
        camera.set_emitter(body.on)
    return {"id": device_id, "emitter": camera.emitter}


@router.put("/v1/devices/{device_id}/calibration", response_model=ActiveCalibration)
def activate_calibration(device_id: str, body: ActivateBody, services: ServicesDep,
                         devices: DevicesDep, _: OperatorKey) -> dict:
    """Make a stored calibration the device's active one (used when a request names none),
    keyed by the device's serial. 409 ``calibration_other_device`` when it belongs to another
    camera, unless ``force`` (the answer's ``forced`` then says why)."""
    devices.get(device_id)
    forced = workflows.activate_calibration(services, device_id, body.calibration_id,
                                            body.force)
    return {"id": device_id, "calibration_id": body.calibration_id, "forced": forced}


@router.get("/v1/devices/{device_id}/calibrations", response_model=Page[Activation])
def list_activations(device_id: str, services: ServicesDep, devices: DevicesDep,
                     _: StationKey, limit: Limit = DEFAULT_LIMIT,
                     cursor: Cursor = None) -> dict:
    """The history of the device's calibration activations, newest first (keyed by the
    device's serial: the first is the active one)."""
    devices.get(device_id)
    return workflows.list_activations(services, device_id, limit, cursor)


@router.post("/v1/devices/{device_id}/recordings", status_code=201,
             response_model=RecordingCreated)
def capture_recording(device_id: str, body: CaptureBody, services: ServicesDep,
                      devices: DevicesDep, _: OperatorKey) -> dict:
    """Capture ``frames`` new frames from the device into a new recording."""
    if body.frames > services.settings.max_capture_frames:
        raise ApiError(422, "invalid_request",
                       f"frames must be at most {services.settings.max_capture_frames}")
    return workflows.capture_recording(services, devices.get(device_id), body.frames)
