"""Every error the API sends, in the one body of DESIGN.md, with a stable code and a status.

::

    {"error": {"code": "STABLE_CODE", "message": "sentence for an operator", "details": {...}}}

The cell's typed errors (``cell.core.errors``) keep their codes; this module only says which HTTP
status each code gets, and turns FastAPI's and Starlette's own errors (validation, unknown
path, wrong method) into the same body. A 5xx means a bug, a lost device or a misconfigured
server, never bad input.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from cell.core.errors import CellError, ConfigError
from cell.core.jsonable import jsonable as jsonable  # api.events imports it from here
from cell.core.states import TransitionError

log = logging.getLogger(__name__)

# code -> (HTTP status, when it happens). The README's error table is generated from this.
# The HTTP layer's own refusals (unknown path, wrong method, body) each have their code here
# too; ``HTTP_STATUS_CODES`` says which code a framework status becomes.
ERROR_CODES: dict[str, tuple[int, str]] = {
    "VALIDATION_ERROR": (422, "the request is malformed or a value is out of range"),
    "BAD_REQUEST": (400, "the HTTP layer refused the request; the message says why"),
    "UNAUTHORIZED": (401, "the bearer token is missing or wrong"),
    "NOT_FOUND": (404, "no such path, or no job with that id"),
    "METHOD_NOT_ALLOWED": (405, "the path exists but not with that method (`Allow` says which)"),
    "PAYLOAD_TOO_LARGE": (413, "the request body is over `api.max_body_bytes`"),
    "RATE_LIMITED": (
        429,
        "a wrong token from a client with too many failed authentications: wait "
        "`Retry-After` seconds (the right token is still served)",
    ),
    "UNSUPPORTED_MEDIA_TYPE": (415, "the request body is not sent as `application/json`"),
    "TARGET_UNKNOWN": (404, "no taught target of that name"),
    "TASK_UNKNOWN": (404, "no task of that name in the task library"),
    "BUSY": (409, "another motion job is running"),
    "RECOVERY_NEEDED": (
        409,
        "a part may be held after a halt or a restart: only a jog, then `POST /recover`",
    ),
    "GRIPPER_HOLDING": (409, "the gripper holds a part; a job that grasps one needs it empty"),
    "HALTED": (409, "the halt latch is set, or the cell has a fault: `POST /reset` first"),
    "INVALID_STATE": (409, "the cell's state does not allow this now"),
    "NOT_CALIBRATED": (409, "no Jacobian yet, or it does not fit the cameras or the target"),
    "MARKER_NOT_VISIBLE": (409, "the tracker does not see the marker in a camera"),
    "JACOBIAN_ILL_CONDITIONED": (409, "the calibration's Jacobian is (near) singular"),
    "GRASP_FAILED": (409, "the gripper closed on nothing"),
    "LIMIT_VIOLATION": (422, "the requested joints are beyond the limits less the margin"),
    "KEEP_OUT": (
        422,
        "the target is in a `safety.keep_out` box, or the straight joint path crosses one "
        "(as a job's error: a servo tick would have entered one; the robot holds)",
    ),
    "CAMERA_MOVED": (
        409,
        "a camera moved since calibration: re-calibrate, then teach its targets again",
    ),
    "TARGET_UNREACHABLE": (422, "the affine goal is not a motion the marker can make"),
    "TARGET_NEEDS_OBJECT": (
        422,
        "the target was taught at a die: a job (pick_place, dice_tower) finds the die for it",
    ),
    "OBJECT_NOT_FOUND": (409, "vision found no die (or too few) where the request needs one"),
    # A job's error only (GET /jobs/{id}); should one come back from a request, it is a
    # state of the cell, hence 409.
    "DIVERGED": (409, "job: the control error kept growing; the robot holds"),
    "OVERRUN": (409, "job: the servo loop missed its period too often; the robot holds"),
    "MOVE_TIMEOUT": (409, "job: the move did not arrive within `control.timeout_s`"),
    "FOLLOWING_ERROR": (409, "a joint strayed from its set-point or did not move: the robot holds"),
    "ESTOP": (409, "the robot controller reports an emergency stop: release it, motors on, reset"),
    "MOTORS_OFF": (409, "the robot controller's drives are off: switch them on, then reset"),
    "MANUAL_MODE": (409, "the controller is in manual mode: task jobs need auto mode"),
    "FAULT": (409, "job: the servo loop stopped on a fault; the message says which"),
    "CANCELLED": (409, "job: cancelled, or ended by `/stop`"),
    "INTERRUPTED": (409, "job: the server stopped while the job ran"),
    "SHUTDOWN": (409, "job: the server was stopped (SIGTERM) mid-job; the robot held"),
    # The server's fault, never the client's: fix the config file and restart.
    "CONFIG_ERROR": (503, "the server's config cannot serve this: the message names the key"),
    "UNSTABLE_GAIN": (503, "the configured gains are outside the stability bound"),
    "DRIVER_UNAVAILABLE": (503, "the robot or a camera cannot be reached"),
    "STORE_UNAVAILABLE": (
        503,
        "the database cannot be written (locked, disk full, read-only): nothing was written",
    ),
    "INTERNAL": (500, "a bug: the message says what failed"),
}

# The statuses that Starlette and FastAPI raise themselves (HTTPException), by code. Any
# other 4xx becomes BAD_REQUEST. FastAPI's 400 (a body it cannot decode) is answered as
# VALIDATION_ERROR, like every other malformed body.
HTTP_STATUS_CODES: dict[int, str] = {
    400: "VALIDATION_ERROR",
    401: "UNAUTHORIZED",
    404: "NOT_FOUND",
    405: "METHOD_NOT_ALLOWED",
    413: "PAYLOAD_TOO_LARGE",
    415: "UNSUPPORTED_MEDIA_TYPE",
}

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


def http_error(
    status: int, detail: str, method: str, path: str, headers: Mapping[str, str] | None = None
) -> tuple[str, str, dict[str, Any]]:
    """(code, operator sentence, details) for a 4xx that the HTTP framework raised."""
    code = HTTP_STATUS_CODES.get(status, "BAD_REQUEST")
    if code == "NOT_FOUND":
        return code, f"there is no {path}", {"path": path}
    if code == "METHOD_NOT_ALLOWED":
        allow = (headers or {}).get("allow", (headers or {}).get("Allow", ""))
        details = {"method": method, "allow": allow}
        return code, f"{method} is not allowed on {path} (allowed: {allow})", details
    if code == "VALIDATION_ERROR":
        return code, f"the request body is not valid: {detail}", {}
    if code == "UNSUPPORTED_MEDIA_TYPE":
        return code, "send the request body as JSON, with Content-Type: application/json", {}
    if code == "BAD_REQUEST":
        phrase = _phrase(status)
        return code, f"the request was refused ({status} {phrase}): {detail}", {"status": status}
    return code, detail, {}


def _phrase(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "unknown status"


def install_error_handlers(app: FastAPI) -> None:
    """Route every exception that leaves a handler into the error body."""

    @app.exception_handler(ApiError)
    async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.api_code, exc.message, exc.details, headers=exc.headers)

    @app.exception_handler(CellError)
    async def _cell_error(_request: Request, exc: CellError) -> JSONResponse:
        if exc.code == "INTERNAL":
            log.error("internal cell error: %s", exc.message)
        if isinstance(exc, ConfigError):
            # The routes check every request value before they call the runtime (and raise
            # VALIDATION_ERROR themselves), so a ConfigError from the runtime is the
            # server's config, not the client's request.
            log.error("config error while serving a request: %s", exc.message)
            return error_response(
                "CONFIG_ERROR",
                f"the server is misconfigured: {exc.message}; fix its config and restart",
                exc.details,
            )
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
        if exc.status_code >= 500:
            return error_response("INTERNAL", str(exc.detail), status=exc.status_code)
        code, message, details = http_error(
            exc.status_code, str(exc.detail), request.method, request.url.path, exc.headers
        )
        return error_response(code, message, details, headers=dict(exc.headers or {}))

    @app.exception_handler(Exception)
    async def _bug(_request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error in a request", exc_info=exc)
        return error_response("INTERNAL", f"internal error: {type(exc).__name__}: {exc}")
