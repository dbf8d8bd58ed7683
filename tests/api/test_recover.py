"""A halt while the gripper holds a die, over REST on the simulated cell (virtual time):
the reset leads to ``recovery_needed``, where only a jog runs, at
``safety.recovery_speed_percent`` of the joint speed, until ``POST /recover``; only
``release: true`` opens the gripper. The restart cases (kill -9, SIGTERM) are in
``tests/faults/test_recover_restart.py``."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest

from cell.config import parse_config
from cell.runtime.store import Store
from tests.api.conftest import Server, error_of, small_cell_config, start_server


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """An uncalibrated cell with small cameras: nothing here servos."""
    server = start_server(small_cell_config(tmp_path_factory.mktemp("recover")))
    yield server
    server.client.close()
    server.thread.stop()


def _over_a_die(srv: Server, skip: tuple[str, ...] = ()) -> tuple[str, list[float], list[float]]:
    """Jog above the first die in reach (bar ``skip``): its name, the joints 10 cm above it
    and at its grasp (deg)."""
    dice = srv.get("/sim/truth").json()["dice"]
    name = next(
        n for n, d in sorted(dice.items()) if d["grasp_joints_deg"] is not None and n not in skip
    )
    above, at = dice[name]["approach_joints_deg"], dice[name]["grasp_joints_deg"]
    assert srv.post("/jog", {"joints_deg": above}).status_code == 200
    return name, above, at


def _grip(srv: Server, die: str) -> None:
    grip = srv.post("/grip", {"closed": True})
    assert grip.status_code == 200 and grip.json()["holding"] is True, grip.text
    assert srv.get("/sim/truth").json()["gripper"]["holding"] == die


def _held(srv: Server) -> bool:
    """``holding`` as committed to the server's store file (read by a second connection)."""
    store = Store(srv.config.store.path)
    try:
        return store.cell_state().holding
    finally:
        store.close()


def test_a_halt_while_holding_needs_a_recovery_that_only_a_jog_and_release_end(
    srv: Server,
) -> None:
    die, above, at = _over_a_die(srv)
    t0 = srv.get("/status").json()["time_s"]
    assert srv.post("/jog", {"joints_deg": at}).status_code == 200  # down at full speed
    normal_s = srv.get("/status").json()["time_s"] - t0
    _grip(srv, die)
    assert srv.post("/recover", {"release": True}).status_code == 409  # idle: nothing owed

    assert srv.post("/stop", {"reason": "light curtain"}).json()["state"] == "halted"
    reset = srv.post("/reset")
    assert reset.status_code == 200 and reset.json()["state"] == "recovery_needed"
    health = srv.client.get("/health").json()
    assert health["ready"] is False and health["state"] == "recovery_needed"

    # everything but a jog is refused, with the code and what to do
    refused = {
        "/jobs": {"steps": [{"step": "wait", "seconds": 0.1}]},
        "/calibrate": None,
        "/grip": {"closed": False},
        "/teach": {"name": "x"},
    }
    for path, body in refused.items():
        resp = srv.post(path, body)
        assert resp.status_code == 409, (path, resp.text)
        err = error_of(resp)
        assert err["code"] == "RECOVERY_NEEDED", (path, err)
        assert "halted while the gripper held a part" in err["message"]
        assert "POST /recover" in err["message"]
    assert srv.get("/sim/truth").json()["gripper"]["holding"] == die  # nothing opened it

    # the jog runs (the part lifted clear), at the reduced speed, and the cell stays in
    # recovery_needed
    t0 = srv.get("/status").json()["time_s"]
    assert srv.post("/jog", {"joints_deg": above}).status_code == 200
    recovery_s = srv.get("/status").json()["time_s"] - t0
    assert srv.get("/status").json()["state"] == "recovery_needed"
    config = parse_config({})
    speed = math.radians(config.control.max_joint_speed_deg_s)
    # the robot's own interpolator runs the jog (control.joint_moves: driver) at the
    # reduced speed on average
    slow = max(
        0.2,
        float(np.max(np.abs(np.radians(np.subtract(above, at)))))
        / (speed * config.safety.recovery_speed_percent / 100),
    )
    print(f"jog down {normal_s:.2f} s, up in recovery {recovery_s:.2f} s (at least {slow:.2f})")
    assert normal_s < recovery_s and slow <= recovery_s, (normal_s, slow, recovery_s)
    assert srv.get("/sim/truth").json()["gripper"]["holding"] == die  # carried along

    resp = srv.post("/recover", {"release": True})
    assert resp.status_code == 200, resp.text
    assert resp.json() == {"state": "idle", "holding": False, "gripper_closed": False}
    assert srv.get("/sim/truth").json()["gripper"]["holding"] is None
    assert srv.client.get("/health").json()["ready"] is True
    assert _held(srv) is False


