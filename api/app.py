"""The FastAPI application: its factory, the lifespan that owns the runtime, and the middleware.

``create_app(config)`` builds the app; uvicorn runs its lifespan, which builds the cell
runtime, starts it, and closes it (robot holding, store closed) on shutdown. The API reads
state from the runtime and sends it commands; it never talks to a driver.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.auth import ApiToken, AuthGate, FailureLimiter, check_token, resolve_token
from api.errors import ERROR_CODES, error_response, install_error_handlers
from api.routes import build_router
from api.truth import TruthLog
from cell.config import CellConfig
from cell.core.credentials import secret_values
from cell.runtime.coordinator import BuiltCell, build_runtime
from tasks.sequence import catalogue

log = logging.getLogger(__name__)

#: Builds the cell at start-up: the runtime, and the simulated world beside it (whose
#: ground truth serves ``/sim/truth``; the runtime itself never holds it).
RuntimeFactory = Callable[[CellConfig], BuiltCell]

API_VERSION = "1.0.0"


def create_app(
    config: CellConfig,
    runtime_factory: RuntimeFactory | None = None,
    *,
    token: ApiToken | None = None,
) -> FastAPI:
    """Build the REST API for the cell that ``config`` describes.

    Args:
        config: the validated cell configuration; ``config.api`` sets the token, the body
            limit and CORS.
        runtime_factory: builds the runtime (and, for a simulated cell, its world) at
            start-up; default :func:`~cell.runtime.coordinator.build_runtime`.
        token: the bearer token; default from ``resolve_token(config)`` (which generates
            and stores one when none is configured).
    """
    factory = runtime_factory or build_runtime
    api_token = check_token(token) if token is not None else resolve_token(config)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            built = factory(config)
            runtime = built.runtime
            await runtime.start()
        except Exception as exc:
            app.state.startup_error = exc  # for ServerThread's message; uvicorn logs it too
            raise
        app.state.runtime = runtime
        app.state.truth = built.truth
        untap: Callable[[], None] = lambda: None  # noqa: E731
        if built.truth is not None:
            # the truth at each job event, for /sim/truth?event= (api/truth.py)
            app.state.truth_log = TruthLog(built.truth)
            untap = runtime.events.tap(app.state.truth_log.on_event)
        try:
            yield
        finally:
            untap()
            await runtime.close()

    app = FastAPI(
        title="Cell controller",
        version=API_VERSION,
        description=_DESCRIPTION,
        lifespan=lifespan,
        openapi_tags=_TAGS,
    )
    app.state.config = config
    app.state.startup_error = None
    app.state.truth = None
    app.state.truth_log = None
    app.state.token = api_token
    # every secret the config holds, masked wherever /status could show one
    app.state.secrets = secret_values(
        {"token": api_token.value, "config": config.model_dump(mode="json")}
    )
    # the users' sequence files are checked now: a bad one stops the server, with its path
    app.state.tasks = catalogue(config.tasks.dirs)
    install_error_handlers(app)
    app.include_router(build_router(with_sim=simulated_only(config)))
    _use_error_body_in_openapi(app)
    # Added innermost first: CORS (preflights carry no token), then the token, then the
    # body limit, so an anonymous client gets 401 before its body is read.
    app.add_middleware(BodyLimit, max_bytes=config.api.max_body_bytes)
    app.state.auth_limiter = FailureLimiter(
        config.api.auth_max_failures, config.api.auth_failure_window_s
    )
    app.add_middleware(
        AuthGate, token=api_token, limiter=app.state.auth_limiter, public=public_paths(app)
    )
    if config.api.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(config.api.cors_origins),
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "Last-Event-ID"],
        )
    return app


def simulated_only(config: CellConfig) -> bool:
    """Whether every device of the cell is simulated: only then are the ``/sim/...``
    endpoints served (a real robot, or a real or replayed camera, has no ground truth)."""
    return config.driver == "sim" and all(c.source == "sim" for c in config.cameras)


def public_paths(app: FastAPI) -> set[str]:
    """The paths served without a token: the health probe and the documentation."""
    docs = (app.openapi_url, app.docs_url, app.redoc_url, app.swagger_ui_oauth2_redirect_url)
    return {"/health", *(p for p in docs if p)}


def _use_error_body_in_openapi(app: FastAPI) -> None:
    """Make the OpenAPI document say what is sent: every 4xx/5xx is our JSON error body,
    including FastAPI's own 422 (which it would document as its HTTPValidationError)."""
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = base()
        error_ref = {"$ref": "#/components/schemas/ErrorBody"}
        for item in schema.get("paths", {}).values():
            for op in item.values():
                responses = op.setdefault("responses", {})
                if (op.get("parameters") or op.get("requestBody")) and "422" not in responses:
                    responses["422"] = {"description": "error: VALIDATION_ERROR"}
                for status, resp in responses.items():
                    if status[:1] in ("4", "5"):
                        resp["content"] = {"application/json": {"schema": error_ref}}
                        if resp.get("description") == "Validation Error":
                            resp["description"] = "error: VALIDATION_ERROR"
        comps = schema.get("components", {}).get("schemas", {})
        for name in ("HTTPValidationError", "ValidationError"):
            comps.pop(name, None)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


