"""Recordings: upload a zipped recording directory, look one up."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, File, Query, UploadFile

from slcapture.service import workflows
from slcapture.service.deps import OperatorKey, ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES
from slcapture.service.listing import DEFAULT_LIMIT, MAX_LIMIT
from slcapture.service.schemas import Page, RecordingCreated, RecordingDetail, RecordingInfo

router = APIRouter(tags=["recordings"], responses=ERROR_RESPONSES)


@router.post("/v1/recordings", status_code=201, response_model=RecordingCreated)
def upload_recording(
    services: ServicesDep, _: OperatorKey,
    file: Annotated[UploadFile, File(description="a .zip of a recording directory")],
) -> dict:
    """Store an uploaded recording (``recording.json`` + ``frames/``); every frame is validated."""
    return workflows.store_uploaded_recording(services, file.file)


@router.get("/v1/recordings", response_model=Page[RecordingInfo])
def list_recordings(
    services: ServicesDep, _: StationKey,
    source: Literal["upload", "capture", "session", "measurement"] | None = None,
    device_id: Annotated[str | None, Query(max_length=80)] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = DEFAULT_LIMIT,
    cursor: Annotated[str | None, Query(max_length=200)] = None,
) -> dict:
    """The stored recordings, newest first (``next_cursor`` pages on)."""
    return workflows.list_recordings(services, source, device_id, limit, cursor)


@router.get("/v1/recordings/{recording_id}", response_model=RecordingDetail)
def get_recording(recording_id: str, services: ServicesDep, _: StationKey) -> dict:
    """The recording's metadata: device, camera, depth unit and frame entries."""
    return workflows.recording_json(services, recording_id)
