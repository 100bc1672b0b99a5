"""Recordings: upload a zipped recording directory, look one up."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, UploadFile

from slcapture.service import workflows
from slcapture.service.deps import OperatorKey, ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES

router = APIRouter(tags=["recordings"], responses=ERROR_RESPONSES)


@router.post("/v1/recordings", status_code=201)
def upload_recording(
    services: ServicesDep, _: OperatorKey,
    file: Annotated[UploadFile, File(description="a .zip of a recording directory")],
) -> dict:
    """Store an uploaded recording (``recording.json`` + ``frames/``); every frame is validated."""
    return workflows.store_uploaded_recording(services, file.file)


@router.get("/v1/recordings/{recording_id}")
def get_recording(recording_id: str, services: ServicesDep, _: StationKey) -> dict:
    """The recording's metadata: device, camera, depth unit and frame entries."""
    return workflows.recording_json(services, recording_id)
