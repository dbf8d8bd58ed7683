"""The EGM backend and the EGM robot emulator, over real loopback UDP.

The link runs in its own process by default; tests of what its loop does with the
references use the in-process ``link: thread`` (the same loop, a second less to start),
and the process link is tried for reading, moving, silence, resumption and its death.

The driver is tested against the emulator, the emulator against abb-robot-client's own
EGM client (code nobody here wrote), and both against raw sockets where a test needs to
control exactly what is on the wire.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import socket
import time
from collections.abc import AsyncIterator, Awaitable
from contextlib import asynccontextmanager
from typing import TypeVar

import numpy as np
import pytest
from abb_robot_client.egm import EGM

from cell.core.errors import ConfigError, DriverUnavailable, LimitViolation
from drivers.abb.egm import (
    RobotMessage,
    SensorMessage,
    decode_robot,
    decode_sensor,
    encode_robot,
    encode_sensor,
)
from drivers.abb.egm_config import EgmRobotConfig
from drivers.abb.egm_driver import EgmDriver
from drivers.abb.egm_emulator import AttributeArm, EgmRobotEmulator, EmulatedArm
from drivers.abb.egm_link import EgmLink, EgmLinkProcess
from drivers.sim.model import IRB2000

pytestmark = pytest.mark.serial  # EGM's UDP link: rates and timeouts on the wall clock

T = TypeVar("T")


def run(coro: Awaitable[T]) -> T:
    async def main() -> T:
        return await asyncio.wait_for(coro, 20.0)

    return asyncio.run(main())


def _config(**kw: object) -> EgmRobotConfig:
    base: dict[str, object] = {
        "host": "127.0.0.1",
        "egm_port": 0,
        "bind_host": "127.0.0.1",
        "timeout_ms": 200.0,  # roomy: the test machine is shared and busy
        "connect_timeout_s": 2.0,
    }
    return EgmRobotConfig.model_validate({**base, **kw})


@asynccontextmanager
async def _cell(
    arm: EmulatedArm | AttributeArm | None = None, comm_timeout_s: float = 1.0, **kw: object
) -> AsyncIterator[tuple[EgmDriver, EgmRobotEmulator]]:
    """A connected driver and the emulated robot that drives it."""
    driver = EgmDriver(_config(**kw))
    port = driver.listen()
    # at SCHED_FIFO where allowed, as a controller is real-time: the test host is busy
    robot = EgmRobotEmulator(
        ("127.0.0.1", port), arm, comm_timeout_s=comm_timeout_s, fifo_priority=70
    )
    robot.start()
    try:
        await driver.connect()
        yield driver, robot
    finally:
        await driver.close()
        robot.close()


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(1.0)
    return s


# --- the backend against the emulated robot ------------------------------------------------


@pytest.mark.parametrize("link", ["process", "thread"])
def test_the_driver_reads_the_robot_and_moves_it(link: str) -> None:
    async def scenario() -> None:
        async with _cell(link=link) as (driver, robot):
            js = await driver.state()
            np.testing.assert_allclose(js.q, IRB2000.home, atol=1e-9)
            assert js.faults == ()
            # on the cell clock (time_origin 0: monotonic), and fresh (loosely: a busy host)
            assert 0.0 <= time.monotonic() - js.t < 1.0
            assert driver.feedback_age_s() < 1.0
            age = driver.state_age_s
            assert age is not None and age < 1.0
            latest = await asyncio.to_thread(driver.latest_joints)  # from another thread
            assert latest is not None
            np.testing.assert_allclose(latest, IRB2000.home, atol=1e-9)
            target = IRB2000.home + np.radians([5.0, -3.0, 2.0, 10.0, -4.0, 20.0])
            t0 = time.monotonic()
            await driver.move_joints(target, 0.3)
            assert time.monotonic() - t0 >= 0.3
            np.testing.assert_allclose(robot.arm.position(), target, atol=math.radians(0.05))
            np.testing.assert_allclose((await driver.state()).q, target, atol=math.radians(0.05))
            # every robot message was answered with a fresh seqno, or drained as stale when
            # a newer one had queued behind it (the robot may stop before the last reply)
            robot.stop()
            await asyncio.sleep(0.03)
            counts = driver.link.stats
            assert robot.stats.stale_seqno == 0 and robot.stats.bad == 0
            assert counts.replies + counts.drained == robot.stats.cycles
            assert counts.replies - 1 <= robot.stats.replies <= counts.replies

    run(scenario())


def test_stream_ramps_the_reference_within_the_speed_limits() -> None:
    async def scenario() -> None:
        async with _cell(link="thread") as (driver, robot):
            q = IRB2000.home.copy()
            for _ in range(20):  # a 50 Hz servo loop nudging J1 and J6
                q[0] += math.radians(0.1)
                q[5] -= math.radians(0.2)
                await driver.stream(q)
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.06)
            np.testing.assert_allclose(robot.arm.position(), q, atol=1e-6)
            # a far set-point is approached at the speed limit, not in one jump
            far = q.copy()
            far[0] += math.radians(60.0)
            t0 = time.monotonic()
            await driver.stream(far)
            await asyncio.sleep(0.04)
            moved = robot.arm.position()[0] - q[0]
            bound = IRB2000.max_speed[0] * (time.monotonic() - t0 + 0.012)
            assert 0.0 < moved <= bound
            assert (await driver.state()).moving

    run(scenario())


def test_targets_outside_the_limits_are_refused_before_any_motion() -> None:
    async def scenario() -> None:
        async with _cell(link="thread") as (driver, robot):
            bad = IRB2000.home.copy()
            bad[1] = math.radians(150.0)
            with pytest.raises(LimitViolation, match="J2"):
                await driver.move_joints(bad, 1.0)
            with pytest.raises(LimitViolation):
                await driver.stream(bad)
            await asyncio.sleep(0.05)
            np.testing.assert_allclose(robot.arm.position(), IRB2000.home, atol=1e-12)
            with pytest.raises(ConfigError, match="no gripper"):
                await driver.set_gripper(True)

    run(scenario())


def test_stream_and_stop_supersede_a_move() -> None:
    async def scenario() -> None:
        async with _cell(link="thread") as (driver, robot):
            target = IRB2000.home + np.radians([30.0, 0, 0, 0, 0, 0])
            move = asyncio.create_task(driver.move_joints(target, 2.0))
            await asyncio.sleep(0.3)
            await driver.stop()
            await asyncio.wait_for(move, 0.5)  # returns at once, superseded
            await asyncio.sleep(0.1)
            held = robot.arm.position()
            assert 0.0 < held[0] - IRB2000.home[0] < math.radians(30.0)
            await asyncio.sleep(0.1)
            np.testing.assert_allclose(robot.arm.position(), held, atol=1e-9)

    run(scenario())


def test_a_silent_robot_is_a_fault_and_a_resumed_one_restarts_where_it_is() -> None:
    async def scenario() -> None:
        arm = EmulatedArm()
        async with _cell(arm) as (driver, robot):
            robot.stop()  # the robot goes quiet
            await asyncio.sleep(0.3)
            with pytest.raises(DriverUnavailable, match="no EGM message for"):
                await driver.stream(IRB2000.home)
            with pytest.raises(DriverUnavailable):
                await driver.move_joints(IRB2000.home, 1.0)
            js = await driver.state()
            assert any("EGM silent" in f for f in js.faults)
            assert driver.link.stats.timeouts == 1
            # meanwhile the arm was moved by other means; EGM is started again
            moved = IRB2000.home + np.radians([8.0, 0, 0, 0, 0, 0])
            arm.set_position(moved)
            robot.start()
            await asyncio.sleep(0.1)
            assert (await driver.state()).faults == ()
            ref = robot.reference()
            assert ref is not None
            np.testing.assert_allclose(ref, moved, atol=1e-9)  # no jump to a stale reference
            np.testing.assert_allclose(arm.position(), moved, atol=1e-9)

    run(scenario())


def test_a_dead_link_process_is_a_fault() -> None:
    async def scenario() -> None:
        async with _cell() as (driver, _robot):
            link = driver.link
            assert isinstance(link, EgmLinkProcess) and link.running
            link._proc.kill()
            link._proc.join(2.0)
            with pytest.raises(DriverUnavailable, match="link's process has exited"):
                await driver.stream(IRB2000.home)

    run(scenario())


def test_connect_fails_clearly_without_the_robot_or_from_another_host() -> None:
    async def scenario() -> None:
        lonely = EgmDriver(_config(connect_timeout_s=0.2))
        with pytest.raises(DriverUnavailable, match="EGMRunJoint"):
            await lonely.connect()
        # the controller is 127.0.0.1; a "robot" on 127.0.0.2 is ignored and counted
        driver = EgmDriver(_config(connect_timeout_s=0.3))
        port = driver.listen()
        stranger = EgmRobotEmulator(("127.0.0.1", port), bind=("127.0.0.2", 0))
        stranger.start()
        try:
            with pytest.raises(DriverUnavailable, match=r"no EGM message from 127\.0\.0\.1"):
                await driver.connect()
        finally:
            stranger.close()
            await driver.close()

    run(scenario())


def test_the_socket_is_drained_and_only_the_newest_message_answered() -> None:
    link = EgmLink(("127.0.0.1", 0), None, IRB2000.max_speed, 0.1)
    robot = _udp()
    try:
        link.bind_socket()
        # five cycles queue up while nobody reads (the thread was late)
        for k in range(5):
            q = np.radians([k, 0.0, 0.0, 0.0, 0.0, 0.0])
            robot.sendto(encode_robot(RobotMessage(seqno=k, tm_ms=4 * k, q=q)), link.bind)
        time.sleep(0.02)
        link.start()
        reply = decode_sensor(robot.recvfrom(2048)[0])
        np.testing.assert_allclose(reply.q, np.radians([4.0, 0, 0, 0, 0, 0]))  # the newest
        robot.settimeout(0.1)
        with pytest.raises(TimeoutError):
            robot.recvfrom(2048)  # one reply for the burst
        assert link.stats.drained == 4 and link.stats.replies == 1
        # a datagram that is no EgmRobot is counted, not answered; the next one is
        robot.sendto(b"\x00\xff garbage", link.bind)
        with pytest.raises(TimeoutError):
            robot.recvfrom(2048)
        robot.sendto(encode_robot(RobotMessage(seqno=5, tm_ms=20, q=np.zeros(6))), link.bind)
        robot.settimeout(1.0)
        second = decode_sensor(robot.recvfrom(2048)[0])
        assert second.seqno == reply.seqno + 1
        assert link.stats.bad == 1
    finally:
        link.close()
        robot.close()


def test_a_parallel_linkage_controller_reports_j3_against_the_ground() -> None:
    async def scenario() -> None:
        arm = EmulatedArm(q0=np.radians([0.0, 10.0, 40.0, 0.0, 0.0, 0.0]))
        async with _cell(arm, j23_coupled=True, link="thread") as (driver, robot):
            js = await driver.state()
            np.testing.assert_allclose(np.degrees(js.q), [0, 10, 30, 0, 0, 0], atol=1e-9)
            await driver.move_joints(np.radians([0.0, 20.0, 30.0, 0.0, 0.0, 0.0]), 0.1)
            np.testing.assert_allclose(
                np.degrees(robot.arm.position()), [0, 20, 50, 0, 0, 0], atol=0.05
            )

    run(scenario())


class _Controller:
    """Another emulator's shared controller state, as the simple_message emulator keeps it."""

    def __init__(self) -> None:
        self.q = IRB2000.home.copy()
        self.drives_powered = True


