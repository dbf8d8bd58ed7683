"""The operator's flow over HTTP on the simulated cell: calibrate, jog, teach, move, status,
with the arrival checked against the simulator's ground truth; jobs, cancel, restart."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.api.conftest import Server, error_of

# A teach pose a few degrees from home on the base, shoulder and wrist: about 7 cm and 6°.
TEACH_DELTA = [4.0, 2.0, -2.0, 0.0, 3.0, 5.0]


def tool_pose(truth: dict[str, Any]) -> np.ndarray:
    """The tool's 4×4 pose (m) from /sim/truth."""
    return np.asarray(truth["tool_pose"], dtype=float)


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(position error in mm, orientation error in degrees) between two 4×4 poses."""
    dp = float(np.linalg.norm(a[:3, 3] - b[:3, 3])) * 1e3
    r = a[:3, :3].T @ b[:3, :3]
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0))))
    return dp, angle


@pytest.fixture(scope="module")
def cell_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("flow")


@pytest.fixture(scope="module")
def srv(server_factory: Callable[..., Server], cell_dir: Path) -> Server:
    return server_factory(cell_dir)


@pytest.fixture(autouse=True)
def _idle_after(srv: Server) -> Iterator[None]:
    """A test that ends with the cell faulted (a failed move) does not fail the next one."""
    yield
    if srv.thread.app.state.runtime.state.value != "idle":
        srv.post("/reset")


@pytest.fixture(scope="module")
def calibrated(srv: Server) -> dict[str, Any]:
    """Calibrate once for the module; returns the job's record."""
    resp = srv.post("/calibrate")
    assert resp.status_code == 202, resp.text
    body = resp.json()
    assert body["href"] == f"/jobs/{body['job_id']}" == resp.headers["location"]
    # One motion job at a time: a second one is refused while this one runs.
    again = srv.post("/calibrate")
    assert again.status_code == 409 and error_of(again)["code"] == "BUSY"
    job = srv.wait_job(body["job_id"])
    assert job["state"] == "succeeded", job["error"]
    return job


def test_status_before_anything(srv: Server) -> None:
    st = srv.get("/status").json()
    assert st["state"] == "idle" and st["virtual_time"] is True
    assert len(st["joints_deg"]) == 6
    assert set(st["cameras"]) == {"left", "right"}
    assert all(c["marker_visible"] for c in st["cameras"].values()), st["cameras"]
    # on virtual time the clock captures: no loop or camera threads of their own
    assert (st["loop"]["thread"], st["loop"]["camera_threads"]) == (
        "main event loop",
        "none (virtual time)",
    )


def test_calibration_is_reported(srv: Server, calibrated: dict[str, Any]) -> None:
    cal = srv.get("/calibration").json()
    assert cal["id"] == calibrated["result"]["calibration_id"]
    assert cal["id"] == srv.get("/status").json()["calibration_id"]
    assert cal["cameras"] == ["left", "right"]
    assert np.asarray(cal["jacobian"]).shape == (12, 6)
    assert len(cal["singular_values"]) == 6 and cal["rank"] == 6
    assert 1.0 <= cal["condition_number"] == pytest.approx(calibrated["result"]["condition_number"])


def test_jog_teach_jog_home_and_servo_back(srv: Server, calibrated: dict[str, Any]) -> None:
    home = srv.get("/status").json()["joints_deg"]
    jog = srv.post("/jog", json={"delta_deg": TEACH_DELTA})
    assert jog.status_code == 200, jog.text
    assert np.allclose(jog.json()["joints_deg"], np.add(home, TEACH_DELTA), atol=0.05)
    taught = srv.post("/teach", json={"name": "pose_a"})
    assert taught.status_code == 200, taught.text
    target = taught.json()
    assert target["name"] == "pose_a" and len(target["affine"]) == 12
    assert target["calibration"] == calibrated["result"]["calibration_id"]
    assert srv.get("/targets/pose_a").json() == target
    assert "pose_a" in [t["name"] for t in srv.get("/targets").json()["targets"]]
    want = tool_pose(srv.get("/sim/truth").json())

    back = srv.post("/jog", json={"joints_deg": home})
    assert back.status_code == 200, back.text
    away_mm, away_deg = pose_error(tool_pose(srv.get("/sim/truth").json()), want)
    assert away_mm > 30.0 and away_deg > 3.0

    move = srv.post("/move", json={"target": "pose_a", "duration_s": 2.0})
    assert move.status_code == 202, move.text
    job_id = move.json()["job_id"]
    busy = srv.post("/jog", json={"delta_deg": [1, 0, 0, 0, 0, 0]})
    assert busy.status_code == 409 and error_of(busy)["code"] == "BUSY"
    busy = srv.post("/move", json={"target": "pose_a"})
    assert busy.status_code == 409 and error_of(busy)["code"] == "BUSY"
    running = srv.get("/status").json()
    assert running["state"] == "moving" and running["job"]["id"] == job_id
    job = srv.wait_job(job_id)
    assert job["state"] == "succeeded", job["error"]
    assert job["result"]["residual_px"] < 0.2
    got = tool_pose(srv.get("/sim/truth").json())
    err_mm, err_deg = pose_error(got, want)
    assert err_mm < 1.0 and err_deg < 0.2, (err_mm, err_deg)
    assert srv.get("/status").json()["state"] == "idle"


