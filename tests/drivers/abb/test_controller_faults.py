"""The controller's own faults on the emulated IRC5, as the drivers decode them.

Faults are injected the way an operator of ``cell emulate-abb`` does, over HTTP to the
emulator's fault endpoint (``POST /emulator/fault`` on the RWS port), and read back
through the drivers over real loopback sockets: the simple_message STATUS (driver
``abb``) and the EgmRobot feedback (driver ``abb-egm``). Each fault must show in the
decoded ``JointState.controller``; the polls are generous, nothing asserts a timing.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

from cell.core.errors import DriverUnavailable
from cell.core.types import ControllerFault, ControllerStatus
from drivers.abb import simple_message as sm
from drivers.abb.config import AbbRobotConfig
from drivers.abb.driver import AbbRobot
from drivers.abb.egm_config import EgmRobotConfig
from drivers.abb.egm_driver import EgmDriver
from drivers.abb.egm_emulator import AttributeArm, EgmRobotEmulator
from drivers.abb.emulator import AbbControllerEmulator, FaultError
from drivers.abb.joints import to_controller
from drivers.sim.model import IRB2000
from tools.emulate import parse_fault

pytestmark = pytest.mark.serial  # the emulated IRC5 over loopback sockets

T = TypeVar("T")
HOME = IRB2000.home
ROOT = Path(__file__).resolve().parents[3]
POLL_S = 10.0  # generous: the shared test machine may be busy


def run(coro: Awaitable[T]) -> T:
    return asyncio.run(asyncio.wait_for(coro, 60.0))  # type: ignore[arg-type]


def _http(url: str, body: dict[str, Any] | None = None) -> tuple[int, Any]:
    """GET (no body) or POST a JSON body; (status, decoded JSON)."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method="GET" if body is None else "POST")
    try:
        with urllib.request.urlopen(req, timeout=5.0) as resp:
            return resp.status, json.loads(resp.read() or b"null")
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read() or b"null")


async def inject(emu: AbbControllerEmulator, **body: Any) -> Any:
    """``POST /emulator/fault``, off the loop that serves it; asserts 200."""
    status, payload = await asyncio.to_thread(_http, emu.url() + "/emulator/fault", body)
    assert status == 200, payload
    return payload


async def until(cond: Callable[[], Awaitable[bool]], what: str) -> None:
    t_end = time.monotonic() + POLL_S
    while not await cond():
        assert time.monotonic() < t_end, f"never saw {what}"
        await asyncio.sleep(0.005)


@asynccontextmanager
async def sm_cell() -> AsyncIterator[tuple[AbbControllerEmulator, AbbRobot]]:
    emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=0)
    await emu.start()
    cfg = AbbRobotConfig(
        motion_port=emu.motion_port,
        state_port=emu.state_port,
        reconnect={"initial_s": 0.05, "max_s": 0.2},  # type: ignore[arg-type]
    )
    robot = AbbRobot(cfg, time_origin=time.monotonic())
    try:
        await robot.connect()
        yield emu, robot
    finally:
        await robot.close()
        await emu.close()


# --- simple_message STATUS --------------------------------------------------------------------


