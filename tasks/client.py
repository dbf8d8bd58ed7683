"""A small synchronous HTTP client of a running cell, for scripted jobs.

::

    from tasks.client import Cell

    with Cell("http://127.0.0.1:8000", token) as cell:
        cell.calibrate()                                  # waits for the job
        cell.jog(delta_deg=[5, -3, 4, 10, 8, 8])
        cell.teach("above_part")
        cell.jog(delta_deg=[-5, 3, -4, -10, -8, -8])
        job = cell.move("above_part", via=[{"affine": [0, -20, 0, 0, 0, 0] * 2}])
        print(job["result"]["residual_px"])
        cell.run_job("dice_tower", {"grasp": "grasp", "place": "place", "count": 3})

Every call is one or a few requests of the REST API (DESIGN.md). Calls that start a job
(``calibrate``, ``move``, ``run_job``, ``run_steps``) wait for it by default and return its
record, raising when it fails; ``wait=False`` returns the accepted job at once, for
:meth:`Cell.wait` later. Every refusal, failed job and lost connection raises
:class:`CellApiError`, which carries the API's stable code and message.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import httpx

__all__ = ["JOB_ENDED", "Cell", "CellApiError", "CellEvent"]

JOB_ENDED = ("succeeded", "failed", "cancelled")
_CONNECT_TIMEOUT_S = 5.0


class CellApiError(Exception):
    """The cell refused a request, a job did not succeed, or no cell answered.

    Attributes:
        code: the API's stable code (``TARGET_UNKNOWN``, ``BUSY``, ...); a job's own code
            when a job failed (``CANCELLED`` when it was stopped); ``UNREACHABLE`` when no
            server answered.
        message: the API's sentence for an operator.
        details: the API's details (names, values, limits).
        status: the HTTP status, or None (a job's end, no answer).
        job: the job's record when a job did not succeed, else None.
    """

    def __init__(
        self,
        code: str,
        message: str,
        details: Mapping[str, Any] | None = None,
        *,
        status: int | None = None,
        job: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.details = dict(details or {})
        self.status = status
        self.job = job


@dataclass(frozen=True)
class CellEvent:
    """One server-sent event: its id, its type (state, job, fault, info) and its data."""

    id: int
    type: str
    data: dict[str, Any]


JobRef = str | Mapping[str, Any]


class Cell:
    """A running cell's REST API, with its bearer token.

    Args:
        url: where ``cell serve`` listens, e.g. ``http://127.0.0.1:8000``.
        token: the API's bearer token (``api.token``, or the token file the server wrote).
        timeout_s: the longest one request may wait for its answer (s); a jog answers when
            the arm stands still.
        poll_s: how often :meth:`wait` asks for a job's state (s, wall time).
    """

    def __init__(self, url: str, token: str, *, timeout_s: float = 120.0, poll_s: float = 0.1):
        self.url = url.rstrip("/")
        self.poll_s = poll_s
        self._http = httpx.Client(
            base_url=self.url,
            headers={"Authorization": f"Bearer {token}"},
            timeout=httpx.Timeout(timeout_s, connect=_CONNECT_TIMEOUT_S),
        )

    def __enter__(self) -> Cell:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    # --- plumbing ---------------------------------------------------------------------------

    def request(self, method: str, path: str, body: Any = None, **params: Any) -> Any:
        """One request; returns the decoded JSON answer.

        Raises:
            CellApiError: the API's error body, or ``UNREACHABLE``.
        """
        try:
            resp = self._http.request(
                method, path, json=body, params={k: v for k, v in params.items() if v is not None}
            )
        except httpx.TransportError as exc:
            raise CellApiError(
                "UNREACHABLE", f"no cell answers at {self.url}: {exc}", {"url": self.url}
            ) from exc
        if resp.is_success:
            return resp.json()
        raise _api_error(resp)

    # --- the cell ---------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """State, joints (deg), cameras, loop figures, the job running now, faults."""
        out: dict[str, Any] = self.request("GET", "/status")
        return out

    def stop(self, reason: str | None = None) -> dict[str, Any]:
        """Halt now: the running job ends and the halt stays latched until :meth:`reset`."""
        out: dict[str, Any] = self.request(
            "POST", "/stop", None if reason is None else {"reason": reason}
        )
        return out

    def reset(self) -> dict[str, Any]:
        """Clear the halt and the faults."""
        out: dict[str, Any] = self.request("POST", "/reset")
        return out

    def events(
        self, since: int | None = None, timeout_s: float | None = None
    ) -> Iterator[CellEvent]:
        """The server-sent events, as they come: state changes, job progress, faults.

        Args:
            since: replay the recent events after this id first.
            timeout_s: the server closes the stream after this many seconds (none: never).
        """
        params = {k: v for k, v in (("since", since), ("timeout_s", timeout_s)) if v is not None}
        try:
            with self._http.stream(
                "GET", "/events", params=params, timeout=httpx.Timeout(None, connect=5.0)
            ) as resp:
                if not resp.is_success:
                    resp.read()
                    raise _api_error(resp)
                yield from _parse_sse(resp.iter_lines())
        except httpx.TransportError as exc:
            raise CellApiError(
                "UNREACHABLE", f"the event stream of {self.url} broke: {exc}"
            ) from exc

    # --- teaching ---------------------------------------------------------------------------

    def calibrate(self, *, wait: bool = True) -> dict[str, Any]:
        """Make the test movements from where the robot stands (a job)."""
        return self._job(self.request("POST", "/calibrate"), wait)

    def jog(
        self, joints_deg: Sequence[float] | None = None, delta_deg: Sequence[float] | None = None
    ) -> dict[str, Any]:
        """Point-to-point to absolute joints, or by increments (deg); returns the joints."""
        if (joints_deg is None) == (delta_deg is None):
            raise ValueError("give exactly one of joints_deg or delta_deg")
        body = (
            {"joints_deg": list(joints_deg)}
            if joints_deg is not None
            else {"delta_deg": list(delta_deg or [])}
        )
        out: dict[str, Any] = self.request("POST", "/jog", body)
        return out

    def teach(self, name: str, **extra: Any) -> dict[str, Any]:
        """Teach ``name`` from what the cameras see now (``extra``: more fields of
        ``POST /teach``, such as ``object="dice"``); returns the target."""
        out: dict[str, Any] = self.request("POST", "/teach", {"name": name, **extra})
        return out

    def targets(self) -> list[dict[str, Any]]:
        """The taught targets."""
        out: list[dict[str, Any]] = self.request("GET", "/targets")["targets"]
        return out

    def grip(self, closed: bool = True) -> dict[str, Any]:
        """Close (or open) the gripper; a close on nothing raises ``GRASP_FAILED``."""
        out: dict[str, Any] = self.request("POST", "/grip", {"closed": closed})
        return out

    def release(self) -> dict[str, Any]:
        """Open the gripper."""
        return self.grip(False)

    # --- motion and jobs --------------------------------------------------------------------

    def move(
        self,
        target: str | None = None,
        *,
        affine: Sequence[float] | None = None,
        relative: Sequence[float] | None = None,
        via: Sequence[str | Mapping[str, Any]] = (),
        duration_s: float = 3.0,
        profile: str = "min_jerk",
        wait: bool = True,
    ) -> dict[str, Any]:
        """Servo to a taught target, an affine pose or by an increment, through ``via``
        points (target names, or ``{"target"|"affine": ..., "share": ...}``)."""
        body: dict[str, Any] = {"duration_s": duration_s, "profile": profile}
        for key, value in (("target", target), ("affine", affine), ("relative", relative)):
            if value is not None:
                body[key] = value if isinstance(value, str) else list(value)
        if via:
            body["via"] = [{"target": v} if isinstance(v, str) else dict(v) for v in via]
        return self._job(self.request("POST", "/move", body), wait)

    def tasks(self) -> list[dict[str, Any]]:
        """The tasks :meth:`run_job` runs, with their parameters' JSON schemas."""
        out: list[dict[str, Any]] = self.request("GET", "/tasks")["tasks"]
        return out

    def run_job(
        self, task: str, params: Mapping[str, Any] | None = None, *, wait: bool = True
    ) -> dict[str, Any]:
        """Run the named task (built-in, or a user's sequence) with ``params``."""
        body = {"task": task, "params": dict(params or {})}
        return self._job(self.request("POST", "/jobs", body), wait)

    def run_steps(self, steps: Sequence[Mapping[str, Any]], *, wait: bool = True) -> dict[str, Any]:
        """Run a sequence of steps (``{"step": "move", ...}``) as one job."""
        body = {"steps": [dict(st) for st in steps]}
        return self._job(self.request("POST", "/jobs", body), wait)

    def job(self, job: JobRef) -> dict[str, Any]:
        """The job's record now."""
        out: dict[str, Any] = self.request("GET", f"/jobs/{_job_id(job)}")
        return out

    def cancel(self, job: JobRef) -> dict[str, Any]:
        """Stop the job's motion and cancel it."""
        out: dict[str, Any] = self.request("POST", f"/jobs/{_job_id(job)}/cancel")
        return out

    def wait(self, job: JobRef, *, timeout_s: float = 600.0, check: bool = True) -> dict[str, Any]:
        """Wait until the job has ended (polling every ``poll_s``); returns its record.

        Raises:
            CellApiError: with the job's code and message when it failed or was cancelled
                (``check``), or ``TIMEOUT`` after ``timeout_s`` s of wall time.
        """
        end = time.monotonic() + timeout_s
        while True:
            rec = self.job(job)
            if rec["state"] in JOB_ENDED:
                break
            if time.monotonic() > end:
                raise CellApiError(
                    "TIMEOUT",
                    f"job {rec['id']} is still {rec['state']} after {timeout_s:g} s",
                    job=rec,
                )
            time.sleep(self.poll_s)
        if check and rec["state"] != "succeeded":
            err = rec.get("error") or {}
            raise CellApiError(
                err.get("code", rec["state"].upper()),
                f"job {rec['id']} ({rec['kind']}) {rec['state']}: {err.get('message', '')}",
                err.get("details"),
                job=rec,
            )
        return rec

    def _job(self, accepted: dict[str, Any], wait: bool) -> dict[str, Any]:
        return self.wait(accepted) if wait else accepted


def _job_id(job: JobRef) -> str:
    if isinstance(job, str):
        return job
    return str(job.get("job_id") or job["id"])


def _api_error(resp: httpx.Response) -> CellApiError:
    try:
        err = resp.json()["error"]
        return CellApiError(
            err["code"], err["message"], err.get("details"), status=resp.status_code
        )
    except (ValueError, KeyError, TypeError):
        return CellApiError(
            "NOT_A_CELL",
            f"{resp.request.url} answered {resp.status_code} without the cell's error body",
            status=resp.status_code,
        )


def _parse_sse(lines: Iterator[str]) -> Iterator[CellEvent]:
    """Events from ``text/event-stream`` lines (comments and ``retry`` skipped)."""
    fields: dict[str, str] = {}
    for line in lines:
        if line == "":
            if "data" in fields:
                yield CellEvent(
                    int(fields.get("id", "0")),
                    fields.get("event", "message"),
                    json.loads(fields["data"]),
                )
            fields = {}
        elif not line.startswith(":"):
            key, _, value = line.partition(":")
            fields[key] = value.removeprefix(" ")
