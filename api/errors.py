"""Every error the API sends, in the one body of DESIGN.md, with a stable code and a status.

::

    {"error": {"code": "STABLE_CODE", "message": "sentence for an operator", "details": {...}}}

The cell's typed errors (``cell.core.errors``) keep their codes; this module only says which HTTP
status each code gets, and turns FastAPI's and Starlette's own errors (validation, unknown
path, wrong method) into the same body. A 5xx means a bug or a lost device, never bad input.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from cell.core.errors import CellError
from cell.core.jsonable import jsonable as jsonable  # api.events imports it from here
from cell.core.states import TransitionError

log = logging.getLogger(__name__)

# code -> (HTTP status, when it happens). The README's error table is generated from this.
ERROR_CODES: dict[str, tuple[int, str]] = {
    "VALIDATION_ERROR": (422, "the request is malformed or a value is out of range"),
    "UNAUTHORIZED": (401, "the bearer token is missing or wrong"),
    "NOT_FOUND": (404, "no such path, or no job with that id"),
    "METHOD_NOT_ALLOWED": (405, "the path exists but not with that method"),
    "PAYLOAD_TOO_LARGE": (413, "the request body is over api.max_body_bytes"),
    "TARGET_UNKNOWN": (404, "no taught target of that name"),
    "TASK_UNKNOWN": (404, "no task of that name in the task library"),
    "BUSY": (409, "another motion job is running"),
    "HALTED": (409, "the halt latch is set, or the cell has a fault: POST /reset first"),
    "INVALID_STATE": (409, "the cell's state does not allow this now"),
    "NOT_CALIBRATED": (409, "no Jacobian yet, or it does not fit the cameras or the target"),
    "MARKER_NOT_VISIBLE": (409, "the tracker does not see the marker in a camera"),
    "JACOBIAN_ILL_CONDITIONED": (409, "the calibration's Jacobian is (near) singular"),
    "GRASP_FAILED": (409, "the gripper closed on nothing"),
    "UNSTABLE_GAIN": (422, "the configured gains are outside the stability bound"),
    "LIMIT_VIOLATION": (422, "the requested joints are beyond the limits less the margin"),
    "TARGET_UNREACHABLE": (422, "the affine goal is not a motion the marker can make"),
    "DRIVER_UNAVAILABLE": (503, "the robot or a camera cannot be reached"),
    "INTERNAL": (500, "a bug: the message says what failed"),
}

# Faults that the servo loop raises (a job's error, never a request's); if one ever comes
# back from a request, it is a state of the cell, not of the request.
_DEFAULT_CELL_STATUS = 409


def status_for(code: str) -> int:
    """The HTTP status for an error code."""
    entry = ERROR_CODES.get(code)
    return entry[0] if entry is not None else _DEFAULT_CELL_STATUS


class ApiError(CellError):
    """An error of the HTTP layer itself, with its code chosen per instance."""

    def __init__(
        self,
        code: str,
        message: str,
        *,
        headers: dict[str, str] | None = None,
        **details: Any,
    ) -> None:
        super().__init__(message, **details)
        self.api_code = code
        self.headers = headers or {}


def error_body(code: str, message: str, details: dict[str, Any] | None = None) -> dict[str, Any]:
    """The DESIGN.md error body."""
    return {"error": {"code": code, "message": message, "details": jsonable(details or {})}}


def error_response(
    code: str,
    message: str,
    details: dict[str, Any] | None = None,
    *,
    status: int | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    """A JSON response with the error body and the code's status."""
    return JSONResponse(
        error_body(code, message, details),
        status_code=status_for(code) if status is None else status,
        headers=headers,
    )


def _validation_details(exc: RequestValidationError) -> dict[str, Any]:
    problems = []
    for e in exc.errors():
        loc = [str(p) for p in e.get("loc", ())]
        problems.append(
            {"location": ".".join(loc), "reason": str(e.get("msg", "")), "type": e.get("type")}
        )
    return {"problems": problems}


def _validation_message(details: dict[str, Any]) -> str:
    problems = details["problems"]
    if not problems:
        return "the request is not valid"
    first = problems[0]
    where = first["location"] or "the request"
    more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
    return f"{where}: {first['reason']}{more}"


def install_error_handlers(app: FastAPI) -> None:
    """Route every exception that leaves a handler into the error body."""

    @app.exception_handler(ApiError)
    async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.api_code, exc.message, exc.details, headers=exc.headers)

    @app.exception_handler(CellError)
    async def _cell_error(_request: Request, exc: CellError) -> JSONResponse:
        if exc.code == "INTERNAL":
            log.error("internal cell error: %s", exc.message)
        return error_response(exc.code, exc.message, exc.details)

    @app.exception_handler(TransitionError)
    async def _transition(_request: Request, exc: TransitionError) -> JSONResponse:
        return error_response(
            "INVALID_STATE", str(exc), {"state": exc.state.value, "event": exc.event.value}
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        details = _validation_details(exc)
        return error_response("VALIDATION_ERROR", _validation_message(details), details)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(exc.headers or {})
        if exc.status_code == 404:
            return error_response(
                "NOT_FOUND", f"there is no {request.url.path}", {"path": request.url.path}
            )
        if exc.status_code == 405:
            return error_response(
                "METHOD_NOT_ALLOWED",
                f"{request.method} is not allowed on {request.url.path}",
                {"method": request.method, "allow": headers.get("allow", headers.get("Allow", ""))},
                headers=headers,
            )
        if exc.status_code == 413:
            return error_response("PAYLOAD_TOO_LARGE", str(exc.detail), headers=headers)
        if exc.status_code == 401:
            return error_response("UNAUTHORIZED", str(exc.detail), headers=headers)
        if exc.status_code == 400:  # FastAPI: a body it cannot decode; one status for all
            return error_response(
                "VALIDATION_ERROR", f"the request body is not valid: {exc.detail}"
            )
        if exc.status_code < 500:
            return error_response(
                "VALIDATION_ERROR", str(exc.detail), status=exc.status_code, headers=headers
            )
        return error_response("INTERNAL", str(exc.detail), status=exc.status_code)

    @app.exception_handler(Exception)
    async def _bug(_request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error in a request", exc_info=exc)
        return error_response("INTERNAL", f"internal error: {type(exc).__name__}: {exc}")
