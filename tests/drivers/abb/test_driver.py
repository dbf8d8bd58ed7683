"""The ABB driver against the controller emulator, over real loopback sockets."""

from __future__ import annotations

import asyncio
import socket
import struct
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any, TypeVar

import numpy as np
import pytest

from cell.core.errors import DriverUnavailable, LimitViolation, LinkLost
from drivers.abb import simple_message as sm
from drivers.abb.config import AbbRobotConfig
from drivers.abb.driver import AbbRobot
from drivers.abb.emulator import AbbControllerEmulator
from drivers.sim.model import IRB2000

pytestmark = pytest.mark.serial  # the emulated IRC5 over loopback sockets, with timeouts

T = TypeVar("T")
HOME = IRB2000.home


def run(coro: Awaitable[T]) -> T:
    return asyncio.run(asyncio.wait_for(coro, 20.0))  # type: ignore[arg-type]


@asynccontextmanager
async def cell(
    emu_kw: dict[str, Any] | None = None, **robot_kw: Any
) -> AsyncIterator[tuple[AbbControllerEmulator, AbbRobot]]:
    emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=0, **(emu_kw or {}))
    await emu.start()
    kw: dict[str, Any] = {
        "motion_port": emu.motion_port,
        "state_port": emu.state_port,
        "reconnect": {"initial_s": 0.05, "max_s": 0.2},
        "rws": {"url": emu.url(), "gripper_signal": "DO_GRIPPER"},
        **robot_kw,
    }
    robot = AbbRobot(AbbRobotConfig(**kw), time_origin=time.monotonic())
    try:
        await robot.connect()
        yield emu, robot
    finally:
        await robot.close()
        await emu.close()


async def until(cond: Callable[[], bool], timeout: float = 3.0) -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < t_end, "condition not met in time"
        await asyncio.sleep(0.01)


def test_a_move_downloads_current_position_then_goal_and_arrives() -> None:
    async def body() -> None:
        async with cell() as (emu, robot):
            js = await robot.state()
            np.testing.assert_allclose(js.q, HOME, atol=1e-6)
            goal = HOME + np.radians([5.0, -3.0, 2.0, 0.0, 4.0, 10.0])
            t0 = time.monotonic()
            await robot.move_joints(goal, 0.4)
            assert time.monotonic() - t0 >= 0.4
            np.testing.assert_allclose(emu.q, goal, atol=1e-6)
            np.testing.assert_allclose((await robot.state()).q, goal, atol=1e-5)
            (traj,) = emu.stats.executed
            assert len(traj) == 2
            np.testing.assert_allclose(traj[0], HOME, atol=1e-6)  # the current position
            assert emu.stats.points_executed == 1  # the first point is skipped: it is there
            assert not (await robot.state()).moving

    run(body())


def test_moves_respect_the_arm_speed_limits() -> None:
    async def body() -> None:
        async with cell() as (_emu, robot):
            goal = HOME + np.radians([60.0, 0, 0, 0, 0, 0])
            t0 = time.monotonic()
            await robot.move_joints(goal, 0.0)
            # 60° at 150°/s on a smooth profile whose peak is 1.5x its mean: 0.6 s
            assert time.monotonic() - t0 >= 0.6
            with pytest.raises(LimitViolation, match="J2"):
                await robot.move_joints(HOME + np.radians([0, 120.0, 0, 0, 0, 0]), 1.0)

    run(body())


def test_long_paths_are_cut_at_max_points_and_the_buffer_cap_is_enforced() -> None:
    async def body() -> None:
        async with cell(max_points=4) as (emu, robot):
            path = [(HOME + np.radians([2.0 * k, 0, 0, 0, 0, 0]), 0.05) for k in range(1, 8)]
            await robot.follow(path)
            assert [len(t) for t in emu.stats.executed] == [4, 4, 2]
            np.testing.assert_allclose(emu.q, path[-1][0], atol=1e-6)
            # each trajectory starts where the last one ended
            np.testing.assert_allclose(emu.stats.executed[1][0], emu.stats.executed[0][-1])
        async with cell({"max_points": 3}, max_points=5) as (emu, robot):
            # the RAPID server drops points past its buffer and still answers SUCCESS
            path = [(HOME + np.radians([1.0 * k, 0, 0, 0, 0, 0]), 0.05) for k in range(1, 5)]
            with pytest.raises(DriverUnavailable, match="short of the goal"):
                await robot.follow(path)
            assert emu.stats.dropped_points == 2 and [len(t) for t in emu.stats.executed] == [3]

    run(body())


