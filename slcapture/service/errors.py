"""One JSON error shape for every failure, and the handlers that produce it.

Every error body is ``{"error": {"status": int, "code": str, "message": str,
"details": any}}`` where ``message`` says what to change. Bad input is a 4xx;
device trouble is 409/503/504; only a bug in the server is a 500.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from core.formats import FormatError
from drivers.base import CaptureError, DeviceBusy, DeviceNotFound, StreamTimeout

__all__ = [
    "ERROR_CODES",
    "ERROR_RESPONSES",
    "ApiError",
    "ErrorBody",
    "error_response",
    "install_error_handlers",
]

log = logging.getLogger(__name__)

#: every ``code`` an answer can carry, with its status and meaning (README lists the same;
#: ``ApiError`` refuses any other, and the tests check every answer against this list)
ERROR_CODES: dict[str, tuple[int, str]] = {
    "invalid_request": (422, "a field is missing, unknown, of the wrong type or out of range "
                             "(details: [{field, problem}]); 400 for a body that cannot be "
                             "parsed at all (malformed JSON or multipart)"),
    "bad_host": (400, "the Host header names a host this server does not answer to"),
    "unauthorized": (401, "no API key, or a wrong, malformed or revoked one"),
    "forbidden": (403, "the key's scope (or station) does not cover this route"),
    "not_found": (404, "no such route, id or device"),
    "method_not_allowed": (405, "the route exists but not with this method"),
    "too_large": (413, "the body or the upload is larger than the limit"),
    "bad_upload": (422, "the upload is not a usable zip (paths, members, size, layout)"),
    "bad_format": (422, "a recording or calibration file breaks its format"),
    "no_calibration": (422, "no calibration given and none active for the device"),
    "calibration_mismatch": (422, "the frame's camera is not the calibration's (image size)"),
    "calibration_other_device": (409, "the calibration belongs to another camera (serial, or "
                                      "intrinsics beyond the tolerance); \"force\": true uses "
                                      "it anyway"),
    "no_depth": (422, "the frame has no depth image"),
    "no_ir": (422, "the frame has no IR image"),
    "no_floor_found": (422, "no floor plane in the frame (or roi) to tare"),
    # the refusals of a measurement (core.trust.REFUSAL_CODES; nothing is stored as a
    # measurement, the attempt is logged)
    "no_floor": (422, "refused: no floor plane under the box in the depth image"),
    "no_box": (422, "refused: no box on the floor in the frame (or roi)"),
    "box_touches_border": (422, "refused: the box top reaches the edge of the image's depth: "
                                "part of it may be out of view"),
    "several_boxes": (422, "refused: boxes touch each other, or the top is not one "
                           "rectangle"),
    "box_too_small": (422, "refused: a dimension is below the station's min_size_m"),
    "box_too_large": (422, "refused: a dimension is above the station's max_size_m"),
    "not_converged": (422, "refused: the refinement stopped at its iteration limit"),
    "cost_too_high": (422, "refused: the refined cost is above 5 × the calibration's reference "
                           "cost (no dots, another scene, a wrong calibration)"),
    "refinement_worse_than_start": (422, "refused: the refinement could not improve on its "
                                         "start, or ended above it"),
    "floor_moved_since_tare": (422, "refused: the floor moved more than 1° or 1 cm since the "
                                    "station's tare"),
    "implausible_height": (422, "refused: the refined height contradicts the depth's "
                                "top-to-floor distance, or the top would be at the camera"),
    "too_few_dots": (422, "refused: too few projector dots in the box's faces (dark or "
                          "reflective surface, emitter off)"),
    "uncertainty_too_high": (422, "refused: σ of a dimension above the station's allowed share "
                                  "of its division"),
    "nothing_detected": (422, "no primitive of the kind asked for in the depth image"),
    "refinement_failed": (422, "the refinement did not converge to a usable result"),
    "mesh_failed": (422, "the refined primitive cannot be meshed (a plane with no depth near "
                         "it inside the mask)"),
    "non_finite_result": (422, "the computation produced a non-finite number"),
    "too_few_shots": (422, "a solve needs at least 2 shots"),
    "no_stream": (409, "the device's frame has no image of that stream"),
    "pose_changed": (409, "the board moved between a shot's two frames"),
    "idempotency_conflict": (409, "the Idempotency-Key was used for a different request"),
    "device_busy": (409, "the device is in use"),
    "device_unavailable": (503, "the device is not there (not plugged in, failed to open)"),
    "device_error": (503, "the device failed while streaming"),
    "device_timeout": (504, "no frame from the device in time"),
    "compute_unavailable": (503, "a measurement worker process died; try again"),
    "not_ready": (503, "a resource the service needs (database, broker, data store) is not "
                       "reachable (GET /readyz; details: each check)"),
    "job_timeout": (504, "the job of this request did not finish in time on the broker's "
                         "workers (none running?); it was cancelled"),
    "internal_error": (500, "a bug in the server"),
}


class ApiError(Exception):
    """An error to answer with: HTTP status, a short machine code and a message for a person."""

    def __init__(self, status: int, code: str, message: str, details=None) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"undocumented error code {code!r}; add it to ERROR_CODES")
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.details = details


class ErrorDetail(BaseModel):
    status: int
    code: str
    message: str
    details: object | None = None


class ErrorBody(BaseModel):
    """The body of every error response."""

    error: ErrorDetail


#: for ``responses=`` on routes, so that OpenAPI documents the error shape
ERROR_RESPONSES = {
    400: {"model": ErrorBody}, 401: {"model": ErrorBody}, 403: {"model": ErrorBody},
    404: {"model": ErrorBody}, 409: {"model": ErrorBody}, 413: {"model": ErrorBody},
    422: {"model": ErrorBody}, 503: {"model": ErrorBody},
}


def error_response(status: int, code: str, message: str, details=None) -> JSONResponse:
    if code not in ERROR_CODES:
        raise ValueError(f"undocumented error code {code!r}; add it to ERROR_CODES")
    return JSONResponse(
        status_code=status,
        content={"error": {"status": status, "code": code, "message": message, "details": details}},
    )


def _validation_message(errors: list[dict]) -> tuple[str, list[dict]]:
    details = []
    for e in errors:
        if e.get("type") == "json_invalid":  # its loc is a character offset, not a field
            at = [p for p in e.get("loc", ()) if isinstance(p, int)]
            why = (e.get("ctx") or {}).get("error", "invalid JSON")
            where = f" at character {at[0]}" if at else ""
            details.append({"field": "body", "problem": f"malformed JSON ({why}){where}"})
            continue
        loc = ".".join(str(p) for p in e.get("loc", ()) if p not in ("body",)) or "body"
        details.append({"field": loc, "problem": str(e.get("msg", "invalid"))})
    first = details[0] if details else {"field": "body", "problem": "invalid"}
    more = f" (and {len(details) - 1} more)" if len(details) > 1 else ""
    return f"invalid request: {first['field']}: {first['problem']}{more}", details


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api(_: Request, exc: ApiError):
        return error_response(exc.status, exc.code, exc.message, exc.details)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        message, details = _validation_message(list(exc.errors()))
        return error_response(422, "invalid_request", message, details)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException):
        codes = {404: "not_found", 405: "method_not_allowed", 413: "too_large"}
        message = str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = "no such route; the API is documented at /docs and /openapi.json"
        if exc.status_code == 400:  # FastAPI: the body (JSON or multipart) did not parse
            message = ("the request body cannot be parsed: send JSON with Content-Type "
                       "application/json, or a well-formed multipart/form-data upload")
            return error_response(400, "invalid_request", message,
                                  [{"field": "body", "problem": str(exc.detail)}])
        code = codes.get(exc.status_code,
                         "invalid_request" if exc.status_code < 500 else "internal_error")
        return error_response(exc.status_code, code, message)

    @app.exception_handler(FormatError)
    async def _format(request: Request, exc: FormatError):
        # a stored file is named inside the data dir (recordings/rec_…/…), never by its path
        from slcapture.service.workflows import strip_paths

        return error_response(422, "bad_format",
                              strip_paths(str(exc), request.app.state.services.data.root))

    @app.exception_handler(CaptureError)
    async def _capture(_: Request, exc: CaptureError):
        if isinstance(exc, DeviceNotFound):
            return error_response(503, "device_unavailable", str(exc))
        if isinstance(exc, DeviceBusy):
            return error_response(409, "device_busy", str(exc))
        if isinstance(exc, StreamTimeout):
            return error_response(504, "device_timeout", str(exc))
        return error_response(503, "device_error", str(exc))

    @app.exception_handler(Exception)
    async def _bug(_: Request, exc: Exception):
        log.exception("internal error")
        return error_response(500, "internal_error",
                              f"the server failed ({type(exc).__name__}); this is a bug — please "
                              "report it with the request that caused it")
