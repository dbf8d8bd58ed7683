"""Every error is the DESIGN.md body with a stable code, and bad input always gets a 4xx."""

from __future__ import annotations

import inspect
import re
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

import cell.core.errors
from api.errors import ERROR_CODES
from tests.api.conftest import AUTH, Server, error_of


@pytest.fixture(scope="module")
def srv(server_factory: Callable[..., Server]) -> Server:
    """An uncalibrated cell, with a small body limit."""
    return server_factory(api={"max_body_bytes": 2048})


def test_every_cell_error_code_has_a_status() -> None:
    codes = {
        cls.code
        for _, cls in inspect.getmembers(cell.core.errors, inspect.isclass)
        if issubclass(cls, cell.core.errors.CellError)
    }
    assert codes <= set(ERROR_CODES)


def test_only_lost_devices_and_bugs_are_5xx() -> None:
    five = {code for code, (status, _) in ERROR_CODES.items() if status >= 500}
    assert five == {"DRIVER_UNAVAILABLE", "INTERNAL"}


def test_unknown_path_is_not_found(srv: Server) -> None:
    resp = srv.get("/no/such/thing")
    assert resp.status_code == 404
    assert error_of(resp)["code"] == "NOT_FOUND"


def test_wrong_method_names_the_allowed_ones(srv: Server) -> None:
    resp = srv.client.put("/status", headers=AUTH)
    assert resp.status_code == 405
    assert error_of(resp)["code"] == "METHOD_NOT_ALLOWED"
    assert resp.headers["allow"] == "GET"


@pytest.mark.parametrize(
    ("body", "where"),
    [
        ({"delta_deg": [1, 2, 3, 4, 5]}, "delta_deg"),
        ({"delta_deg": [1, 2, 3, 4, 5, 6], "joints_deg": [0] * 6}, "delta_deg"),
        ({"delta_deg": ["1", 0, 0, 0, 0, 0]}, "delta_deg"),
        ({"delta_deg": [1, 0, 0, 0, 0, 0], "speed": 3}, "speed"),
        ({"joints_deg": [1e6, 0, 0, 0, 0, 0]}, "joints_deg"),
        ({}, "joints_deg"),
        ([1, 2, 3], "body"),
    ],
    ids=["short", "both", "string-number", "unknown-key", "huge", "empty", "list"],
)
def test_jog_validation_errors(srv: Server, body: object, where: str) -> None:
    resp = srv.post("/jog", json=body)
    assert resp.status_code == 422, resp.text
    err = error_of(resp)
    assert err["code"] == "VALIDATION_ERROR"
    assert any(where in p["location"] for p in err["details"]["problems"]), err


@pytest.mark.parametrize(
    "raw",
    [b"{bad json", b'{"delta_deg": [NaN, 0, 0, 0, 0, 0]}', b"\xff\xfe\x00", b""],
    ids=["syntax", "nan", "not-utf8", "empty"],
)
def test_undecodable_bodies_are_validation_errors(srv: Server, raw: bytes) -> None:
    resp = srv.client.post(
        "/jog", content=raw, headers={**AUTH, "Content-Type": "application/json"}
    )
    assert resp.status_code == 422, resp.text
    assert error_of(resp)["code"] == "VALIDATION_ERROR"


def test_a_body_over_the_limit_is_refused(srv: Server) -> None:
    big = {"name": "x" * 4000}
    resp = srv.post("/teach", json=big)
    assert resp.status_code == 413
    err = error_of(resp)
    assert err["code"] == "PAYLOAD_TOO_LARGE" and err["details"]["max_body_bytes"] == 2048


def test_a_chunked_body_over_the_limit_is_refused(srv: Server) -> None:
    def chunks() -> Iterator[bytes]:
        yield b'{"name": "'
        for _ in range(10):
            yield b"y" * 500
        yield b'"}'

    resp = srv.client.post(
        "/teach", content=chunks(), headers={**AUTH, "Content-Type": "application/json"}
    )
    assert resp.status_code == 413
    assert error_of(resp)["code"] == "PAYLOAD_TOO_LARGE"


def test_unknown_task_is_task_unknown(srv: Server) -> None:
    resp = srv.post("/jobs", json={"task": "dice_tower"})
    assert resp.status_code == 404
    err = error_of(resp)
    assert err["code"] == "TASK_UNKNOWN" and err["details"]["task"] == "dice_tower"


def test_unknown_step_is_refused_by_name(srv: Server) -> None:
    resp = srv.post("/jobs", json={"steps": [{"step": "dance"}]})
    assert resp.status_code == 422
    assert "calibrate, jog, teach, move, wait or grip" in resp.text


