"""schemathesis against the app's own OpenAPI document, over HTTP to the real server.

Two cells:

- **halted and uncalibrated**: every operation gets positive cases (valid by the schema)
  and negative ones (invalid), and every built-in check runs on every answer: no 5xx,
  status codes, content types, headers and bodies as documented, invalid data refused,
  valid data not refused with a 4xx other than a state conflict, auth not ignored,
  unsupported methods answered with 405. Motion endpoints answer 409 at once, so the run
  never moves the robot; a case that resets the cell is followed by a new stop.
- **calibrated and idle**, so that the motion routes' own checks are reached, not only the
  ``HALTED`` guard: every operation gets negative cases, and the motion routes (``/jog``,
  ``/move``, ``/jobs``) positive ones made invalid by one value the schema allows but the
  cell cannot take (joints beyond the limits, an affine goal of the wrong length or beyond
  its bounds, an unknown target or task). Each must be refused with a 4xx that is not a
  state conflict, and after each the cell is still idle, with no job and its joints where
  they were.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import positive_data_acceptance

from cell.core.jacobian import JacobianEstimate
from cell.runtime.store import Store
from tests.api.conftest import AUTH, Server

EXAMPLES_PER_MODE = 10
MIN_CASES = 300
CALIBRATED_EXAMPLES = 12
# schemathesis probes every operation with a wrong token and expects 401 or 403, not the
# lockout's 429 (which the right token never gets): no lockout here
NO_LOCKOUT = {"auth_max_failures": 100_000}


@pytest.fixture(scope="module")
def srv(server_factory: Callable[..., Server]) -> Server:
    return server_factory(api=NO_LOCKOUT)


@pytest.fixture(scope="module")
def calibrated(
    server_factory: Callable[..., Server], tmp_path_factory: pytest.TempPathFactory
) -> Server:
    """A cell with an active calibration, stored before it starts as a calibrate job
    stores one (a real calibration takes a minute of rendering on the shared machine; the
    routes' checks need only its cameras, and nothing here may move with it)."""
    rng = np.random.default_rng(17)
    estimate = JacobianEstimate(jacobian=rng.normal(0, 50, (12, 6)), sigma=np.full(12, 0.1))
    quad = [[300.0, 220.0], [340.0, 220.0], [340.0, 260.0], [300.0, 260.0]]
    tmp = tmp_path_factory.mktemp("calibrated")
    store = Store(tmp / "cell.db")
    store.save_calibration(
        ["left", "right"],
        [0.0] * 6,
        {"estimate": estimate.to_dict(), "reference_points": [quad, quad]},
    )
    store.close()
    server = server_factory(tmp, api=NO_LOCKOUT)
    assert server.get("/calibration").status_code == 200
    return server


def _short_stream(query: dict[str, Any] | None) -> dict[str, Any]:
    """The stream is endless by design: end each case's stream quickly. A valid timeout is
    shortened, a missing one added; an invalid one is left for the server to refuse."""
    q = dict(query or {})
    value = q.get("timeout_s")
    if value is None:
        q["timeout_s"] = 0.05
    else:
        try:
            valid = 0.0 < float(value) <= 86400.0
        except (TypeError, ValueError):
            valid = False
        if valid:
            q["timeout_s"] = min(float(value), 0.05)
    return q


Hook = Callable[[Any, GenerationMode, int], Callable[[Any], None] | None]


def SKIP(_resp: Any) -> None:  # noqa: N802 - a sentinel: the hook skips the case
    """Returned by a hook for a case not to send."""


def _fuzz(
    srv: Server,
    modes: Callable[[Any], Iterable[GenerationMode]],
    examples: int,
    before: Hook,
) -> tuple[collections.Counter[str], dict[tuple[str, str], str], list[str]]:
    """Run every operation of the server's schema in ``modes(op)``; ``before(op, mode,
    which)`` may change the case (and returns a check to run on the response), or return
    None to call it with every built-in check. Returns the cases per operation, the
    failures and every operation's label."""
    schema = schemathesis.openapi.from_url(srv.url + "/openapi.json")
    session = requests.Session()
    counts: collections.Counter[str] = collections.Counter()
    failures: dict[tuple[str, str], str] = {}
    labels = []

    def fuzz(op: Any, mode: GenerationMode) -> None:
        @given(case=op.as_strategy(generation_mode=mode), which=st.integers(0, 5))
        @settings(
            max_examples=examples,
            deadline=None,
            database=None,
            derandomize=True,
            phases=[Phase.explicit, Phase.generate],
            suppress_health_check=list(HealthCheck),
        )
        def run(case: Any, which: int) -> None:
            if op.path == "/events":
                case.query = _short_stream(case.query)
            try:
                after = before(case, mode, which)
                if after is SKIP:
                    return
                counts[op.label] += 1
                excluded = [] if after is None else [positive_data_acceptance]
                resp = case.call_and_validate(
                    session=session, headers=AUTH, excluded_checks=excluded
                )
                if after is not None:
                    after(resp)
            except BaseException as exc:  # collect them all, report at the end
                failures.setdefault((op.label, mode.value), str(exc)[:3000])
            finally:
                if op.path == "/reset":
                    session.post(srv.url + "/stop", headers=AUTH, timeout=30)

        try:
            run()
        except Unsatisfiable:
            # No invalid request exists for an operation without inputs (GET /health).
            assert mode is GenerationMode.NEGATIVE, op.label

    for result in schema.get_all_operations():
        op = result.ok()
        labels.append(op.label)
        for mode in modes(op):
            fuzz(op, mode)
    return counts, failures, labels


def _report(failures: dict[tuple[str, str], str]) -> str:
    return "\n\n".join(f"=== {label} ({mode})\n{text}" for (label, mode), text in failures.items())


def test_schemathesis_finds_no_failure(srv: Server) -> None:
    assert srv.post("/stop", json={"reason": "fuzzing"}).status_code == 200
    counts, failures, labels = _fuzz(
        srv,
        lambda _op: (GenerationMode.POSITIVE, GenerationMode.NEGATIVE),
        EXAMPLES_PER_MODE,
        lambda _case, _mode, _which: None,
    )
    assert not failures, _report(failures)
    total = sum(counts.values())
    print(f"schemathesis: {total} cases over {len(labels)} operations, 0 failures")
    assert set(counts) == set(labels), "every operation was exercised"
    assert total >= MIN_CASES, counts
    # The fuzzing never moved the robot: no job was ever started.
    assert srv.get("/jobs").json() == {"jobs": []}


# --- the calibrated, idle cell ------------------------------------------------------------

# The motion routes, whose positive cases are made invalid; every other state-changing
# route (/calibrate, /teach, /grip, /stop, /reset) only gets negative cases here.
MOTION = {"/jog", "/move", "/jobs"}
_UNKNOWN = "zz-never-taught"


def _bad_goal(vec: list[float], which: int, cameras: int) -> list[float]:
    """An affine vector the schema takes but the calibration cannot: the wrong length, or
    a rotation or log-scale beyond the routes' bound of ±3."""
    n = 6 * cameras
    if which % 2 == 0 or len(vec) != n:
        return [0.0] * (6 if n != 6 else 12)
    out = list(vec)
    out[2 + which % 4] = 4.0
    return out


def _invalidate(body: Any, path: str, which: int, known_tasks: set[str]) -> Any:
    """``body`` with one thing the cell refuses (see the module's docstring)."""
    if not isinstance(body, dict):
        return body
    b = dict(body)
    if path == "/jog":
        key = "joints_deg" if "joints_deg" in b else "delta_deg"
        vals = list(b.get(key) or [0.0] * 6)
        vals[which % 6] = 700.0 if key == "joints_deg" else 360.0  # every limit is ±200°
        b[key] = vals
    elif path == "/move":
        for key in ("affine", "relative"):
            if key in b:
                b[key] = _bad_goal(list(b[key]), which, 2)
        if "target" in b:
            b["target"] = _UNKNOWN
    elif path == "/jobs" and "task" in b:
        if b["task"] in known_tasks:
            b["task"] = "zz_no_such_task"
    elif path == "/jobs" and isinstance(b.get("steps"), list):
        bad: dict[str, Any] = (
            {"step": "move", "target": _UNKNOWN}
            if which % 2 == 0
            else {"step": "move", "relative": _bad_goal([], which, 2)}
        )
        b["steps"] = [bad, *b["steps"][:31]]
    return b


def _invalid_beyond_the_token(case: Any) -> bool:
    """Whether a negative case is invalid in more than its headers (where the fuzz sends
    the right token over whatever it generated)."""
    components = case.meta.components if case.meta is not None else {}
    return any(
        info.mode is GenerationMode.NEGATIVE
        for where, info in components.items()
        if where.value != "header"
    )


def test_schemathesis_on_a_calibrated_idle_cell_moves_nothing(calibrated: Server) -> None:
    srv = calibrated
    start = srv.get("/status").json()
    assert start["state"] == "idle" and start["calibration_id"] and not start["halted"]
    jobs_before = srv.get("/jobs").json()["jobs"]
    known_tasks = {t["name"] for t in srv.get("/tasks").json()["tasks"]}
    codes: collections.Counter[str] = collections.Counter()

    def still(resp: Any) -> None:
        assert 400 <= resp.status_code < 500, (resp.status_code, resp.text)
        err = resp.json()["error"]
        code = err["code"]
        codes[code] += 1
        if "6 per camera" in err["message"] or "must lie within" in err["message"]:
            codes["affine goal"] += 1  # the routes' own check of a goal, after the schema's
        assert code not in ("HALTED", "BUSY", "INVALID_STATE"), resp.text
        now = srv.get("/status").json()
        assert now["state"] == "idle" and not now["halted"] and now["job"] is None, now
        assert now["joints_deg"] == start["joints_deg"], "the robot moved"

    def before(case: Any, mode: GenerationMode, which: int) -> Callable[[Any], None] | None:
        motion = case.operation.path in MOTION and case.method.upper() == "POST"
        if mode is GenerationMode.NEGATIVE and not _invalid_beyond_the_token(case):
            # The token is sent right, whatever the case held: what is left is valid.
            if not motion:
                return SKIP
            mode = GenerationMode.POSITIVE
        if mode is GenerationMode.POSITIVE:
            case.body = _invalidate(case.body, case.operation.path, which, known_tasks)
        return still if case.method.upper() != "GET" or mode is GenerationMode.POSITIVE else None

    def modes(op: Any) -> Iterable[GenerationMode]:
        if op.path in MOTION and op.method.upper() == "POST":
            return (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)
        if all(p.name == "Authorization" for p in op.iter_parameters()) and not list(op.body):
            # Nothing to make invalid but the token (which the fuzz sends right): a
            # "negative" POST /calibrate or /reset would be a valid one.
            return ()
        return (GenerationMode.NEGATIVE,)

    counts, failures, _ = _fuzz(srv, modes, CALIBRATED_EXAMPLES, before)
    assert not failures, _report(failures)
    total = sum(counts.values())
    print(f"schemathesis, calibrated cell: {total} cases, refused with {dict(codes)}")
    # The motion routes' own checks were reached, each of them.
    reached = {"LIMIT_VIOLATION", "TARGET_UNKNOWN", "TASK_UNKNOWN", "VALIDATION_ERROR"}
    assert reached | {"affine goal"} <= set(codes), codes
    end = srv.get("/status").json()
    assert end["joints_deg"] == start["joints_deg"] and end["state"] == "idle"
    assert srv.get("/jobs").json()["jobs"] == jobs_before, "no job was started"
