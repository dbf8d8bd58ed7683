"""Ground truth reaches the API from whoever built the simulated world, never from the
controller: ``/sim/truth`` reads the provider the app factory was given."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from api.app import RuntimeFactory, create_app
from api.auth import ApiToken
from api.server import ServerThread
from cell.config import CellConfig
from cell.runtime.coordinator import BuiltCell, CellRuntime, build_runtime
from tests.api.conftest import AUTH, TOKEN, cell_config, error_of, small_cell_config
from tests.api.test_events import parse_sse


def _get_truth(config: CellConfig, factory: RuntimeFactory | None = None) -> httpx.Response:
    app = create_app(config, factory, token=ApiToken(TOKEN, "config"))
    with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=60.0) as client:
        return client.get("/sim/truth", headers=AUTH)


def test_the_runtime_holds_no_simulator_and_no_truth() -> None:
    assert not hasattr(CellRuntime, "truth")
    assert "sim" not in CellRuntime.__init__.__code__.co_varnames


def test_sim_truth_comes_from_the_built_world(tmp_path: Path) -> None:
    resp = _get_truth(cell_config(tmp_path))
    assert resp.status_code == 200
    body = resp.json()
    assert np.asarray(body["tool_pose"]).shape == (4, 4)
    assert len(body["joints_deg"]) == 6
    # the operator's stand-in: joints (deg) for every die and for the pad
    assert len(body["dice"]) >= 3 and set(body["places"]) == {"pad"}
    for item in [*body["dice"].values(), *body["places"].values()]:
        assert len(item["grasp_joints_deg"]) == 6
        assert all(abs(a) <= 200.0 for a in item["grasp_joints_deg"])
    assert body["places"]["pad"]["thickness_m"] == 0.005


def test_without_a_truth_provider_sim_truth_is_unavailable(tmp_path: Path) -> None:
    def no_truth(config: CellConfig) -> BuiltCell:
        # the world is still closed with the runtime; only its truth is not handed over
        return BuiltCell(build_runtime(config).runtime, None)

    resp = _get_truth(cell_config(tmp_path), no_truth)
    assert resp.status_code == 503
    assert error_of(resp)["code"] == "DRIVER_UNAVAILABLE"


def test_sim_truth_at_a_job_event_is_the_previous_steps_end(tmp_path: Path) -> None:
    # jog to A, wait 0.5 s, jog to B: the event that announces the wait was published when
    # the arm had just reached A, and the job's last event when it had reached B
    home = [0.0, 12.0, 30.0, 0.0, 48.0, 0.0]
    a = [h + d for h, d in zip(home, [5.0, -4.0, 4.0, 3.0, -4.0, 5.0], strict=True)]
    b = [h + d for h, d in zip(home, [-3.0, 2.0, -2.0, -2.0, 2.0, -4.0], strict=True)]
    steps = [
        {"step": "jog", "joints_deg": a},
        {"step": "wait", "seconds": 0.5},
        {"step": "jog", "joints_deg": b},
    ]
    config = small_cell_config(tmp_path)
    app = create_app(config, token=ApiToken(TOKEN, "config"))
    with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=120.0) as client:
        job = client.post("/jobs", json={"steps": steps}, headers=AUTH).json()
        # until it has ended: a job is "queued" until its first step starts
        while client.get(f"/jobs/{job['job_id']}", headers=AUTH).json()["state"] in (
            "queued",
            "running",
        ):
            time.sleep(0.05)
        now = client.get("/sim/truth", headers=AUTH).json()
        text = client.get("/events", params={"since": 0, "timeout_s": 0.3}, headers=AUTH).text
        mine = [
            e
            for e in parse_sse(text)
            if e["event"] == "job" and e["data"]["job_id"] == job["job_id"]
        ]
        by_step = {e["data"].get("step"): e["id"] for e in mine if "step" in e["data"]}
        end = next(e["id"] for e in mine if e["data"]["state"] == "succeeded")

        def at(event: int) -> dict[str, Any]:
            resp = client.get("/sim/truth", params={"event": event}, headers=AUTH)
            assert resp.status_code == 200, resp.text
            body: dict[str, Any] = resp.json()
            return body

        at_a, at_wait_end, at_b = at(by_step[2]), at(by_step[3]), at(end)
        assert np.allclose(at_a["joints_deg"], a, atol=0.05)
        assert np.allclose(at_wait_end["joints_deg"], a, atol=0.05)
        assert np.allclose(at_b["joints_deg"], b, atol=0.05)
        # taken on the event, not read later: exactly the wait apart on the sim's clock
        assert at_wait_end["time"] - at_a["time"] == pytest.approx(0.5, abs=0.02)
        assert now["time"] >= at_b["time"]
        unknown = client.get("/sim/truth", params={"event": 10**6}, headers=AUTH)
        assert unknown.status_code == 404
        assert error_of(unknown)["code"] == "NOT_FOUND"