def _frame(msg_type: int, comm: int, body: bytes) -> bytes:
    return struct.pack("<iiii", 12 + len(body), msg_type, comm, 0) + body


def test_the_server_checks_the_body_and_replies_only_to_requests() -> None:
    async def body() -> None:
        emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=None)
        await emu.start()
        try:
            r, w = await asyncio.open_connection("127.0.0.1", emu.motion_port)
            w.write(_frame(1, 1, b""))  # a TOPIC ping: no reply
            w.write(_frame(11, 2, b"\x00" * 48))  # a 48-byte point: skipped, no reply
            w.write(_frame(10, 2, b"\x00" * 44))  # not a trajectory point: no reply
            w.write(_frame(11, 1, sm.encode_body(sm.JointTrajPt(-4, (0.0,) * 10))))  # TOPIC
            w.write(_frame(11, 2, sm.encode_body(sm.JointTrajPt(-4, (0.0,) * 10))))  # REQUEST
            await w.drain()
            parser = sm.FrameParser()
            got: list[sm.Message] = []
            while not got:
                got += parser.feed(await asyncio.wait_for(r.read(4096), 2.0))
            with pytest.raises(TimeoutError):  # nothing else comes
                await asyncio.wait_for(r.read(4096), 0.2)
            # one reply, the header alone, as the RAPID server sends
            assert got == [
                sm.Message(sm.MsgType.JOINT_TRAJ_PT, sm.CommType.REPLY, sm.ReplyCode.SUCCESS, None)
            ]
            assert emu.stats.stops == 2 and emu.stats.refused == 2
            w.close()
        finally:
            await emu.close()

    run(body())


def test_one_client_at_a_time_and_listening_again_after_a_disconnect() -> None:
    async def body() -> None:
        emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=None)
        await emu.start()
        try:
            r1, w1 = await asyncio.open_connection("127.0.0.1", emu.state_port)
            assert await asyncio.wait_for(r1.read(4096), 1.0)
            r2, w2 = await asyncio.open_connection("127.0.0.1", emu.state_port)
            with pytest.raises(TimeoutError):
                await asyncio.wait_for(r2.read(4096), 0.3)  # waits in the backlog
            w1.close()
            assert await asyncio.wait_for(r2.read(4096), 1.0)  # served once the first left
            assert emu.stats.connections["state"] == 2
            w2.close()
        finally:
            await emu.close()

    run(body())


def test_the_state_stream_is_10_hz_and_its_freshness_is_exposed() -> None:
    async def body() -> None:
        async with cell() as (_emu, robot):
            await asyncio.sleep(1.1)
            report = robot.link_report()
            assert report is not None and report["up"]
            assert 8.0 < report["state_rate_hz"] < 12.0
            assert report["state_age_ms"] < 150.0
            assert robot.state_age_s is not None and robot.state_age_s < 0.15

    run(body())


def test_j2_j3_coupling_on_the_wire() -> None:
    async def body() -> None:
        async with cell({"j23_coupled": True}, j23_coupled=True) as (emu, robot):
            goal = HOME + np.radians([0, 5.0, -4.0, 0, 0, 0])
            await robot.move_joints(goal, 0.2)
            np.testing.assert_allclose(emu.q, goal, atol=1e-6)
            wire = emu.stats.executed[-1][-1]
            assert wire[2] == pytest.approx(goal[1] + goal[2], abs=1e-6)
            np.testing.assert_allclose((await robot.state()).q, goal, atol=1e-5)

    run(body())


def test_stream_sends_short_trajectories_the_arm_follows() -> None:
    async def body() -> None:
        async with cell(stream_rate_hz=20.0) as (emu, robot):
            for k in range(1, 21):  # a 10°/s ramp on J1 for 1 s, at 20 Hz
                await robot.stream(HOME + np.radians([0.5 * k, 0, 0, 0, 0, 0]))
                await asyncio.sleep(0.05)
            goal = HOME + np.radians([10.0, 0, 0, 0, 0, 0])
            await until(lambda: abs(emu.q[0] - goal[0]) < 1e-4, 1.0)
            assert robot.counters["stream_updates"] >= 15
            assert emu.stats.trajectories == robot.counters["stream_updates"]
            await robot.stop()
            assert emu.stats.stops == 1

    run(body())


