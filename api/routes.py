"""The routes of DESIGN.md's contract table. Each handler validates, then asks the runtime.

Handlers never touch a driver: they call ``CellRuntime`` coroutines and read its store.
They never wait on the store on the event loop: writes go to the store's writer thread
(``await store.write``), reads to a worker thread, and ``/status``, ``/health`` and
``/stop`` read nothing from the database.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Coroutine
from typing import Annotated, Any

from fastapi import APIRouter, Body, Path, Query, Request, Response, Security
from fastapi.routing import APIRoute

from api import schemas as s
from api.auth import bearer_scheme, check_request
from api.errors import ERROR_CODES, ApiError, jsonable
from api.events import EventStreamResponse, event_stream
from cell.core.credentials import mask_strings
from cell.core.errors import DriverUnavailable, TargetUnknown
from cell.core.states import health_ready
from cell.runtime.coordinator import CellRuntime
from cell.runtime.steps import Via
from cell.runtime.store import JobRecord, TargetRecord
from tasks.registry import TaskSpec, start_task

# One server-sent event as a client parses it: every field is text, ``data`` holds JSON.
_SSE_EVENT_SCHEMA: dict[str, object] = {
    "type": "object",
    "properties": {
        "id": {"type": "string"},
        "event": {"type": "string", "enum": ["state", "job", "fault", "info"]},
        "data": {"type": "string", "description": "the event as JSON"},
        "retry": {"type": "integer"},
    },
    "required": ["data"],
}


class ProtectedRoute(APIRoute):
    """A route that checks the bearer token before anything else, body parsing included,
    and then that a body it takes is sent as JSON."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        inner = super().get_route_handler()
        takes_body = self.body_field is not None
        known_query = frozenset(p.alias for p in self.dependant.query_params)

        async def handler(request: Request) -> Response:
            check_request(request, request.app.state.token)
            _check_query(request, known_query)
            if takes_body:
                _check_json_body(request)
            return await inner(request)

        return handler


def _check_query(request: Request, known: frozenset[str]) -> None:
    """Refuse query parameters the endpoint does not take, as the config refuses unknown
    keys: a misspelt ``?sinse=5`` would otherwise be ignored without a word."""
    unknown = sorted({k for k in request.query_params if k not in known})
    if unknown:
        takes = ", ".join(sorted(known)) or "none"
        raise ApiError(
            "VALIDATION_ERROR",
            f"unknown query parameter(s) {', '.join(repr(k) for k in unknown)}; "
            f"this endpoint takes: {takes}",
            problems=[{"location": f"query.{k}", "reason": "unknown parameter"} for k in unknown],
        )


def _check_json_body(request: Request) -> None:
    """Refuse a body that is not sent as JSON: 415, not a 422 about its fields."""
    headers = request.headers
    has_body = headers.get("content-length", "0") != "0" or "transfer-encoding" in headers
    if not has_body:
        return
    media = headers.get("content-type", "").split(";")[0].strip().lower()
    if media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    ):
        return
    raise ApiError(
        "UNSUPPORTED_MEDIA_TYPE",
        f"the request body is sent as {media or 'no content type'}; send it as JSON, "
        "with Content-Type: application/json",
        content_type=media or None,
    )


