"""A camera stalls in the middle of a move, on wall time: its render worker process is
frozen with SIGSTOP, so the capture blocks and no frame comes, as from a hung camera.
Within ``control.stale_ms`` plus one tick of its last frame the robot holds, the fault is
in ``/status``, and nothing moves until a reset."""

from __future__ import annotations

import os
import signal
import time

import pytest

from tests.api.conftest import error_of
from tests.faults.conftest import WallCell
from tests.faults.test_stop import start_move

pytestmark = pytest.mark.serial  # the wall-time cell (faults/conftest.py), stalled

# Allowed beyond stale_ms + one tick: a late tick and the stop's own latency on the shared
# 2-core machine (the measured figure is printed).
_SLACK_S = 0.1


def test_a_stalled_camera_holds_the_robot_within_stale_ms_and_a_tick(wall_cell: WallCell) -> None:
    cell = wall_cell
    rt = cell.runtime
    c = cell.server.config.control
    h = 1.0 / c.rate_hz
    worker = cell.world.render_workers["left"]
    job_id = start_move(cell, 25)
    os.kill(worker.pid, signal.SIGSTOP)
    try:
        t_stall = cell.now()
        job = cell.server.wait_job(job_id, 30)
        assert job["state"] == "failed", job
        assert job["error"]["code"] == "MARKER_NOT_VISIBLE"
        assert job["error"]["details"]["cameras"] == ["left"]
        assert f"within {c.stale_ms:g} ms" in job["error"]["message"]
        last = rt.measurements.last_seen("left")
        assert last is not None
        stops = [t for t, kind in cell.robot.since(t_stall) if kind == "stop"]
        assert stops, "the robot was never told to hold"
        hold_s = stops[0] - last.t_capture
        print(
            f"\nstalled camera: robot held {hold_s * 1e3:.0f} ms after its last frame "
            f"(stale_ms {c.stale_ms:g} + one tick {h * 1e3:g} ms)"
        )
        assert hold_s <= c.stale_ms / 1e3 + h + _SLACK_S
        # The fault is reported, and the cell refuses motion.
        st = cell.server.get("/status").json()
        assert st["state"] == "fault"
        assert st["faults"][-1]["code"] == "MARKER_NOT_VISIBLE"
        assert "left" in st["faults"][-1]["message"]
        assert cell.server.get("/health").json()["ready"] is False
        # the cameras' threads run at real-time priority below the loop's, where allowed
        threads = (st["loop"]["thread"], st["loop"]["camera_threads"])
        assert threads in (("SCHED_FIFO 50", "SCHED_FIFO 40"),) or all(
            t.startswith("normal (SCHED_FIFO not allowed") for t in threads
        ), threads
        for path, body in (("/move", {"target": "a"}), ("/jog", {"delta_deg": [1, 0, 0, 0, 0, 0]})):
            refused = cell.server.post(path, json=body)
            assert refused.status_code == 409 and error_of(refused)["code"] == "HALTED", path
        cell.assert_stays_at_rest()
    finally:
        os.kill(worker.pid, signal.SIGCONT)
    # The camera delivers again; the cell still holds until the operator resets it.
    end = time.monotonic() + 20
    while True:
        age = cell.server.get("/status").json()["cameras"]["left"]["age_ms"]
        if age is not None and age < c.stale_ms:
            break
        assert time.monotonic() < end, "the camera did not come back after SIGCONT"
        time.sleep(0.05)
    cell.assert_stays_at_rest()
    assert cell.server.get("/status").json()["state"] == "fault"
    cell.reset()
    assert cell.server.get("/health").json()["ready"] is True
