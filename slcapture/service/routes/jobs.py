"""GET /v1/jobs/{id}, DELETE /v1/jobs/{id} (cancel)."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from fastapi import APIRouter
from pydantic import BaseModel

from slcapture.service.deps import OperatorKey, ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES, ApiError
from slcapture.service.files import check_id

router = APIRouter(tags=["jobs"], responses=ERROR_RESPONSES)


class Job(BaseModel):
    id: str
    kind: str
    state: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: float
    stage: str
    result: dict | None
    error: str | None
    cancel_requested: bool
    created_at: datetime
    updated_at: datetime


def job_json(row) -> dict:
    return {k: getattr(row, k) for k in Job.model_fields}


def _row(services, job_id: str):
    row = services.jobs.get(check_id(job_id, "job"))
    if row is None:
        raise ApiError(404, "not_found", f"no job {job_id!r}")
    return row


@router.get("/v1/jobs/{job_id}", response_model=Job)
def get_job(job_id: str, services: ServicesDep, _: StationKey) -> dict:
    return job_json(_row(services, job_id))


@router.delete("/v1/jobs/{job_id}", response_model=Job)
def cancel_job(job_id: str, services: ServicesDep, _: OperatorKey) -> dict:
    """Cancel a queued job at once, a running one at its next stage; a finished one stays."""
    _row(services, job_id)
    return job_json(services.jobs.cancel(job_id))