def test_each_controller_fault_shows_in_the_status_the_driver_decodes() -> None:
    async def body() -> None:
        async with sm_cell() as (emu, robot):

            async def ctl() -> ControllerStatus:
                return (await robot.state()).controller

            async def shows(pred: Callable[[ControllerStatus], bool], what: str) -> None:
                async def cond() -> bool:
                    return pred(await ctl())

                await until(cond, what)

            await shows(lambda c: c.source == "simple_message STATUS", "the first STATUS")
            c = await ctl()
            assert (c.e_stopped, c.motors_on, c.manual, c.in_error, c.motion_possible) == (
                False,
                True,
                False,
                False,
                True,
            )
            assert c.faults == () and c.rapid_running is None  # the RAPID server says nothing

            faults = await inject(emu, fault="estop", on=True)
            assert faults["estop"] and faults["motors_off"]
            await shows(lambda c: bool(c.e_stopped), "the e-stop")
            c = await ctl()
            assert c.motors_on is False and c.motion_possible is False
            assert ControllerFault.ESTOP in c.faults
            await inject(emu, fault="estop", on=False)  # the button only: drives stay off
            await shows(lambda c: c.e_stopped is False, "the e-stop released")
            assert (await ctl()).motors_on is False
            await inject(emu, fault="motors-off", on=False)
            await shows(lambda c: bool(c.motors_on and c.motion_possible), "the drives on")

            await inject(emu, fault="motors-off", on=True)
            await shows(lambda c: c.motors_on is False and not c.e_stopped, "the drives off")
            await inject(emu, fault="motors-off", on=False)
            await shows(lambda c: bool(c.motors_on), "the drives on again")

            await inject(emu, fault="manual", on=True)
            await shows(lambda c: bool(c.manual), "manual mode")
            assert (await ctl()).motion_possible  # manual is no stop
            await inject(emu, fault="manual", on=False)
            await shows(lambda c: c.manual is False, "auto mode")

            await inject(emu, fault="controller-error", on=True, code=50056)
            await shows(lambda c: bool(c.in_error), "the controller error")
            c = await ctl()
            assert c.error_code == 50056 and c.motion_possible is False
            assert ControllerFault.CONTROLLER_ERROR in c.faults
            assert "controller error 50056" in (await robot.state()).faults
            await inject(emu, fault="controller-error", on=False)
            await shows(lambda c: c.in_error is False and bool(c.motion_possible), "no error")

    run(body())


def test_an_estop_mid_move_stops_the_arm_at_once_and_nothing_moves_until_reset() -> None:
    async def body() -> None:
        async with sm_cell() as (emu, robot):
            goal = HOME + np.radians([20.0, 0, 0, 0, 0, 0])
            move = asyncio.ensure_future(robot.move_joints(goal, 2.0))

            async def moving() -> bool:
                return abs(emu.q[0] - HOME[0]) > math.radians(0.5)

            await until(moving, "the arm moving")
            await inject(emu, fault="estop", on=True)
            with pytest.raises(DriverUnavailable):
                await move  # the controller stopped short of the goal
            stopped = emu.q.copy()
            assert abs(stopped[0] - goal[0]) > math.radians(1.0)
            await asyncio.sleep(0.3)
            np.testing.assert_array_equal(emu.q, stopped)  # category 0: it stopped there
            with pytest.raises(DriverUnavailable, match="cannot move now: its emergency stop"):
                await robot.move_joints(goal, 0.5)
            assert "emergency stop engaged" in (await robot.state()).faults
            status, payload = await asyncio.to_thread(
                _http, emu.url() + "/emulator/fault", {"fault": "motors-off", "on": False}
            )
            assert status == 400 and "e-stop is engaged" in payload["error"]
            np.testing.assert_array_equal(emu.q, stopped)

    run(body())


def test_a_stalled_joint_does_not_move_while_the_others_do() -> None:
    async def body() -> None:
        async with sm_cell() as (emu, robot):
            faults = await inject(emu, fault="stall-joint", joint=2, on=True)
            assert faults["stalled_joints"] == [2]
            start = (await robot.state()).q
            goal = start + np.radians([5.0, 5.0, 5.0, 5.0, 5.0, 5.0])
            with pytest.raises(DriverUnavailable, match="short of the goal"):
                await robot.move_joints(goal, 0.3)
            got = (await robot.state()).q
            assert got[1] == pytest.approx(start[1], abs=1e-9)  # J2 never moved
            others = [0, 2, 3, 4, 5]
            np.testing.assert_allclose(got[others], goal[others], atol=math.radians(0.01))
            # released, it catches up with its command within its speed limit
            await inject(emu, fault="stall-joint", joint=2, on=False)

            async def arrived() -> bool:
                return abs((await robot.state()).q[1] - goal[1]) < math.radians(0.01)

            await until(arrived, "J2 catching up")
            assert (await asyncio.to_thread(_http, emu.url() + "/emulator/faults"))[1][
                "stalled_joints"
            ] == []

    run(body())