def test_egm_moves_joints_that_another_emulator_owns() -> None:
    async def scenario() -> None:
        ctl = _Controller()
        async with _cell(AttributeArm(ctl), link="thread") as (driver, _robot):
            target = IRB2000.home + np.radians([0.0, 4.0, -3.0, 0.0, 0.0, 0.0])
            await driver.move_joints(target, 0.1)
            np.testing.assert_allclose(ctl.q, target, atol=math.radians(0.05))
            ctl.drives_powered = False  # the drives go off: the arm holds, the driver says so
            await driver.stream(IRB2000.home)
            await asyncio.sleep(0.05)
            np.testing.assert_allclose(ctl.q, target, atol=math.radians(0.05))
            assert "motors off" in (await driver.state()).faults

    run(scenario())


# --- the emulated robot ---------------------------------------------------------------------


def test_the_emulator_stops_with_a_communication_timeout_when_replies_stop() -> None:
    async def scenario() -> None:
        async with _cell(comm_timeout_s=0.15) as (driver, robot):
            await driver.close()  # the sensor stops answering
            assert robot.wait_stopped(2.0)
            assert not robot.running
            # The limit is measured from the last reply, which came before close():
            # the error names the silence, never less than the limit.
            assert robot.error is not None and "communication timeout" in robot.error
            assert "(limit 150 ms)" in robot.error
            assert robot.stats.missed > 0 and robot.stats.replies < robot.stats.cycles

    run(scenario())


