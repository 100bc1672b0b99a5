"""GET /v1/jobs/{id}, DELETE /v1/jobs/{id} (cancel)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Query
from pydantic import BaseModel

from slcapture.service.deps import OperatorKey, ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES, ApiError
from slcapture.service.files import check_id
from slcapture.service.listing import DEFAULT_LIMIT, MAX_LIMIT
from slcapture.service.schemas import Page
from slcapture.service.workflows import list_jobs as _list_jobs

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


@router.get("/v1/jobs", response_model=Page[Job])
def list_jobs(
    services: ServicesDep, _: StationKey,
    state: Literal["queued", "running", "done", "failed", "cancelled"] | None = None,
    kind: Annotated[str | None, Query(max_length=40)] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = DEFAULT_LIMIT,
    cursor: Annotated[str | None, Query(max_length=200)] = None,
) -> dict:
    """The jobs, newest first (``next_cursor`` pages on)."""
    return _list_jobs(services, state, kind, limit, cursor, job_json)


@router.get("/v1/jobs/{job_id}", response_model=Job)
def get_job(job_id: str, services: ServicesDep, _: StationKey) -> dict:
    return job_json(_row(services, job_id))


@router.delete("/v1/jobs/{job_id}", response_model=Job)
def cancel_job(job_id: str, services: ServicesDep, _: OperatorKey) -> dict:
    """Cancel a queued job at once, a running one at its next stage; a finished one stays."""
    _row(services, job_id)
    return job_json(services.jobs.cancel(job_id))