class BodyLimit:
    """Refuse request bodies over ``max_bytes`` with 413, before any handler reads them.

    The body is read here (it is small by construction) and replayed to the app, so that
    a body sent without a Content-Length, in chunks, is held to the same limit.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = _content_length(scope)
        if length is not None and length > self.max_bytes:
            await self._refuse(scope, receive, send)
            return
        body = bytearray()
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                await self.app(scope, _replay(message, receive), send)
                return
            body += message.get("body", b"")
            if len(body) > self.max_bytes:
                await self._refuse(scope, receive, send)
                return
            if not message.get("more_body", False):
                break
        first: Message = {"type": "http.request", "body": bytes(body), "more_body": False}
        await self.app(scope, _replay(first, receive), send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = error_response(
            "PAYLOAD_TOO_LARGE",
            f"the request body is over the limit of {self.max_bytes} bytes",
            {"max_body_bytes": self.max_bytes},
            headers={"Connection": "close"},
        )
        await response(scope, receive, send)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


def _replay(first: Message, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return first
        return await receive()

    return replay


_TAGS: list[dict[str, Any]] = [
    {"name": "cell", "description": "health, status, stop and reset"},
    {"name": "calibration", "description": "test movements and the image Jacobian"},
    {"name": "teaching", "description": "jog, teach by showing, taught targets, gripper"},
    {"name": "motion", "description": "servo moves"},
    {"name": "jobs", "description": "motion jobs: start, poll, cancel"},
    {"name": "events", "description": "server-sent events"},
    {"name": "sim", "description": "simulation only"},
]


def _error_table() -> str:
    rows = "\n".join(
        f"| `{code}` | {status} | {why} |" for code, (status, why) in ERROR_CODES.items()
    )
    return "| code | status | when |\n| --- | --- | --- |\n" + rows


_DESCRIPTION = f"""
The cell controller's REST API, for a cell PLC or an MES: visual servoing of a 6-axis robot
with uncalibrated cameras, on the Lie group of 2-D affine maps.

**Auth.** Every endpoint except `/health` and the documentation needs
`Authorization: Bearer <token>`, checked before the body is read; no credentials get 401.
A client (by its address) that sent a wrong token `api.auth_max_failures` times within
`api.auth_failure_window_s` seconds gets 429 `RATE_LIMITED` with `Retry-After` for each
further wrong token until the oldest failure ages out. The right token is always served,
from a locked-out client too: `/stop` stays reachable. A missing or malformed header is not
counted.

**Jobs.** `POST /calibrate`, `POST /move` and `POST /jobs` answer 202 with `{{job_id, href}}`;
poll `href`, or cancel with `POST /jobs/{{id}}/cancel`. One motion job runs at a time; a
second gets 409 `BUSY`. `GET /tasks` lists the tasks that `POST /jobs {{"task", "params"}}`
runs (the built-in jobs and the users' sequence files) with their parameters' JSON schemas;
a job's progress names its current step, and each step is a `job` event on `/events`.

**Units.** Joints in degrees; affine poses in the algebra coordinates of GA(2), 6 per camera
(x, y in px; rotation in rad; dilation and two shears, log-scale); times in seconds.

**Errors.** Every error has the body
`{{"error": {{"code": "...", "message": "...", "details": {{...}}}}}}`:

{_error_table()}
"""
