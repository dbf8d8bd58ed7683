"""Every error is the DESIGN.md body with a stable code, and bad input always gets a 4xx."""

from __future__ import annotations

import asyncio
import importlib
import re
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI
from starlette.exceptions import HTTPException as StarletteHTTPException

import cell.core.errors
from api.errors import (
    ERROR_CODES,
    HTTP_STATUS_CODES,
    ApiError,
    install_error_handlers,
    status_for,
)
from tests.api.conftest import AUTH, Server, error_of
from tests.tasks.towercell import copy_store


@pytest.fixture(scope="module")
def srv(server_factory: Callable[..., Server]) -> Server:
    """An uncalibrated cell, with a small body limit."""
    return server_factory(api={"max_body_bytes": 2048})


def _subclasses(cls: type) -> set[type]:
    out = set(cls.__subclasses__())
    for sub in list(out):
        out |= _subclasses(sub)
    return out


def test_every_cell_error_code_has_a_status() -> None:
    # Every CellError the cell can raise, wherever it is defined: the servo loop's faults
    # (DIVERGED, OVERRUN, MOVE_TIMEOUT, FAULT) included.
    importlib.import_module("cell.runtime.coordinator")
    importlib.import_module("drivers.sim")
    classes = _subclasses(cell.core.errors.CellError) - {ApiError}
    codes = {cls.code for cls in classes}
    assert {"DIVERGED", "OVERRUN", "MOVE_TIMEOUT", "FAULT", "MARKER_NOT_VISIBLE"} <= codes
    assert codes <= set(ERROR_CODES), codes - set(ERROR_CODES)
    assert set(HTTP_STATUS_CODES.values()) <= set(ERROR_CODES)


def test_only_the_servers_side_is_5xx() -> None:
    five = {code for code, (status, _) in ERROR_CODES.items() if status >= 500}
    assert five == {
        "DRIVER_UNAVAILABLE",
        "STORE_UNAVAILABLE",
        "CONFIG_ERROR",
        "UNSTABLE_GAIN",
        "INTERNAL",
    }
    assert status_for("CONFIG_ERROR") == 503


def _bare_app() -> FastAPI:
    """An app with only the error handlers and routes that raise what the framework or the
    runtime would, for the statuses the cell's own routes cannot be made to produce."""
    app = FastAPI()
    install_error_handlers(app)

    @app.get("/teapot")
    async def teapot() -> None:
        raise StarletteHTTPException(status_code=418, detail="short and stout")

    @app.get("/gone")
    async def gone() -> None:
        raise StarletteHTTPException(status_code=410)

    @app.get("/misconfigured")
    async def misconfigured() -> None:
        raise cell.core.errors.ConfigError(
            "control.gains.g needs 6 or 12 values, got 18", key="control.gains.g"
        )

    return app


def test_any_other_4xx_is_bad_request_not_validation_error() -> None:
    async def scenario() -> list[httpx.Response]:
        transport = httpx.ASGITransport(app=_bare_app())
        async with httpx.AsyncClient(transport=transport, base_url="http://cell") as client:
            return [await client.get("/teapot"), await client.get("/gone")]

    teapot, gone = asyncio.run(scenario())
    for resp, status in ((teapot, 418), (gone, 410)):
        assert resp.status_code == 400
        err = error_of(resp)
        assert err["code"] == "BAD_REQUEST" and err["details"] == {"status": status}
    assert error_of(teapot)["message"] == (
        "the request was refused (418 I'm a Teapot): short and stout"
    )


