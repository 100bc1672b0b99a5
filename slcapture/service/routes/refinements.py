"""POST /v1/refinements — refine a plane, sphere or cuboid in a recorded frame."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter
from fastapi.responses import FileResponse, Response
from pydantic import Field

from slcapture.service import measure, workflows
from slcapture.service.db import RefinementRow
from slcapture.service.deps import ServicesDep, StationKey
from slcapture.service.errors import ERROR_RESPONSES, ApiError
from slcapture.service.files import check_id
from slcapture.service.models import Roi, StrictBody
from slcapture.service.schemas import Refinement

router = APIRouter(tags=["refinements"], responses=ERROR_RESPONSES)


class PLYResponse(Response):
    """A PLY answer (so that OpenAPI documents ``application/ply``, not JSON)."""

    media_type = "application/ply"


class RefineBody(StrictBody):
    recording_id: str = Field(max_length=40)
    frame: int = Field(0, ge=0)
    calibration_id: str = Field(max_length=40)
    primitive: Literal["plane", "sphere", "cuboid"]
    init: dict | None = Field(None, description="initial primitive JSON; default: detected")
    mask_png_base64: str | None = Field(None, max_length=20_000_000)
    roi: Roi | None = None
    method: Literal["fast", "paper"] = "fast"
    refine_projector_f: bool = Field(
        False, description="also refine the projector focal length (a laser wavelength drift "
                           "since the calibration; fast, planes and boxes on their floor)")
    mesh: bool = Field(
        False, description="also write the refined primitive as a PLY mesh (camera frame, "
                           "metres); the answer then has 'mesh_url'")
    force: bool = Field(
        False, description="refine with a calibration of another camera (another serial, or "
                           "other intrinsics) anyway; the answer's calibration_forced says why")


@router.post("/v1/refinements", response_model=Refinement, response_model_exclude_none=True)
def create_refinement(body: RefineBody, services: ServicesDep, _: StationKey) -> dict:
    """The same JSON as ``slcapture refine --json``, plus ``id`` and ``overlay_url`` (and
    ``mesh_url`` with ``"mesh": true``)."""
    frame = services.caches.frame(body.recording_id, body.frame)
    calibration = services.caches.calibration(body.calibration_id)
    forced = workflows.calibration_for_frames(services, body.calibration_id, calibration,
                                              body.recording_id, None, body.force)
    mask = (None if body.mask_png_base64 is None
            else measure.decode_mask(body.mask_png_base64, frame.camera.shape))
    out = measure.refinement(services, frame=frame, calibration=calibration,
                             kind=body.primitive, init=body.init, mask=mask, roi=body.roi,
                             method=body.method,
                             refine_projector_f=body.refine_projector_f, mesh=body.mesh,
                             job_params={"recording_id": body.recording_id,
                                         "frame": body.frame,
                                         "calibration_id": body.calibration_id,
                                         "kind": body.primitive, "init": body.init,
                                         "mask_png_base64": body.mask_png_base64,
                                         "roi": None if body.roi is None else list(body.roi),
                                         "method": body.method,
                                         "refine_projector_f": body.refine_projector_f,
                                         "mesh": body.mesh})
    return out if forced is None else {**out, "calibration_forced": forced}


@router.get("/v1/meshes/{mesh_id}.ply", response_class=PLYResponse,
            responses={200: {"content": {"application/ply": {}}}})
def mesh(mesh_id: str, services: ServicesDep, _: StationKey) -> FileResponse:
    """The PLY mesh of a refined primitive (a refinement posted with ``"mesh": true``)."""
    path = services.data.mesh(mesh_id)
    if not path.is_file():
        raise ApiError(404, "not_found", f"no mesh {mesh_id!r}")
    return FileResponse(path, media_type="application/ply")


@router.get("/v1/refinements/{refinement_id}", response_model=Refinement,
            response_model_exclude_none=True)
def get_refinement(refinement_id: str, services: ServicesDep, _: StationKey) -> dict:
    row = services.db.get(RefinementRow, check_id(refinement_id, "refinement"))
    if row is None:
        raise ApiError(404, "not_found", f"no refinement {refinement_id!r}")
    return row.result
