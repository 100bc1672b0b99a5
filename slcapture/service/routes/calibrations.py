"""Calibrations: upload a zipped calibration.json + pattern, look one up."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, File, Query, UploadFile

from slcapture.service import workflows
from slcapture.service.deps import OperatorKey, ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES
from slcapture.service.listing import DEFAULT_LIMIT, MAX_LIMIT
from slcapture.service.schemas import (
    CalibrationCreated,
    CalibrationDetail,
    CalibrationInfo,
    Page,
)

router = APIRouter(tags=["calibrations"], responses=ERROR_RESPONSES)


@router.post("/v1/calibrations", status_code=201, response_model=CalibrationCreated)
def upload_calibration(
    services: ServicesDep, _: OperatorKey,
    file: Annotated[UploadFile, File(description="a .zip of calibration.json and its pattern")],
) -> dict:
    """Store an uploaded calibration after loading it completely (JSON and pattern)."""
    return workflows.store_uploaded_calibration(services, file.file)


@router.get("/v1/calibrations", response_model=Page[CalibrationInfo])
def list_calibrations(
    services: ServicesDep, _: StationKey,
    source: Literal["upload", "session", "simulator"] | None = None,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = DEFAULT_LIMIT,
    cursor: Annotated[str | None, Query(max_length=200)] = None,
) -> dict:
    """The stored calibrations, newest first (``next_cursor`` pages on)."""
    return workflows.list_calibrations(services, source, limit, cursor)


@router.get("/v1/calibrations/{calibration_id}", response_model=CalibrationDetail)
def get_calibration(calibration_id: str, services: ServicesDep, _: StationKey) -> dict:
    """The calibration JSON (as in calibration.json, with its quality block) plus ``id``,
    ``source`` (upload, session, simulator), ``session_id`` and ``created_at``."""
    return workflows.calibration_json(services, calibration_id)