def test_a_lagging_joint_follows_its_command_late() -> None:
    async def body() -> None:
        async with sm_cell() as (emu, robot):
            faults = await inject(emu, fault="lag-joint", joint=1, ms=3000, on=True)
            assert faults["lag_ms"] == {"1": 3000.0}
            start = emu.q.copy()
            goal = start + np.radians([4.0, 0, 4.0, 0, 0, 0])
            # the trajectory a client downloads: where the arm is, then the goal
            emu.execute(
                [
                    sm.JointTrajPt(0, tuple(to_controller(start, False)), 0.0, 0.0),
                    sm.JointTrajPt(1, tuple(to_controller(goal, False)), 0.0, 0.2),
                ]
            )
            while emu.in_motion:  # the commanded move ends: J3 is there, J1 is not yet
                await asyncio.sleep(0.002)
            here = emu.q.copy()
            assert here[2] == pytest.approx(goal[2], abs=1e-9)
            assert abs(here[0] - goal[0]) > math.radians(1.0)

            async def arrived() -> bool:
                return abs((await robot.state()).q[0] - goal[0]) < math.radians(0.01)

            await until(arrived, "J1 arriving late")

    run(body())


# --- the HTTP endpoint and the command line ----------------------------------------------------


def test_the_fault_endpoint_refuses_what_it_cannot_do() -> None:
    async def body() -> None:
        emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=0)
        await emu.start()
        try:
            url = emu.url() + "/emulator/fault"
            for bad, says in (
                ({"fault": "gravity"}, "unknown fault 'gravity'"),
                ({"fault": "stall-joint", "joint": 7}, "joint 1..6"),
                ({"fault": "stall-joint", "joint": True}, "joint number"),
                ({"fault": "lag-joint", "joint": 1, "ms": -5}, "lag in (0, 5]"),
                ({"fault": "estop", "on": "yes"}, '"on" is true or false'),
                ({"on": True}, "JSON object"),
            ):
                status, payload = await asyncio.to_thread(_http, url, bad)
                assert status == 400 and says in payload["error"], (bad, payload)
            status, payload = await asyncio.to_thread(_http, emu.url() + "/emulator/faults")
            assert status == 200
            assert payload == {
                "estop": False,
                "motors_off": False,
                "manual": False,
                "controller_error": None,
                "stalled_joints": [],
                "lag_ms": {},
                "drop_after": None,
                "delay_ms": 0.0,
                "corrupt_every": None,
                "stall_state": False,
            }
            # RWS shows the mode and the e-stop as a real controller's panel does
            await inject(emu, fault="manual", on=True)
            await inject(emu, fault="estop", on=True)
            _, mode = await asyncio.to_thread(_http, emu.url() + "/rw/panel/opmode")
            _, ctrl = await asyncio.to_thread(_http, emu.url() + "/rw/panel/ctrlstate")
            assert mode["_embedded"]["_state"][0]["opmode"] == "MANR"
            assert ctrl["_embedded"]["_state"][0]["ctrlstate"] == "emergencystop"
        finally:
            await emu.close()

    run(body())


def test_fault_flags_parse() -> None:
    assert parse_fault("estop") == ("estop", None, None)
    assert parse_fault("stall-joint=3") == ("stall-joint", 3, None)
    assert parse_fault("lag-joint=2:150") == ("lag-joint", 2, 0.15)
    assert parse_fault("controller-error=50204") == ("controller-error", None, 50204.0)
    assert parse_fault("controller-error") == ("controller-error", None, None)
    for bad in ("stall-joint=x", "lag-joint=2", "manual=1", "nope"):
        with pytest.raises(FaultError):
            parse_fault(bad)


def _free_tcp_ports(n: int) -> list[int]:
    ports = []
    for _ in range(n):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    return ports