def test_a_steps_job_runs_its_steps_in_order(srv: Server, calibrated: dict[str, Any]) -> None:
    steps = [
        {"step": "jog", "delta_deg": [-3.0, 0.0, 0.0, 0.0, 0.0, -4.0]},
        {"step": "teach", "name": "pose_b"},
        {"step": "jog", "delta_deg": [3.0, 0.0, 0.0, 0.0, 0.0, 4.0]},
        {"step": "move", "target": "pose_b", "duration_s": 1.5},
        {"step": "wait", "seconds": 0.1},
    ]
    resp = srv.post("/jobs", json={"steps": steps})
    assert resp.status_code == 202, resp.text
    job = srv.wait_job(resp.json()["job_id"])
    assert job["state"] == "succeeded", job["error"]
    assert job["kind"] == "steps" and len(job["result"]["steps"]) == 5
    assert job["result"]["steps"][1] == {"name": "pose_b"}
    assert job["result"]["steps"][3]["residual_px"] < 0.2
    assert job["request"]["steps"][0]["delta_deg"] == steps[0]["delta_deg"]


def test_a_goal_no_joint_motion_reaches_is_refused_before_motion(
    srv: Server, calibrated: dict[str, Any]
) -> None:
    before = srv.get("/status").json()["joints_deg"]
    # The same 40 px shift in both cameras is not a rigid motion of the marker.
    resp = srv.post("/move", json={"relative": [40.0, 0, 0, 0, 0, 0] * 2, "duration_s": 2.0})
    assert resp.status_code == 422, resp.text
    err = error_of(resp)
    assert err["code"] == "TARGET_UNREACHABLE"
    assert err["details"]["unreachable_px"] > err["details"]["limit_px"]
    assert "teach" in err["message"]
    assert srv.get("/status").json()["joints_deg"] == before
    assert srv.get("/status").json()["state"] == "idle"


@pytest.fixture(scope="module")
def far(srv: Server, calibrated: dict[str, Any]) -> str:
    """A target taught ``TEACH_DELTA`` away, the arm back where it was: one teach (5 s of
    frames) for the cancel and the delete tests, which need a target but not its precision."""
    assert srv.post("/jog", json={"delta_deg": TEACH_DELTA}).status_code == 200
    assert srv.post("/teach", json={"name": "far"}).status_code == 200
    assert srv.post("/jog", json={"delta_deg": [-x for x in TEACH_DELTA]}).status_code == 200
    return "far"


def test_cancel_stops_the_motion(srv: Server, far: str) -> None:
    resp = srv.post("/move", json={"target": far, "duration_s": 20.0})
    assert resp.status_code == 202, resp.text
    job_id = resp.json()["job_id"]
    time.sleep(0.3)
    cancelled = srv.post(f"/jobs/{job_id}/cancel")
    assert cancelled.status_code == 200
    assert cancelled.json()["state"] == "cancelled"
    assert cancelled.json()["error"]["code"] == "CANCELLED"
    st = srv.get("/status").json()
    assert st["state"] == "idle" and st["job"] is None
    # Cancelling a finished job changes nothing.
    assert srv.post(f"/jobs/{job_id}/cancel").json()["state"] == "cancelled"


def test_jobs_are_listed_newest_first(srv: Server, calibrated: dict[str, Any]) -> None:
    jobs = srv.get("/jobs").json()["jobs"]
    assert [j["created_at"] for j in jobs] == sorted((j["created_at"] for j in jobs), reverse=True)
    assert jobs[-1]["id"] == calibrated["id"]
    assert {j["state"] for j in srv.get("/jobs", params={"state": "cancelled"}).json()["jobs"]} == {
        "cancelled"
    }
    assert len(srv.get("/jobs", params={"limit": 1}).json()["jobs"]) == 1


def test_delete_a_target(srv: Server, far: str) -> None:
    assert srv.get(f"/targets/{far}").status_code == 200
    assert srv.delete(f"/targets/{far}").json() == {"deleted": far}
    assert srv.get(f"/targets/{far}").status_code == 404
    assert far not in [t["name"] for t in srv.get("/targets").json()["targets"]]


def test_history_targets_and_calibration_survive_a_restart(
    srv: Server, calibrated: dict[str, Any], server_factory: Callable[..., Server], cell_dir: Path
) -> None:
    jobs = srv.get("/jobs").json()["jobs"]
    targets = srv.get("/targets").json()
    cal_id = srv.get("/calibration").json()["id"]
    srv.client.close()
    srv.thread.stop()
    again = server_factory(cell_dir)
    assert again.get("/jobs").json()["jobs"] == jobs
    assert again.get("/targets").json() == targets
    assert again.get("/calibration").json()["id"] == cal_id
