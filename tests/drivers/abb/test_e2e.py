"""End to end over loopback sockets: the real API server with ``robot: {driver: abb}``
against the emulated IRC5, its simulated cameras watching an arm that mirrors the joints
the driver reads back. Calibrate, teach, servo back to the taught target; then a
disconnect mid-move: link_lost, a failed job, reconnection, nothing executed twice."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.config import parse_config
from cell.core.errors import LinkLost
from cell.runtime.build import build_cell
from drivers.abb.config import AbbRobotConfig
from drivers.abb.driver import AbbRobot
from drivers.abb.egm_driver import EgmDriver
from drivers.abb.emulator import AbbControllerEmulator
from drivers.sim.model import forward_kinematics
from tests.api.conftest import Server, error_of, start_server
from tests.api.test_flow import pose_error

pytestmark = pytest.mark.serial  # the emulated IRC5 over loopback sockets, on the wall clock

ROOT = Path(__file__).resolve().parents[3]
TEACH_DELTA = [3.0, 2.0, -2.0, 0.0, 2.0, 4.0]


class EmulatorThread:
    """The emulator on an event loop of its own, as a separate controller would be."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=0)
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self._thread.start()
        self.call(self.emu.start())

    def call(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(10.0)

    def later(self, fn: Callable[[], None]) -> None:
        self.loop.call_soon_threadsafe(fn)

    def stop(self) -> None:
        self.call(self.emu.close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5.0)
        self.loop.close()


@pytest.fixture(scope="module")
def emulator() -> Iterator[EmulatorThread]:
    emu = EmulatorThread()
    yield emu
    emu.stop()


@pytest.fixture(scope="module")
def srv(emulator: EmulatorThread, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("abb")
    emu = emulator.emu
    # a narrow view at a quarter of the pixels: the marker as large as at 640×480 and 30°,
    # for a quarter of the rendering
    common = {
        "look_at": (0.9, 0.0, 0.8),
        "fov_deg": 15.0,
        "resolution": (320, 240),
        "noise_px": 0.1,
        "rate_hz": 8.0,
    }
    config = parse_config(
        {
            "robot": {
                "driver": "abb",
                "motion_port": emu.motion_port,
                "state_port": emu.state_port,
                "reconnect": {"initial_s": 0.1, "max_s": 0.3},
                "stream_rate_hz": 20.0,
                "rws": {"url": emu.url(), "gripper_signal": "DO_GRIPPER"},
            },
            "cameras": [
                {"name": "left", "source": "sim", "position": (3.2, -0.96, 1.3), **common},
                {"name": "right", "source": "sim", "position": (3.2, 0.96, 1.3), **common},
            ],
            "control": {
                "rate_hz": 20,
                "gains": {"p": 2.0},
                "stale_ms": 2000,  # the test machine is shared: frames can come late
                "settle_s": 0.5,
                "timeout_s": 20,
            },
            "calibration": {
                "step_deg": 2.0,
                "mode": "forward",
                "frames": 2,
                "teach_frames": 5,
                "teach_noise_px": None,  # five frames, not up to 10 s of them at 8 Hz
                "accuracy_px": 0.2,  # the tracker on a quarter of the pixels
            },
            "store": {"path": str(tmp / "cell.db")},
            "api": {"token_file": str(tmp / "api-token")},
        }
    )
    server = start_server(config)
    yield server
    server.client.close()
    server.thread.stop()


def test_calibrate_teach_and_servo_to_the_target_over_simple_message(
    srv: Server, emulator: EmulatorThread
) -> None:
    emu = emulator.emu
    st = srv.get("/status").json()
    assert st["state"] == "idle" and st["virtual_time"] is False
    assert st["robot_link"]["up"] and st["robot_link"]["state_age_ms"] < 300
    np.testing.assert_allclose(st["joints_deg"], np.degrees(emu.q), atol=1e-3)
    assert all(c["marker_visible"] for c in st["cameras"].values()), st["cameras"]

    cal = srv.post("/calibrate")
    assert cal.status_code == 202, cal.text
    job = srv.wait_job(cal.json()["job_id"], 60.0)
    assert job["state"] == "succeeded", job["error"]
    assert emu.stats.trajectories >= 6  # each test movement was a downloaded trajectory

    home = srv.get("/status").json()["joints_deg"]
    assert srv.post("/jog", json={"delta_deg": TEACH_DELTA}).status_code == 200
    want = np.degrees(emu.q)
    np.testing.assert_allclose(want, np.add(home, TEACH_DELTA), atol=0.3)
    assert srv.post("/teach", json={"name": "pose_a"}).status_code == 200
    assert srv.post("/jog", json={"joints_deg": home}).status_code == 200

    move = srv.post("/move", json={"target": "pose_a", "duration_s": 1.5})
    assert move.status_code == 202, move.text
    before = emu.stats.trajectories
    job = srv.wait_job(move.json()["job_id"], 40.0)
    assert job["state"] == "succeeded", job["error"]
    assert emu.stats.trajectories - before > 10  # the servo streamed short trajectories
    # the tool, where the controller's joints put it, is back at the taught pose
    err_mm, err_deg = pose_error(forward_kinematics(emu.q), forward_kinematics(np.radians(want)))
    # (a quarter of the pixels and a five-frame teach: looser than the simulated cell's)
    away_mm, away_deg = pose_error(
        forward_kinematics(np.radians(home)), forward_kinematics(np.radians(want))
    )
    assert away_mm > 30.0 and away_deg > 2.0
    assert err_mm < 3.0 and err_deg < 1.0, (err_mm, err_deg)

    # the gripper is the controller's digital output, set through RWS
    gripped = srv.post("/grip", json={"closed": True})
    assert gripped.status_code == 200, gripped.text
    assert gripped.json()["closed"] is True and gripped.json()["holding"] is None
    assert emu.signals["DO_GRIPPER"] == 1
    assert srv.post("/grip", json={"closed": False}).status_code == 200
    assert emu.signals["DO_GRIPPER"] == 0


def test_a_disconnect_mid_move_is_link_lost_and_nothing_runs_twice(
    srv: Server, emulator: EmulatorThread
) -> None:
    emu = emulator.emu
    assert srv.post("/jog", json={"delta_deg": [-3.0, 0, 0, 0, 0, 0]}).status_code == 200
    move = srv.post("/move", json={"target": "pose_a", "duration_s": 3.0})
    assert move.status_code == 202, move.text
    t_end = time.monotonic() + 10
    while not emu.in_motion:
        assert time.monotonic() < t_end
        time.sleep(0.01)
    emulator.later(emu.drop_connections)
    job = srv.wait_job(move.json()["job_id"], 20.0)
    assert job["state"] == "failed"
    assert job["error"]["code"] == "DRIVER_UNAVAILABLE"
    assert "link to the ABB controller" in job["error"]["message"]
    st = srv.get("/status").json()
    assert st["state"] == "link_lost"
    assert srv.get("/health").json()["ready"] is False
    refused = srv.post("/jog", json={"delta_deg": [1.0, 0, 0, 0, 0, 0]})
    assert refused.status_code >= 400 and "link" in error_of(refused)["message"]

    t_end = time.monotonic() + 5
    while not srv.get("/status").json()["robot_link"]["up"]:
        assert time.monotonic() < t_end, "the driver did not reconnect"
        time.sleep(0.05)
    sent = emu.stats.trajectories
    time.sleep(0.5)
    assert emu.stats.trajectories == sent  # nothing is re-sent after reconnecting
    assert srv.get("/status").json()["state"] == "link_lost"  # until the operator resets
    assert srv.post("/reset").status_code == 200
    st = srv.get("/status").json()
    assert st["state"] == "idle" and st["robot_link"]["reconnects"] == 1
    assert srv.post("/jog", json={"delta_deg": [1.0, 0, 0, 0, 0, 0]}).status_code == 200
    assert emu.stats.trajectories == sent + 1


def test_cell_emulate_abb_is_a_program_the_driver_talks_to(tmp_path: Path) -> None:
    import socket

    ports = []
    for _ in range(3):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        egm_port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate-abb", "--motion-port", str(ports[0]),
         "--state-port", str(ports[1]), "--rws-port", str(ports[2]), "--max-points", "100",
         "--egm-sensor", f"127.0.0.1:{egm_port}", "--egm-restart-s", "0.5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert f"motion {ports[0]}, state {ports[1]}" in line, proc.stderr.read()

        async def body() -> None:
            cfg = AbbRobotConfig(motion_port=ports[0], state_port=ports[1], max_points=100)
            robot = AbbRobot(cfg, time_origin=time.monotonic())
            await robot.connect()
            try:
                q = (await robot.state()).q
                await robot.move_joints(q + np.radians([2.0, 0, 0, 0, 0, 0]), 0.2)
                got = (await robot.state()).q
                np.testing.assert_allclose(got - q, np.radians([2.0, 0, 0, 0, 0, 0]), atol=1e-5)
                # the program's EGM robot moves the same arm, for a cell built with abb-egm
                egm_cfg = parse_config(
                    {"robot": {"driver": "abb-egm", "host": "127.0.0.1", "egm_port": egm_port,
                               "bind_host": "127.0.0.1", "link": "thread"},
                     "cameras": [{"name": "left", "source": "sim", "position": (3.2, -0.96, 1.3),
                                  "look_at": (0.9, 0, 0.8), "resolution": (320, 240)}]}
                )  # fmt: skip
                parts = build_cell(egm_cfg)
                assert isinstance(parts.robot, EgmDriver)
                await parts.robot.connect()
                try:
                    q_egm = (await parts.robot.state()).q
                    np.testing.assert_allclose(q_egm, got, atol=1e-4)
                    goal = q_egm + np.radians([0, 0, 0, 0, 0, 3.0])
                    await parts.robot.move_joints(goal, 0.3)
                    t_end = time.monotonic() + 5.0
                    while np.abs((await robot.state()).q - goal).max() > np.radians(0.1):
                        assert time.monotonic() < t_end, "simple_message never saw EGM's move"
                        await asyncio.sleep(0.05)
                finally:
                    await parts.robot.close()
                    if parts.sim is not None:
                        parts.sim.close()
            finally:
                await robot.close()

        asyncio.run(body())
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err


def test_the_link_lost_error_is_a_driver_unavailable() -> None:
    err = LinkLost("gone")
    assert err.code == "DRIVER_UNAVAILABLE"
