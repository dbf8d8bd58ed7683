"""The emulated IRC5 (``drivers/abb/emulator.py``, what ``cell emulate-abb`` runs) kills the
robot link in the middle of a move of a calibration job, over loopback sockets against the
real API server: the job fails, the cell is ``link_lost``, the driver reconnects, and the
emulator receives nothing of the killed move again."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from cell.config import parse_config
from tests.api.conftest import Server, error_of, start_server
from tests.drivers.abb.test_e2e import EmulatorThread

pytestmark = pytest.mark.serial  # the emulated IRC5 over loopback sockets, on the wall clock


@pytest.fixture
def abb(tmp_path: Path) -> Iterator[tuple[Server, EmulatorThread]]:
    emulator = EmulatorThread()
    emu = emulator.emu
    # a narrow view at a quarter of the pixels, as in tests/drivers/abb/test_e2e.py
    common = {
        "look_at": (0.9, 0.0, 0.8),
        "fov_deg": 15.0,
        "resolution": (320, 240),
        "rate_hz": 8.0,
    }
    config = parse_config(
        {
            "robot": {
                "driver": "abb",
                "motion_port": emu.motion_port,
                "state_port": emu.state_port,
                "reconnect": {"initial_s": 0.1, "max_s": 0.3},
                "rws": {"url": emu.url(), "gripper_signal": "DO_GRIPPER"},
            },
            "cameras": [
                {"name": "left", "source": "sim", "position": (3.2, -0.96, 1.3), **common},
                {"name": "right", "source": "sim", "position": (3.2, 0.96, 1.3), **common},
            ],
            "control": {"rate_hz": 20, "stale_ms": 2000},
            "calibration": {"step_deg": 2.0, "mode": "forward", "frames": 2},
            "store": {"path": str(tmp_path / "cell.db")},
            "api": {"token_file": str(tmp_path / "api-token")},
        }
    )
    server = start_server(config)
    try:
        yield server, emulator
    finally:
        server.client.close()
        server.thread.stop()
        emulator.stop()


def _until(what: str, ok: object, timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not (ok() if callable(ok) else ok):
        assert time.monotonic() < end, what
        time.sleep(0.02)


def test_a_link_killed_mid_move_fails_the_job_and_nothing_is_replayed(
    abb: tuple[Server, EmulatorThread],
) -> None:
    srv, emulator = abb
    emu = emulator.emu
    job = srv.post("/calibrate")
    assert job.status_code == 202, job.text
    _until("the calibration's first test movement did not start", lambda: emu.in_motion, 60)
    emulator.later(emu.drop_connections)  # the controller side closes the sockets
    rec = srv.wait_job(job.json()["job_id"], 30)
    assert rec["state"] == "failed"
    assert rec["error"]["code"] == "DRIVER_UNAVAILABLE"
    assert "link to the ABB controller" in rec["error"]["message"]
    killed = emu.stats.executed[-1]
    st = srv.get("/status").json()
    assert st["state"] == "link_lost"
    assert srv.get("/health").json()["ready"] is False

    _until("the driver did not reconnect", lambda: srv.get("/status").json()["robot_link"]["up"])
    assert emu.stats.connections["motion"] == 2
    received, executed = emu.stats.points_received, len(emu.stats.executed)
    time.sleep(0.5)
    # Nothing of the killed move, nor anything else, is sent after the reconnection.
    assert emu.stats.points_received == received
    assert len(emu.stats.executed) == executed
    assert srv.get("/status").json()["state"] == "link_lost"  # until the operator resets
    refused = srv.post("/jog", json={"delta_deg": [1.0, 0, 0, 0, 0, 0]})
    assert refused.status_code == 503 and "reset" in error_of(refused)["message"]
    assert emu.stats.points_received == received

    assert srv.post("/reset").status_code == 200
    st = srv.get("/status").json()
    assert st["state"] == "idle" and st["robot_link"]["reconnects"] == 1
    q0 = st["joints_deg"]
    assert srv.post("/jog", json={"delta_deg": [1.0, 0, 0, 0, 0, 0]}).status_code == 200
    # Exactly one new trajectory, and it is the jog's, not the killed move's.
    assert len(emu.stats.executed) == executed + 1
    jog = emu.stats.executed[-1]
    assert jog != killed
    assert math.degrees(jog[-1][0]) == pytest.approx(q0[0] + 1.0, abs=0.05)
    assert [math.degrees(x) for x in jog[-1][1:]] == pytest.approx(q0[1:], abs=0.05)