def test_cell_emulate_abb_starts_with_the_faults_its_flags_name() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    bad = subprocess.run(
        [sys.executable, "-m", "tools.cli", "emulate-abb", "--fault", "stall-joint=9"],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "joint 1..6" in bad.stderr
    ports = _free_tcp_ports(3)
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate-abb", "--motion-port", str(ports[0]),
         "--state-port", str(ports[1]), "--rws-port", str(ports[2]), "--egm-sensor", "off",
         "--fault", "manual", "--fault", "stall-joint=3", "--fault", "lag-joint=1:250"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        assert f"motion {ports[0]}" in proc.stdout.readline()
        status, faults = _http(f"http://127.0.0.1:{ports[2]}/emulator/faults")
        assert status == 200
        assert faults["manual"] and faults["stalled_joints"] == [3]
        assert faults["lag_ms"] == {"1": 250.0}

        async def body() -> None:
            cfg = AbbRobotConfig(motion_port=ports[0], state_port=ports[1])
            robot = AbbRobot(cfg, time_origin=time.monotonic())
            await robot.connect()
            try:

                async def manual() -> bool:
                    return bool((await robot.state()).controller.manual)

                await until(manual, "manual mode")
            finally:
                await robot.close()

        run(body())
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err


# --- EGM feedback -----------------------------------------------------------------------------


@asynccontextmanager
async def egm_cell() -> AsyncIterator[tuple[AbbControllerEmulator, EgmDriver]]:
    """The emulated controller's arm under EGM, read by the abb-egm driver (link in a
    thread: the test's own process)."""
    emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=0)
    await emu.start()
    cfg = EgmRobotConfig.model_validate(
        {
            "host": "127.0.0.1",
            "egm_port": 0,
            "bind_host": "127.0.0.1",
            "timeout_ms": 500.0,
            "connect_timeout_s": 5.0,
            "link": "thread",
        }
    )
    driver = EgmDriver(cfg)
    port = driver.listen()
    robot = EgmRobotEmulator(
        ("127.0.0.1", port), AttributeArm(emu, emu.params.max_speed), comm_timeout_s=2.0
    )
    robot.start()
    try:
        await driver.connect()
        yield emu, driver
    finally:
        await driver.close()
        robot.close()
        await emu.close()


def test_egm_feedback_reflects_the_motors_and_the_rapid_execution() -> None:
    async def body() -> None:
        async with egm_cell() as (emu, driver):

            async def ctl() -> ControllerStatus:
                return (await driver.state()).controller

            async def shows(pred: Callable[[ControllerStatus], bool], what: str) -> None:
                async def cond() -> bool:
                    return pred(await ctl())

                await until(cond, what)

            c = await ctl()
            assert c.source == "EGM" and c.e_stopped is None and c.manual is None
            assert (c.motors_on, c.rapid_running, c.mci_state, c.motion_possible) == (
                True,
                True,
                "running",
                True,
            )
            await inject(emu, fault="estop", on=True)
            await shows(lambda c: c.motors_on is False, "the motors off")
            c = await ctl()
            assert (c.rapid_running, c.mci_state, c.motion_possible) == (False, "stopped", False)
            assert {ControllerFault.MOTORS_OFF, ControllerFault.RAPID_STOPPED} <= set(c.faults)
            await inject(emu, fault="estop", on=False)
            await inject(emu, fault="motors-off", on=False)
            await shows(lambda c: bool(c.rapid_running and c.motors_on), "RAPID running again")
            await inject(emu, fault="controller-error", on=True)
            await shows(lambda c: c.mci_state == "error", "the interface in error")
            assert "RAPID program stopped" in (await driver.state()).faults

    run(body())


def test_under_egm_a_stalled_joint_does_not_move_while_the_others_do() -> None:
    async def body() -> None:
        async with egm_cell() as (emu, driver):
            await inject(emu, fault="stall-joint", joint=4, on=True)
            start = (await driver.state()).q
            goal = start + np.radians([3.0, 3.0, 3.0, 3.0, 3.0, 3.0])
            task = asyncio.ensure_future(driver.move_joints(goal, 0.2))
            others = [0, 1, 2, 4, 5]

            async def others_there() -> bool:
                q = (await driver.state()).q
                return bool(np.all(np.abs(q[others] - goal[others]) < math.radians(0.05)))

            await until(others_there, "the other joints at the goal")
            assert (await driver.state()).q[3] == pytest.approx(start[3], abs=1e-6)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

    run(body())