def test_a_step_with_a_wrong_field_names_it(srv: Server) -> None:
    resp = srv.post("/jobs", json={"steps": [{"step": "wait", "seconds": -1}]})
    assert resp.status_code == 422
    problems = error_of(resp)["details"]["problems"]
    assert any(p["location"].endswith("seconds") for p in problems), problems


def test_unknown_target_and_job(srv: Server) -> None:
    for resp in (srv.get("/targets/nowhere"), srv.delete("/targets/nowhere")):
        assert resp.status_code == 404
        assert error_of(resp)["code"] == "TARGET_UNKNOWN"
    for resp in (srv.get("/jobs/nosuchjob"), srv.post("/jobs/nosuchjob/cancel")):
        assert resp.status_code == 404
        assert error_of(resp)["code"] == "NOT_FOUND"


def test_target_names_are_checked(srv: Server) -> None:
    for name in ("", "has space", "../etc", "x" * 65):
        resp = srv.post("/teach", json={"name": name})
        assert resp.status_code == 422, name


def test_before_calibration_moves_and_teaching_are_refused(srv: Server) -> None:
    assert error_of(srv.get("/calibration"))["code"] == "NOT_CALIBRATED"
    for path, body in (
        ("/move", {"target": "a"}),
        ("/move", {"relative": [1.0] * 12}),
        ("/teach", {"name": "a"}),
        ("/jobs", {"steps": [{"step": "teach", "name": "a"}]}),
    ):
        resp = srv.post(path, json=body)
        assert resp.status_code == 409, (path, resp.text)
        assert error_of(resp)["code"] == "NOT_CALIBRATED"


def test_a_jog_beyond_the_limits_is_refused_before_any_motion(srv: Server) -> None:
    before = srv.get("/status").json()["joints_deg"]
    resp = srv.post("/jog", json={"joints_deg": [0, 0, 170, 0, 0, 0]})
    assert resp.status_code == 422
    assert error_of(resp)["code"] == "LIMIT_VIOLATION"
    assert srv.get("/status").json()["joints_deg"] == before


def test_halt_latches_until_reset(srv: Server) -> None:
    stopped = srv.post("/stop", json={"reason": "test: light curtain"})
    assert stopped.status_code == 200
    assert stopped.json() == {
        "state": "halted",
        "halted": True,
        "halt_reason": "test: light curtain",
    }
    for path, body in (
        ("/jog", {"delta_deg": [1, 0, 0, 0, 0, 0]}),
        ("/calibrate", None),
        ("/grip", {"closed": True}),
        ("/jobs", {"steps": [{"step": "wait", "seconds": 0.1}]}),
    ):
        resp = srv.post(path, json=body)
        assert resp.status_code == 409, (path, resp.text)
        assert error_of(resp)["code"] == "HALTED"
    assert srv.get("/status").json()["halted"] is True
    reset = srv.post("/reset")
    assert reset.json() == {"state": "idle", "halted": False, "halt_reason": None}


def test_stop_halts_a_running_job_at_once(srv: Server) -> None:
    # Ten minutes of cell time: the API must answer while the job runs, and /stop end it.
    job_id = srv.post("/jobs", json={"steps": [{"step": "wait", "seconds": 600}]}).json()["job_id"]
    end = time.monotonic() + 30
    while srv.get(f"/jobs/{job_id}").json()["state"] != "running":
        assert time.monotonic() < end
    assert srv.get("/status").json()["job"]["id"] == job_id
    assert srv.post("/stop", json={"reason": "emergency stop"}).json()["halted"] is True
    job = srv.wait_job(job_id, timeout_s=30)
    assert job["state"] == "cancelled"
    assert job["error"]["message"] == "emergency stop"
    assert srv.get("/status").json()["state"] == "halted"
    assert srv.post("/reset").json()["state"] == "idle"


def test_query_parameters_are_checked(srv: Server) -> None:
    for path in ("/jobs?limit=0", "/jobs?limit=abc", "/jobs?state=lost", "/events?timeout_s=0"):
        resp = srv.get(path)
        assert resp.status_code == 422, path
        assert error_of(resp)["code"] == "VALIDATION_ERROR"


def test_the_readme_lists_every_code_with_its_status() -> None:
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text(encoding="utf-8")
    rows = dict(re.findall(r"^\| `([A-Z_]+)` \| (\d{3}) \|", readme, flags=re.M))
    assert {code: int(status) for code, status in rows.items()} == {
        code: status for code, (status, _) in ERROR_CODES.items()
    }