def _errors(*codes: str) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for these error codes, grouped by status."""
    by_status: dict[int, list[str]] = {}
    for code in codes:
        by_status.setdefault(ERROR_CODES[code][0], []).append(code)
    return {
        status: {"model": s.ErrorBody, "description": "error: " + ", ".join(names)}
        for status, names in sorted(by_status.items())
    }


_AUTH = ("UNAUTHORIZED",)
_BODY = ("UNAUTHORIZED", "VALIDATION_ERROR", "PAYLOAD_TOO_LARGE", "UNSUPPORTED_MEDIA_TYPE")
_MOTION = ("BUSY", "HALTED", "RECOVERY_NEEDED", "DRIVER_UNAVAILABLE", "CONFIG_ERROR")
# api.auth.AuthGate's answer to a client locked out after failed authentications.
_RATE_LIMITED: dict[int | str, dict[str, Any]] = {
    429: {
        "model": s.ErrorBody,
        "description": "error: RATE_LIMITED (too many failed authentications from this "
        "client; `Retry-After` says when to try again)",
        "headers": {"Retry-After": {"description": "seconds", "schema": {"type": "integer"}}},
    }
}
_ACCEPTED: dict[int | str, dict[str, Any]] = {
    202: {
        "description": "the job was started; poll `href`",
        "headers": {"Location": {"description": "the job's href", "schema": {"type": "string"}}},
    }
}


def _runtime(request: Request) -> CellRuntime:
    rt: CellRuntime = request.app.state.runtime
    return rt


def _job_out(rec: JobRecord) -> s.Job:
    return s.Job.model_validate(
        {
            "id": rec.id,
            "kind": rec.kind,
            "state": rec.state,
            "created_at": rec.created_at,
            "updated_at": rec.updated_at,
            "request": jsonable(rec.request),
            "result": jsonable(rec.result),
            "error": jsonable(rec.error),
            "href": f"/jobs/{rec.id}",
        }
    )


async def _accepted(rt: CellRuntime, rec: JobRecord, response: Response) -> s.JobAccepted:
    """The 202 for a job just started, once its record is committed (503
    ``STORE_UNAVAILABLE`` when it cannot be: the job then never moves)."""
    await rt.job_recorded(rec)
    href = f"/jobs/{rec.id}"
    response.headers["Location"] = href
    return s.JobAccepted(job_id=rec.id, href=href)


def _target_out(rec: TargetRecord) -> s.Target:
    return s.Target.model_validate(
        jsonable(
            {
                "name": rec.name,
                "created_at": rec.created_at,
                "calibration": rec.calibration,
                "cameras": rec.cameras,
                "affine": rec.affine,
                "points": rec.points,
                "joints_deg": [math.degrees(x) for x in rec.joints],
                "object": rec.object,
            }
        )
    )


def _cell_state(rt: CellRuntime) -> s.CellState:
    return s.CellState(
        state=rt.state.value, halted=rt.halt_latch.is_set, halt_reason=rt.halt_latch.reason
    )


# The last four of each camera's six modes are rotation and log-scales: beyond this they
# mean a marker turned inside out or scaled a hundredfold, never a reachable goal.
_MODE_LIMIT = 3.0


def _check_goal(rt: CellRuntime, vec: list[float] | None, field: str) -> None:
    """Refuse an affine goal that the active calibration cannot take: 6 numbers per camera,
    rotation and log-scales within ±_MODE_LIMIT. Checked here, as VALIDATION_ERROR, so that
    every ConfigError from the runtime means the server's config (CONFIG_ERROR)."""
    rec = rt.store.active_calibration()
    if vec is None or rec is None:
        return  # the runtime reports the missing calibration first
    k = len(rec.cameras)
    if len(vec) != 6 * k:
        _invalid(
            field,
            f"needs {6 * k} numbers (6 per camera, {k} cameras in the active calibration), "
            f"got {len(vec)}",
        )
    for i, v in enumerate(vec):
        if i % 6 >= 2 and abs(v) > _MODE_LIMIT:
            _invalid(
                f"{field}[{i}]",
                f"is {v:g}: rotation, dilation and shears must lie within ±{_MODE_LIMIT:g}",
            )


def _invalid(location: str, reason: str) -> None:
    raise ApiError(
        "VALIDATION_ERROR",
        f"{location}: {reason}",
        problems=[{"location": location, "reason": reason, "type": "value_error"}],
    )