def test_the_emulator_sends_every_4_ms_and_goes_quiet_after_its_timeout() -> None:
    sensor = _udp()
    robot = EgmRobotEmulator(sensor.getsockname(), comm_timeout_s=0.2, fifo_priority=70)
    try:
        robot.start()
        t_first = 0.0
        seqnos = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.1:
            data, addr = sensor.recvfrom(2048)
            t_first = t_first or time.monotonic()
            seqnos.append(decode_robot(data).seqno)
        span = time.monotonic() - t_first
        # the seqno counts 4 ms cycles on the robot's clock: never faster than that, and
        # (loosely, on a busy host) not far slower
        cycles = seqnos[-1] - seqnos[0]
        assert span / 0.004 * 0.5 - 5 <= cycles <= span / 0.004 + 5
        assert all(b > a for a, b in itertools.pairwise(seqnos))
        # a reply that repeats its seqno is counted as stale
        for _ in range(2):
            reply = SensorMessage(seqno=9, tm_ms=0, q=IRB2000.home)
            sensor.sendto(encode_sensor(reply), addr)
        assert robot.wait_stopped(2.0)
        assert robot.stats.stale_seqno == 1
        sensor.settimeout(0.05)
        while True:  # what was in flight when it stopped
            try:
                sensor.recvfrom(2048)
            except TimeoutError:
                break
        sensor.settimeout(0.1)
        with pytest.raises(TimeoutError):
            sensor.recvfrom(2048)  # nothing more once stopped
    finally:
        robot.close()
        sensor.close()


