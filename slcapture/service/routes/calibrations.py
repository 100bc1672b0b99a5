"""Calibrations: upload a zipped calibration.json + pattern, look one up."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, UploadFile

from slcapture.service import workflows
from slcapture.service.deps import OperatorKey, ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES

router = APIRouter(tags=["calibrations"], responses=ERROR_RESPONSES)


@router.post("/v1/calibrations", status_code=201)
def upload_calibration(
    services: ServicesDep, _: OperatorKey,
    file: Annotated[UploadFile, File(description="a .zip of calibration.json and its pattern")],
) -> dict:
    """Store an uploaded calibration after loading it completely (JSON and pattern)."""
    return workflows.store_uploaded_calibration(services, file.file)


@router.get("/v1/calibrations/{calibration_id}")
def get_calibration(calibration_id: str, services: ServicesDep, _: StationKey) -> dict:
    """The calibration JSON (as in calibration.json, with its quality block) plus ``id``,
    ``source`` (upload, session, simulator), ``session_id`` and ``created_at``."""
    return workflows.calibration_json(services, calibration_id)
