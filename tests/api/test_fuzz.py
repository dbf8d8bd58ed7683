"""schemathesis against the app's own OpenAPI document, over HTTP to the real server.

Every operation gets positive cases (valid by the schema) and negative ones (invalid), and
every built-in check runs on every answer: no 5xx, status codes, content types, headers and
bodies as documented, invalid data refused, valid data not refused with a 4xx other than a
state conflict, auth not ignored, unsupported methods answered with 405.

The cell is halted and uncalibrated throughout, so motion endpoints answer 409 at once and
the fuzz run never moves the robot; a case that resets the cell is followed by a new stop.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Any

import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from tests.api.conftest import AUTH, Server

EXAMPLES_PER_MODE = 16
MIN_CASES = 500


@pytest.fixture(scope="module")
def srv(server_factory: Callable[..., Server]) -> Server:
    # schemathesis checks that auth is not ignored: hundreds of anonymous requests
    return server_factory(api={"auth_max_failures": 100_000})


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


def test_schemathesis_finds_no_failure(srv: Server) -> None:
    assert srv.post("/stop", json={"reason": "fuzzing"}).status_code == 200
    schema = schemathesis.openapi.from_url(srv.url + "/openapi.json")
    session = requests.Session()
    counts: collections.Counter[str] = collections.Counter()
    failures: dict[tuple[str, str], str] = {}
    labels = []

    def fuzz(op: Any, mode: GenerationMode) -> None:
        @given(case=op.as_strategy(generation_mode=mode))
        @settings(
            max_examples=EXAMPLES_PER_MODE,
            deadline=None,
            database=None,
            derandomize=True,
            phases=[Phase.explicit, Phase.generate],
            suppress_health_check=list(HealthCheck),
        )
        def run(case: Any) -> None:
            if op.path == "/events":
                case.query = _short_stream(case.query)
            counts[op.label] += 1
            try:
                case.call_and_validate(session=session, headers=AUTH)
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
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            fuzz(op, mode)

    report = "\n\n".join(
        f"=== {label} ({mode})\n{text}" for (label, mode), text in failures.items()
    )
    assert not failures, report
    total = sum(counts.values())
    print(f"schemathesis: {total} cases over {len(labels)} operations, 0 failures")
    assert set(counts) == set(labels), "every operation was exercised"
    assert total >= MIN_CASES, counts
    # The fuzzing never moved the robot: no job was ever started.
    assert srv.get("/jobs").json() == {"jobs": []}