def test_a_config_error_from_the_runtime_is_the_servers_fault() -> None:
    async def scenario() -> httpx.Response:
        transport = httpx.ASGITransport(app=_bare_app())
        async with httpx.AsyncClient(transport=transport, base_url="http://cell") as client:
            return await client.get("/misconfigured")

    resp = asyncio.run(scenario())
    assert resp.status_code == 503
    err = error_of(resp)
    assert err["code"] == "CONFIG_ERROR"
    assert "control.gains.g needs 6 or 12 values" in err["message"]
    assert err["details"] == {"key": "control.gains.g"}


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded", None])
def test_a_body_not_sent_as_json_is_unsupported_media_type(
    srv: Server, content_type: str | None
) -> None:
    headers = {**AUTH} if content_type is None else {**AUTH, "Content-Type": content_type}
    resp = srv.client.post("/jog", content=b'{"delta_deg": [1, 0, 0, 0, 0, 0]}', headers=headers)
    assert resp.status_code == 415, resp.text
    err = error_of(resp)
    assert err["code"] == "UNSUPPORTED_MEDIA_TYPE"
    assert "Content-Type: application/json" in err["message"]


def test_json_with_a_charset_or_a_json_suffix_is_accepted(srv: Server) -> None:
    for content_type in ("application/json; charset=utf-8", "application/merge-patch+json"):
        resp = srv.client.post(
            "/teach", content=b'{"name": ""}', headers={**AUTH, "Content-Type": content_type}
        )
        assert resp.status_code == 422, (content_type, resp.text)  # read as JSON, then checked


def test_health_is_live_but_not_ready_while_halted(srv: Server) -> None:
    assert srv.client.get("/health").json() == {"status": "ok", "ready": True, "state": "idle"}
    assert srv.post("/stop", json={"reason": "health test"}).status_code == 200
    try:
        resp = srv.client.get("/health")  # no token: probes carry none
        assert resp.status_code == 200
        assert resp.json() == {"status": "ok", "ready": False, "state": "halted"}
    finally:
        assert srv.post("/reset").status_code == 200
    assert srv.client.get("/health").json()["ready"] is True


def test_unknown_path_is_not_found(srv: Server) -> None:
    resp = srv.get("/no/such/thing")
    assert resp.status_code == 404
    assert error_of(resp)["code"] == "NOT_FOUND"


def test_an_unknown_query_parameter_is_refused_by_name(srv: Server) -> None:
    resp = srv.get("/jobs?limt=5")
    assert resp.status_code == 422
    err = error_of(resp)
    assert err["code"] == "VALIDATION_ERROR"
    assert "'limt'" in err["message"] and "limit" in err["message"]
    assert srv.get("/jobs?limit=5").status_code == 200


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
    resp = srv.post("/jobs", json={"task": "dance_party"})
    assert resp.status_code == 404
    err = error_of(resp)
    assert err["code"] == "TASK_UNKNOWN" and err["details"]["task"] == "dance_party"


def test_unknown_step_is_refused_by_name(srv: Server) -> None:
    resp = srv.post("/jobs", json={"steps": [{"step": "dance"}]})
    assert resp.status_code == 422
    assert "calibrate, jog, teach, move, wait, grip or release" in resp.text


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


def test_a_misconfigured_server_answers_5xx_and_a_bad_request_still_4xx(
    server_factory: Callable[..., Server],
    calibrated_db: Path,
    tmp_path: Path,
) -> None:
    """control.gains.g with 18 entries passes the file's check (6 per camera) but not this
    two-camera cell: the server's fault, 503. A goal of the wrong length stays the client's.
    The cell is calibrated with the session's store (G plays no part in calibrating)."""
    copy_store(calibrated_db, tmp_path / "cell.db")
    bad = server_factory(tmp_path, control={"gains": {"g": [1.0] * 18}})
    assert bad.get("/calibration").status_code == 200
    resp = bad.post("/move", json={"relative": [1.0, 0, 0, 0, 0, 0] * 2})
    assert resp.status_code == 503, resp.text
    err = error_of(resp)
    assert err["code"] == "CONFIG_ERROR" and "control.gains.g" in err["message"]
    short = bad.post("/move", json={"relative": [1.0, 0, 0, 0, 0, 0]})
    assert short.status_code == 422, short.text
    err = error_of(short)
    assert err["code"] == "VALIDATION_ERROR"
    assert err["details"]["problems"][0]["location"] == "body.relative"
    assert "12 numbers" in err["message"]
    assert bad.get("/jobs", params={"state": "queued"}).json() == {"jobs": []}