def build_router(*, with_sim: bool) -> APIRouter:
    """Every route; ``/sim/truth`` only when the whole cell is simulated."""
    router = APIRouter()
    p = APIRouter(
        route_class=ProtectedRoute,
        dependencies=[Security(bearer_scheme)],
        responses={**_errors(*_AUTH), **_RATE_LIMITED},
    )

    @router.get(
        "/health",
        tags=["cell"],
        summary="Liveness (always ok while the service answers) and readiness (no auth)",
    )
    async def health(request: Request) -> s.Health:
        state = _runtime(request).state
        return s.Health(ready=health_ready(state), state=state.value)

    @p.get("/status", tags=["cell"], summary="State, joints, cameras, loop, job, faults")
    async def status(request: Request) -> s.Status:
        st = await _runtime(request).status()
        out = s.Status.model_validate(st, from_attributes=True)
        # A secret could reach a fault or link message (a driver's error quoting its
        # request, a reason an operator typed): mask every one the config holds.
        raw = out.model_dump(mode="json")
        masked = mask_strings(raw, request.app.state.secrets)
        return out if masked == raw else s.Status.model_validate(masked)

    @p.post(
        "/calibrate",
        tags=["calibration"],
        status_code=202,
        summary="Start the test movements that estimate the Jacobian",
        responses={**_ACCEPTED, **_errors(*_MOTION)},
    )
    async def calibrate(request: Request, response: Response) -> s.JobAccepted:
        rt = _runtime(request)
        return await _accepted(rt, rt.start_calibration(), response)

    @p.get(
        "/calibration",
        tags=["calibration"],
        summary="The Jacobian, singular values, condition number, weak modes",
        responses=_errors("NOT_CALIBRATED"),
    )
    async def calibration(request: Request) -> s.Calibration:
        info = _runtime(request).calibration_info()
        return s.Calibration.model_validate(info, from_attributes=True)

    @p.post(
        "/jog",
        tags=["teaching"],
        summary="Joint move for teaching: absolute joints_deg or delta_deg",
        responses=_errors(*_BODY, *_MOTION, "LIMIT_VIOLATION"),
    )
    async def jog(
        request: Request,
        body: Annotated[
            s.JogRequest,
            Body(
                openapi_examples={
                    "delta": {
                        "summary": "by increments",
                        "value": {"delta_deg": [5.0, 0.0, 0.0, 0.0, 0.0, 10.0]},
                    },
                    "absolute": {
                        "summary": "to absolute joints",
                        "value": {"joints_deg": [0.0, 10.0, -5.0, 0.0, 85.0, 0.0]},
                    },
                }
            ),
        ],
    ) -> s.Joints:
        rt = _runtime(request)
        if isinstance(body, s.JogAbsolute):
            out = await rt.jog(joints_deg=list(body.joints_deg))
        else:
            out = await rt.jog(delta_deg=list(body.delta_deg))
        return s.Joints.model_validate(out, from_attributes=True)

    @p.post(
        "/teach",
        tags=["teaching"],
        summary="Store the current marker image, per camera, as a named target",
        responses=_errors(
            *_BODY,
            "BUSY",
            "RECOVERY_NEEDED",
            "NOT_CALIBRATED",
            "MARKER_NOT_VISIBLE",
            "OBJECT_NOT_FOUND",
        ),
    )
    async def teach(request: Request, body: s.TeachRequest) -> s.Target:
        return _target_out(await _runtime(request).teach(body.name, body.object))

    @p.get("/targets", tags=["teaching"], summary="Taught targets")
    async def targets(request: Request) -> s.TargetList:
        recs = await asyncio.to_thread(_runtime(request).store.list_targets)
        return s.TargetList(targets=[_target_out(r) for r in recs])

    @p.get("/targets/{name}", tags=["teaching"], responses=_errors("TARGET_UNKNOWN"))
    async def target(request: Request, name: Annotated[str, Path()]) -> s.Target:
        rec = await asyncio.to_thread(_runtime(request).store.get_target, name)
        if rec is None:
            raise TargetUnknown(f"there is no taught target named {name!r}", name=name)
        return _target_out(rec)

    @p.delete("/targets/{name}", tags=["teaching"], responses=_errors("TARGET_UNKNOWN"))
    async def delete_target(request: Request, name: Annotated[str, Path()]) -> s.Deleted:
        store = _runtime(request).store
        if not await store.write(store.delete_target, name):
            raise TargetUnknown(f"there is no taught target named {name!r}", name=name)
        return s.Deleted(deleted=name)

    @p.post(
        "/grip",
        tags=["teaching"],
        summary="Close or open the gripper",
        responses=_errors(*_BODY, *_MOTION, "GRASP_FAILED"),
    )
    async def grip(request: Request, body: s.GripRequest) -> s.GripResult:
        out = await _runtime(request).grip(body.closed)
        return s.GripResult.model_validate(out, from_attributes=True)

    @p.post(
        "/move",
        tags=["motion"],
        status_code=202,
        summary="Servo to a taught target, an affine pose, or by an affine increment",
        responses={
            **_ACCEPTED,
            **_errors(
                *_BODY,
                *_MOTION,
                "NOT_CALIBRATED",
                "TARGET_UNKNOWN",
                "TARGET_UNREACHABLE",
                "TARGET_NEEDS_OBJECT",
                "UNSTABLE_GAIN",
            ),
        },
    )
    async def move(
        request: Request,
        response: Response,
        body: Annotated[
            s.MoveRequest,
            Body(
                openapi_examples={
                    "target": {
                        "summary": "to a taught target",
                        "value": {"target": "above_dice1", "duration_s": 3.0},
                    },
                    "relative": {
                        "summary": "20 px right in both cameras",
                        "value": {
                            "relative": [20.0, 0, 0, 0, 0, 0, 20.0, 0, 0, 0, 0, 0],
                            "duration_s": 2.0,
                            "profile": "ramp",
                        },
                    },
                }
            ),
        ],
    ) -> s.JobAccepted:
        rt = _runtime(request)
        target = body.target if isinstance(body, s.MoveToTarget) else None
        affine = list(body.affine) if isinstance(body, s.MoveToAffine) else None
        relative = list(body.relative) if isinstance(body, s.MoveRelative) else None
        _check_goal(rt, affine, "body.affine")
        _check_goal(rt, relative, "body.relative")
        for i, v in enumerate(body.via):
            if isinstance(v, s.ViaAffine):
                _check_goal(rt, v.affine, f"body.via.{i}.affine")
        rec = rt.start_move(
            target=target,
            affine=affine,
            relative=relative,
            duration_s=body.duration_s,
            profile=body.profile,
            via=[Via.model_validate(v.model_dump()) for v in body.via],
        )
        return await _accepted(rt, rec, response)

    @p.post(
        "/jobs",
        tags=["jobs"],
        status_code=202,
        summary="Run a named task, or a sequence of steps, as one job",
        responses={
            **_ACCEPTED,
            **_errors(
                *_BODY,
                *_MOTION,
                "TASK_UNKNOWN",
                "TARGET_UNKNOWN",
                "NOT_CALIBRATED",
                "GRIPPER_HOLDING",
            ),
        },
    )
    async def start_job(
        request: Request,
        response: Response,
        body: Annotated[
            s.JobRequest,
            Body(
                openapi_examples={
                    "steps": {
                        "summary": "calibrate, teach a pose, go back to it",
                        "value": s.STEPS_EXAMPLE,
                    },
                    "task": {"summary": "a task from the library", "value": {"task": "dice_tower"}},
                }
            ),
        ],
    ) -> s.JobAccepted:
        rt = _runtime(request)
        if isinstance(body, s.TaskJob):
            rec = start_task(rt, body.task, body.params, request.app.state.tasks)
            return await _accepted(rt, rec, response)
        steps = [st.model_dump(exclude_none=True) for st in body.steps]
        for i, st in enumerate(steps):
            for field in ("affine", "relative"):
                if st.get(field) is not None:
                    _check_goal(rt, st[field], f"body.steps.{i}.{field}")
            for j, v in enumerate(st.get("via", [])):
                _check_goal(rt, v.get("affine"), f"body.steps.{i}.via.{j}.affine")
        return await _accepted(rt, rt.start_steps(steps), response)

    @p.get("/tasks", tags=["jobs"], summary="The tasks POST /jobs runs, with their parameters")
    async def tasks(request: Request) -> s.TaskList:
        specs: dict[str, TaskSpec] = request.app.state.tasks
        return s.TaskList(
            tasks=[
                s.TaskInfo(name=t.name, summary=t.summary, source=t.source, params=t.schema())
                for t in sorted(specs.values(), key=lambda t: t.name)
            ]
        )

    @p.get("/jobs", tags=["jobs"], summary="Jobs, newest first")
    async def jobs(
        request: Request,
        limit: Annotated[int, Query(ge=1, le=1000, description="at most this many")] = 50,
        state: Annotated[s.JobState | None, Query(description="only jobs in this state")] = None,
    ) -> s.JobList:
        store = _runtime(request).store
        recs = await asyncio.to_thread(store.list_jobs, limit if state is None else 1000)
        if state is not None:
            recs = [r for r in recs if r.state == state][:limit]
        return s.JobList(jobs=[_job_out(r) for r in recs])

    @p.get("/jobs/{job_id}", tags=["jobs"], responses=_errors("NOT_FOUND"))
    async def job(request: Request, job_id: Annotated[str, Path()]) -> s.Job:
        rec = await asyncio.to_thread(_runtime(request).store.get_job, job_id)
        if rec is None:
            raise ApiError("NOT_FOUND", f"there is no job {job_id!r}", job_id=job_id)
        return _job_out(rec)

    @p.post(
        "/jobs/{job_id}/cancel",
        tags=["jobs"],
        summary="Stop the job's motion and cancel it (a finished job is returned as is)",
        responses=_errors("NOT_FOUND"),
    )
    async def cancel(request: Request, job_id: Annotated[str, Path()]) -> s.Job:
        rt = _runtime(request)
        if await asyncio.to_thread(rt.store.get_job, job_id) is None:
            raise ApiError("NOT_FOUND", f"there is no job {job_id!r}", job_id=job_id)
        return _job_out(await rt.cancel_job(job_id))

    @p.post(
        "/stop",
        tags=["cell"],
        summary="Halt now; the halt stays latched until /reset",
        responses=_errors(*_BODY),
    )
    async def stop(request: Request, body: s.StopRequest | None = None) -> s.CellState:
        rt = _runtime(request)
        await rt.halt(body.reason if body is not None else "stop requested over the API")
        return _cell_state(rt)

    @p.put(
        "/override",
        tags=["cell"],
        summary="Set the speed override (1..100 %); the running motion ramps to it",
        responses=_errors(*_BODY),
    )
    async def set_override(request: Request, body: s.OverrideRequest) -> s.Override:
        return s.Override(percent=_runtime(request).set_override(body.percent))

    @p.post(
        "/reset",
        tags=["cell"],
        summary="Clear the halt and the faults",
        responses=_errors("BUSY", "INVALID_STATE"),
    )
    async def reset(request: Request) -> s.CellState:
        rt = _runtime(request)
        await rt.reset()
        return _cell_state(rt)

    @p.post(
        "/recover",
        tags=["cell"],
        operation_id="recover",
        summary="End a part recovery: open the gripper (release) or keep the part; then idle",
        responses=_errors(*_BODY, "BUSY", "INVALID_STATE", "DRIVER_UNAVAILABLE"),
    )
    async def recover(request: Request, body: s.RecoverRequest) -> s.Recovered:
        out = await _runtime(request).recover(body.release)
        return s.Recovered.model_validate(out, from_attributes=True)

    @p.get(
        "/events",
        tags=["events"],
        summary="Server-sent events: state changes, job progress, faults",
        response_class=EventStreamResponse,
        status_code=200,
        responses={
            200: {
                "description": "an endless `text/event-stream`; each event has an `id`, an "
                "`event` (state, job, fault or info) and JSON `data`",
                "content": {"text/event-stream": {"schema": _SSE_EVENT_SCHEMA}},
            }
        },
    )
    async def events(
        request: Request,
        since: Annotated[
            int | None,
            Query(ge=0, description="replay the recent events after this id first"),
        ] = None,
        timeout_s: Annotated[
            float | None,
            Query(gt=0, le=86400, description="close the stream after this many seconds"),
        ] = None,
    ) -> EventStreamResponse:
        last = request.headers.get("last-event-id")
        if since is None and last is not None and last.isdigit():
            since = int(last)
        return EventStreamResponse(event_stream(_runtime(request).events, since, timeout_s))

    if with_sim:

        @p.get(
            "/sim/truth",
            tags=["sim"],
            summary="Ground truth of the simulated cell: tool, marker and dice poses",
            responses=_errors("DRIVER_UNAVAILABLE", "NOT_FOUND"),
        )
        async def truth(
            request: Request,
            event: Annotated[
                int | None,
                Query(
                    ge=1,
                    description="the truth as it stood when this job event (its SSE id) was "
                    "published: for a step event, the previous step's end",
                ),
            ] = None,
        ) -> s.SimTruth:
            truth = request.app.state.truth
            if truth is None:
                raise DriverUnavailable("ground truth exists only on the simulated cell")
            if event is None:
                raw = jsonable(truth())
            else:
                snap = request.app.state.truth_log.at(event)
                if snap is None:
                    oldest = request.app.state.truth_log.oldest()
                    raise ApiError(
                        "NOT_FOUND",
                        f"no truth snapshot for event {event}: snapshots are taken at job "
                        "events only, and the oldest are forgotten",
                        event=event,
                        oldest=oldest,
                    )
                raw = snap
            raw["joints_deg"] = [math.degrees(x) for x in raw.pop("joints")]
            return s.SimTruth.model_validate(raw)

    router.include_router(p)
    return router