def test_a_part_kept_at_recovery_stays_held_and_a_dice_job_refuses_until_it_is_opened(
    srv: Server,
) -> None:
    die, _, at = _over_a_die(srv)
    assert srv.post("/jog", {"joints_deg": at}).status_code == 200
    _grip(srv, die)
    assert _held(srv) is True  # committed with the grasp
    srv.post("/stop")
    assert srv.post("/reset").json()["state"] == "recovery_needed"
    bad = srv.post("/recover", {"release": "maybe"})
    assert bad.status_code == 422 and error_of(bad)["code"] == "VALIDATION_ERROR"

    resp = srv.post("/recover", {"release": False})
    assert resp.status_code == 200, resp.text
    assert resp.json() == {"state": "idle", "holding": True, "gripper_closed": True}
    assert srv.get("/sim/truth").json()["gripper"]["holding"] == die
    again = srv.post("/recover", {"release": False})
    assert again.status_code == 409 and error_of(again)["code"] == "INVALID_STATE"

    tower = srv.post("/jobs", {"task": "dice_tower"})
    assert tower.status_code == 409, tower.text
    err = error_of(tower)
    assert err["code"] == "GRIPPER_HOLDING" and "open the gripper" in err["message"]

    opened = srv.post("/grip", {"closed": False})
    assert opened.status_code == 200 and opened.json()["closed"] is False
    assert _held(srv) is False
    tower = srv.post("/jobs", {"task": "dice_tower"})
    assert error_of(tower)["code"] == "NOT_CALIBRATED"  # now refused for what it lacks


def test_a_job_cancelled_with_a_die_in_the_gripper_leaves_the_cell_in_recovery(
    srv: Server,
) -> None:
    dice = srv.get("/sim/truth").json()["dice"]
    name, die = next((n, d) for n, d in sorted(dice.items()) if d["grasp_joints_deg"])
    steps = [
        {"step": "jog", "joints_deg": die["approach_joints_deg"]},
        {"step": "jog", "joints_deg": die["grasp_joints_deg"]},
        {"step": "grip", "closed": True},
        {"step": "jog", "joints_deg": die["approach_joints_deg"]},
        {"step": "wait", "seconds": 600},
    ]
    job_id = srv.post("/jobs", {"steps": steps}).json()["job_id"]
    end = time.monotonic() + 120
    while (srv.get("/status").json()["job"] or {}).get("progress", {}).get("step") != 5:
        assert time.monotonic() < end, srv.get(f"/jobs/{job_id}").json()
    store = Store(srv.config.store.path)  # what a kill -9 now would leave
    try:
        assert store.cell_state().interrupted_job == job_id
        assert store.cell_state().holding is True
    finally:
        store.close()
    assert srv.post(f"/jobs/{job_id}/cancel").json()["state"] == "cancelled"
    st = srv.get("/status").json()
    assert st["state"] == "recovery_needed" and st["halted"] is False
    assert srv.get("/sim/truth").json()["gripper"]["holding"] == name  # lifted, still held
    assert srv.post("/recover", {"release": True}).json()["holding"] is False
