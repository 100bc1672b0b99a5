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

__all__ = ["ERROR_RESPONSES", "ApiError", "ErrorBody", "error_response", "install_error_handlers"]

log = logging.getLogger(__name__)


class ApiError(Exception):
    """An error to answer with: HTTP status, a short machine code and a message for a person."""

    def __init__(self, status: int, code: str, message: str, details=None) -> None:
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
    return JSONResponse(
        status_code=status,
        content={"error": {"status": status, "code": code, "message": message, "details": details}},
    )


def _validation_message(errors: list[dict]) -> tuple[str, list[dict]]:
    details = []
    for e in errors:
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
        codes = {404: "not_found", 405: "method_not_allowed"}
        message = str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = "no such route; the API is documented at /docs and /openapi.json"
        return error_response(exc.status_code, codes.get(exc.status_code, "http_error"), message)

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