def test_the_emulator_works_with_abb_robot_client_as_its_peer() -> None:
    """abb-robot-client's EGM class, written by others, drives the emulated robot."""
    egm = EGM(port=0)
    port = egm.socket.getsockname()[1]
    robot = EgmRobotEmulator(("127.0.0.1", port), comm_timeout_s=1.0, fifo_priority=70)
    try:
        robot.start()
        ok, state = egm.receive_from_robot(timeout=1.0)
        assert ok and state.rapid_running and state.motors_on
        np.testing.assert_allclose(state.joint_angles, IRB2000.home_deg, atol=1e-9)
        target = np.array(IRB2000.home_deg) + np.array([4.0, -2.0, 1.0, 0.0, 3.0, -5.0])
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.4:
            ok, state = egm.receive_from_robot(timeout=0.1)
            if ok:
                assert egm.send_to_robot(target)
        np.testing.assert_allclose(state.joint_angles, target, atol=1e-6)
        np.testing.assert_allclose(state.joint_angles_planned, target, atol=1e-6)
        np.testing.assert_allclose(np.degrees(robot.arm.position()), target, atol=1e-6)
        assert robot.stats.stale_seqno == 0 and robot.stats.bad == 0
        assert robot.stats.replies >= 50
    finally:
        robot.close()
        egm.close()