def test_the_gripper_is_a_digital_output_set_through_rws() -> None:
    async def body() -> None:
        async with cell() as (emu, robot):
            res = await robot.set_gripper(True)
            assert res.closed and res.holding is None
            assert emu.signals["DO_GRIPPER"] == 1
            assert (await robot.state()).gripper_closed
            await robot.set_gripper(False)
            assert emu.signals["DO_GRIPPER"] == 0
        async with cell(rws={"url": "http://127.0.0.1:1", "gripper_signal": "NOPE"}) as (_, r):
            with pytest.raises(DriverUnavailable, match="NOPE"):
                await r.set_gripper(True)

    run(body())


def test_a_disconnect_mid_move_is_a_lost_link_and_nothing_is_sent_twice() -> None:
    async def body() -> None:
        async with cell() as (emu, robot):
            goal = HOME + np.radians([10.0, 0, 0, 0, 0, 0])
            move = asyncio.ensure_future(robot.move_joints(goal, 0.8))
            await until(lambda: emu.in_motion)
            emu.drop_connections()
            with pytest.raises(LinkLost):
                await move
            assert not robot.link_up
            assert "link lost" in (await robot.state()).faults[0]
            await until(lambda: robot.link_up, 2.0)  # reconnected by itself
            await until(lambda: not emu.in_motion, 2.0)
            np.testing.assert_allclose(emu.q, goal, atol=1e-6)  # the controller finished it
            assert emu.stats.trajectories == 1  # and it was not downloaded again
            report = robot.link_report()
            assert report is not None and report["reconnects"] == 1
            await robot.move_joints(HOME, 0.2)
            assert emu.stats.trajectories == 2

    run(body())


def test_a_drop_in_the_middle_of_a_download_executes_nothing() -> None:
    async def body() -> None:
        async with cell() as (emu, robot):
            emu.faults.drop_after = 1  # the START point is read, then the link drops
            with pytest.raises(LinkLost):
                await robot.move_joints(HOME + np.radians([5.0, 0, 0, 0, 0, 0]), 0.2)
            emu.faults.drop_after = None
            await until(lambda: robot.link_up, 2.0)
            await asyncio.sleep(0.3)
            assert emu.stats.trajectories == 0
            np.testing.assert_allclose(emu.q, HOME)

    run(body())


def test_a_stalled_state_stream_and_corrupt_bytes_lose_the_link_then_it_comes_back() -> None:
    async def body() -> None:
        async with cell(state_timeout_s=0.3) as (emu, robot):
            emu.faults.stall_state = True
            await until(lambda: not robot.link_up, 1.0)
            assert "no joint state" in str(robot.link_report())
            with pytest.raises(LinkLost):
                await robot.stream(HOME)
            emu.faults.stall_state = False
            await until(lambda: robot.link_up, 2.0)
            emu.faults.corrupt_every = 3
            await until(lambda: not robot.link_up, 2.0)
            emu.faults.corrupt_every = None
            await until(lambda: robot.link_up, 3.0)
            await robot.move_joints(HOME + np.radians([1.0, 0, 0, 0, 0, 0]), 0.1)

    run(body())


def test_delay_and_power_off() -> None:
    async def body() -> None:
        async with cell() as (emu, robot):
            assert robot._client is not None
            emu.faults.delay_s = 0.05
            rtt = await robot._io.run(robot._client.ping())  # type: ignore[union-attr]
            assert rtt >= 0.05
            emu.faults.delay_s = 0.0
            emu.power_off()
            await asyncio.sleep(0.25)
            with pytest.raises(DriverUnavailable, match="cannot move now"):
                await robot.move_joints(HOME, 0.1)
            emu.power_on()
            await asyncio.sleep(0.25)
            await robot.move_joints(HOME + np.radians([1.0, 0, 0, 0, 0, 0]), 0.1)

    run(body())


def test_an_unreachable_controller_is_driver_unavailable() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens there once closed

    async def body() -> None:
        robot = AbbRobot(
            AbbRobotConfig(motion_port=port, state_port=port + 1, connect_timeout_s=0.5)
        )
        with pytest.raises(DriverUnavailable, match="cannot be reached"):
            await robot.connect()
        assert not robot.link_up
        await robot.close()

    run(body())
