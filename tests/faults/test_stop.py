"""A stop during a move, on wall time with the loop in its own thread: the motion stops
within a tick, and a stop that lands between the loop's halt check and the set-point it
is sending is not overridden by that set-point.

The stop latency is printed (a figure, as a benchmark prints it); the only timed
assertion is a generous bound that a stuck loop would break.
"""

from __future__ import annotations

import statistics
import time

import httpx
import pytest

from cell.core.errors import DriverUnavailable
from tests.api.conftest import AUTH, TOKEN
from tests.faults.conftest import WallCell

pytestmark = pytest.mark.serial  # the wall-time cell (faults/conftest.py): stop latency

_MOVES = 3  # stops measured


def start_move(cell: WallCell, ticks: int) -> str:
    """Start a move to the taught target and wait until the loop has ticked ``ticks``."""
    resp = cell.server.post("/move", json={"target": "a", "duration_s": 3.0})
    assert resp.status_code == 202, resp.text
    end = time.monotonic() + 30
    while True:
        job = cell.server.get("/status").json()["job"]
        if job is not None and job["progress"].get("ticks", 0) >= ticks:
            return str(resp.json()["job_id"])
        assert time.monotonic() < end, "the move did not start"
        time.sleep(0.01)


def test_a_stop_during_a_move_stops_the_motion_within_a_tick(wall_cell: WallCell) -> None:
    cell = wall_cell
    h = 1.0 / cell.server.config.control.rate_hz
    latencies, answered = [], []
    for _ in range(_MOVES):
        job_id = start_move(cell, 25)
        t0 = cell.now()
        resp = cell.server.post("/stop", json={"reason": "fault test"})
        answered.append(cell.now() - t0)
        assert resp.status_code == 200, resp.text
        job = cell.server.wait_job(job_id, 30)
        assert job["state"] == "cancelled" and job["error"]["message"] == "fault test"
        after = cell.robot.since(t0)
        stops = [t for t, kind in after if kind == "stop"]
        assert stops, "the robot was never told to stop"
        # The stop is the robot's last word: no set-point reaches it after the last stop,
        # and at most the one the loop was sending when the stop came.
        assert after[-1][1] == "stop", after
        assert sum(kind == "stream" for _, kind in after) <= 1, after
        latencies.append(stops[0] - t0)
        cell.assert_stays_at_rest()
        assert cell.server.get("/status").json()["state"] == "halted"
        cell.reset()
    ms = [x * 1e3 for x in latencies]
    print(
        f"\nstop latency (POST /stop sent -> robot.stop applied), {_MOVES} moves at "
        f"{1 / h:g} Hz: median {statistics.median(ms):.2f} ms, max {max(ms):.2f} ms "
        f"(one tick {h * 1e3:g} ms); /stop answered in max {max(answered) * 1e3:.1f} ms"
    )
    assert max(latencies) < 0.5, f"the stop took {max(ms):.0f} ms to reach the robot"


def test_a_stop_between_the_halt_check_and_the_set_point_is_not_overridden(
    wall_cell: WallCell,
) -> None:
    """The race of #17: the loop has checked the halt latch and is sending a set-point when
    the stop arrives, and the coordinator's stop reaches the robot first. The set-point
    must not be the robot's last command."""
    cell = wall_cell
    rt = cell.runtime
    halted_at: list[float] = []

    def stop_now() -> None:
        cell.robot.before_stream = None  # once
        cell.call(rt.halt("stop in the race window"))
        job = rt._job
        end = time.monotonic() + 10
        while job is not None and not job.task.done():  # the coordinator has held and ended it
            assert time.monotonic() < end
            time.sleep(0.001)
        halted_at.append(cell.now())

    job_id = start_move(cell, 25)
    cell.robot.before_stream = stop_now
    job = cell.server.wait_job(job_id, 30)
    assert job["state"] == "cancelled"
    time.sleep(0.2)  # whatever the loop thread still does, it has done
    assert halted_at, "the loop sent no set-point after the hook was set"
    after = cell.robot.since(halted_at[0])
    assert after and after[0][1] == "stream", after  # the set-point in flight got through...
    assert after[-1][1] == "stop", after  # ... and the loop stopped the robot after it
    cell.assert_stays_at_rest()
    cell.reset()


def test_a_stop_that_raises_still_ends_the_job(wall_cell: WallCell) -> None:
    """halt() cancels the job before it stops the robot: a driver whose stop fails leaves
    the cell halted and the job ended, not a job still running with the halt latched."""
    cell = wall_cell
    job_id = start_move(cell, 10)
    cell.robot.stop_fails = DriverUnavailable("the controller refused the stop")
    try:
        resp = cell.server.post("/stop", json={"reason": "stop refused"})
        assert resp.status_code == 503, resp.text
        assert resp.json()["error"]["code"] == "DRIVER_UNAVAILABLE"
        job = cell.server.wait_job(job_id, 30)
        assert job["state"] == "cancelled" and job["error"]["message"] == "stop refused"
        status = cell.server.get("/status").json()
        assert status["state"] == "halted" and status["job"] is None
    finally:
        cell.robot.stop_fails = None
    assert cell.server.post("/stop").status_code == 200  # the stop gets through now
    cell.assert_stays_at_rest()
    cell.reset()


def test_a_locked_out_client_with_the_right_token_stops_a_move(wall_cell: WallCell) -> None:
    """20 wrong tokens from one client during a move, then /stop with the right token from
    the same client: served, the job ends and the arm comes to rest."""
    cell = wall_cell
    job_id = start_move(cell, 10)
    wrong = {"Authorization": f"Bearer {TOKEN}-wrong"}
    url = cell.server.url
    with httpx.Client(base_url=url, timeout=30.0) as client:  # the same address as the rest
        codes = [client.get("/status", headers=wrong).status_code for _ in range(20)]
        assert codes[-1] == 429, codes  # locked out (api.auth_max_failures, default 10)
        t0 = cell.now()
        resp = client.post("/stop", headers=AUTH, json={"reason": "under lockout"})
        assert resp.status_code == 200, resp.text
        assert resp.json()["state"] == "halted"
        retry = client.get("/status", headers=wrong)
        assert retry.status_code == 429 and int(retry.headers["retry-after"]) > 0
    assert [k for _, k in cell.robot.since(t0)].count("stop") >= 1
    job = cell.server.wait_job(job_id, 30)
    assert job["state"] == "cancelled" and job["error"]["message"] == "under lockout"
    cell.assert_stays_at_rest()
    assert cell.server.get("/status").json()["state"] == "halted"
    cell.reset()
