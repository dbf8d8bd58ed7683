"""The motion loop: supervision (following error, the controller's own state), its timing
(missed periods skipped, lateness), and the joint trajectory controller.

The pure supervisor is property-tested. The loop runs here on a clock of the test's that
it can pause (SIGSTOP-like), against a kinematic arm that takes each set-point at once and
logs it: the loop's behaviour, not an arm's, is what is under test. The stalled joint is
shown on the emulated IRC5 over real sockets, under EGM.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.core.errors import EmergencyStop, FollowingError, MotorsOff, Overrun
from cell.core.safety import HaltLatch, SafetyLimits
from cell.core.types import ControllerStatus, FloatArray, JointState
from cell.runtime.clock import Clock
from cell.runtime.loopstats import LoopStats
from cell.runtime.motion_loop import (
    FollowingBounds,
    FollowingSupervisor,
    JointTrajectoryController,
    MotionContext,
    MotionLoop,
    controller_fault,
    min_jerk,
    min_jerk_duration,
)
from drivers.base import DriverCapabilities, GripperResult, RobotDriver

H = 0.02
SPEED = np.full(6, math.radians(30.0))
BOUNDS = FollowingBounds.derive(SPEED, H, 0.02, math.radians(1.0), math.radians(0.01), 0.3)


# --- the supervisor, pure ---------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    amplitude=st.floats(0.0, math.radians(20.0)),
    period_s=st.floats(0.3, 5.0),
    lag_ticks=st.integers(0, 2),
)
def test_an_arm_that_follows_within_its_latency_never_trips(
    amplitude: float, period_s: float, lag_ticks: int
) -> None:
    # A set-point moving within the speed limit; the arm reads it lag_ticks ticks late
    # (the latency the bound allows is 20 ms + h: one tick of reading lag, one of latency).
    sup = FollowingSupervisor(BOUNDS)
    w = 2 * math.pi / period_s
    amp = min(amplitude, 0.95 * SPEED[0] / w)  # the set-point's speed within the limit
    cmd = [np.full(6, amp * math.sin(w * k * H)) for k in range(400)]
    for k in range(lag_ticks, 400):
        sup.check(cmd[k], cmd[k - lag_ticks])


@settings(max_examples=40, deadline=None)
@given(joint=st.integers(0, 5), speed_frac=st.floats(0.2, 1.0))
def test_a_frozen_joint_trips_within_its_bound_naming_it(joint: int, speed_frac: float) -> None:
    sup = FollowingSupervisor(BOUNDS)
    step = speed_frac * SPEED[joint] * H
    q = np.zeros(6)
    meas = np.zeros(6)
    with pytest.raises(FollowingError) as err:
        for _ in range(1000):
            q = q.copy()
            q[joint] += step
            meas = q.copy()
            meas[joint] = 0.0  # it does not move
            sup.check(q, meas)
    assert err.value.details["joint"] == joint + 1
    # within one tick of the bound (or sooner, by the stall check)
    assert abs(q[joint]) <= BOUNDS.bound[joint] + step + 1e-12


def test_a_joint_that_drifts_off_its_set_point_trips_at_the_bound() -> None:
    sup = FollowingSupervisor(BOUNDS)
    hold = np.zeros(6)
    meas = np.zeros(6)
    with pytest.raises(FollowingError, match=r"joint 3 is .* beyond its following bound"):
        for _ in range(1000):
            meas = meas.copy()
            meas[2] += math.radians(0.05)
            sup.check(hold, meas)
    assert meas[2] > BOUNDS.bound[2]


def test_the_controllers_own_state_is_a_fault() -> None:
    assert controller_fault(ControllerStatus()) is None
    assert controller_fault(ControllerStatus(manual=True, motors_on=True)) is None
    assert isinstance(controller_fault(ControllerStatus(e_stopped=True)), EmergencyStop)
    assert isinstance(controller_fault(ControllerStatus(motors_on=False)), MotorsOff)
    # an e-stop also cuts the drives: it is the e-stop that is reported
    both = controller_fault(ControllerStatus(e_stopped=True, motors_on=False))
    assert isinstance(both, EmergencyStop)


@settings(max_examples=50, deadline=None)
@given(
    dq=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
    floor_s=st.floats(0.0, 0.5),
)
def test_the_min_jerk_path_keeps_the_speed_and_acceleration_limits(
    dq: list[float], floor_s: float
) -> None:
    d = np.asarray(dq)
    accel = np.full(6, math.radians(300.0))
    t = min_jerk_duration(d, SPEED, accel, floor_s)
    assert t >= floor_s
    if t == 0.0:
        return
    s = np.linspace(0.0, 1.0, 2001)
    pos = np.array([min_jerk(x) for x in s])
    v = np.gradient(pos, s * t)
    a = np.gradient(v, s * t)
    assert np.all(np.abs(d)[:, None] * np.abs(v)[None, :] <= SPEED[:, None] * 1.001 + 1e-9)
    assert np.all(np.abs(d)[:, None] * np.abs(a)[None, :] <= accel[:, None] * 1.01 + 1e-6)


# --- the loop on a clock the test controls ----------------------------------------------------


class PausableClock(Clock):
    """Wall-like time the test moves: each sleep advances it to the deadline, plus a pause
    (s) once, as a thread stopped by SIGSTOP would find on waking."""

    virtual = False

    def __init__(self) -> None:
        self.t = 100.0
        self.pause_at: float | None = None
        self.pause_s = 0.0

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)
        if self.pause_at is not None and self.t >= self.pause_at:
            self.t += self.pause_s
            self.pause_at = None
        await asyncio.sleep(0)


class KinematicArm(RobotDriver):
    """An ideal arm: each set-point is where it is at the next read; every command logged
    with the clock's time. ``controller`` is what its controller reports."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.q = np.zeros(6)
        self.log: list[tuple[float, str, FloatArray]] = []
        self.controller = ControllerStatus(source="test arm")

    @property
    def capabilities(self) -> DriverCapabilities:
        return DriverCapabilities(streaming=True, max_rate_hz=250.0)

    @property
    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        return np.full(6, -3.0), np.full(6, 3.0)

    @property
    def max_joint_speed(self) -> FloatArray:
        return np.full(6, 3.0)

    async def connect(self) -> None:
        return None

    async def close(self) -> None:
        return None

    async def state(self) -> JointState:
        return JointState(
            q=self.q.copy(), dq=np.zeros(6), t=self.clock.now(), controller=self.controller
        )

    async def move_joints(self, q: FloatArray, duration: float) -> None:
        raise AssertionError("a streaming arm's moves are streamed by the loop")

    async def stream(self, q: FloatArray) -> None:
        self.q = np.asarray(q, dtype=float).copy()
        self.log.append((self.clock.now(), "stream", self.q.copy()))

    async def stop(self) -> None:
        self.log.append((self.clock.now(), "stop", self.q.copy()))

    async def set_gripper(self, closed: bool) -> GripperResult:
        return GripperResult(closed=closed, holding=None, reason="no gripper")


def _loop(arm: KinematicArm, clock: Clock, **kw: Any) -> tuple[MotionLoop, LoopStats]:
    stats = LoopStats(H)
    limits = SafetyLimits(
        lower=np.full(6, -3.0),
        upper=np.full(6, 3.0),
        margin=0.0,
        max_speed=SPEED,
        max_accel=np.full(6, math.radians(300.0)),
    )
    ctx = MotionContext(
        robot=arm,
        clock=clock,
        limits=limits,
        halt=HaltLatch(),
        stats=stats,
        rate_hz=1.0 / H,
        following=kw.get("following", BOUNDS),
        late_s=0.5 * H,
        overrun_ticks=kw.get("overrun_ticks", 10),
    )
    return MotionLoop(ctx), stats


def _jog(arm: KinematicArm, loop: MotionLoop, deg: float) -> JointTrajectoryController:
    target = np.zeros(6)
    target[0] = math.radians(deg)
    return JointTrajectoryController(arm, target, loop.ctx.limits, speed=SPEED)


def test_a_joint_move_streams_its_path_and_arrives_holding() -> None:
    clock = PausableClock()
    arm = KinematicArm(clock)
    loop, _ = _loop(arm, clock)
    asyncio.run(loop.run(_jog(arm, loop, 10.0)))
    streams = [q for _, kind, q in arm.log if kind == "stream"]
    assert arm.log[-1][1] == "stop"  # the loop's exit holds the robot
    assert streams[-1][0] == pytest.approx(math.radians(10.0), abs=1e-9)
    steps = np.abs(np.diff([q[0] for q in streams]))
    assert steps.max() <= SPEED[0] * H * (1 + 1e-9)  # within the speed limit per tick


def test_a_loop_paused_for_five_periods_skips_them_without_a_burst() -> None:
    clock = PausableClock()
    arm = KinematicArm(clock)
    loop, stats = _loop(arm, clock, overrun_ticks=3)
    clock.pause_at = 100.0 + 10 * H
    clock.pause_s = 5 * H + 0.003
    asyncio.run(loop.run(_jog(arm, loop, 10.0)))
    times = [t for t, kind, _ in arm.log if kind == "stream"]
    gaps = np.diff(times)
    # No burst: the paused periods are not replayed. The tick that woke 3 ms late is
    # followed by the next one on the grid, 3 ms less than a period after it; and one gap
    # is the pause itself.
    assert gaps.min() >= H - 0.003 - 1e-9
    assert gaps.max() >= 5 * H
    assert np.all((np.asarray(times) - 100.0 + 1e-9) % H < 0.003 + 2e-9)  # on the grid
    assert loop.skipped == 5 and stats.overruns >= 5
    assert stats.report()["overruns"] >= 5


def test_ticks_that_start_late_in_a_row_hold_the_robot() -> None:
    class LateClock(PausableClock):
        async def sleep_until(self, t: float) -> None:
            self.t = max(self.t, t) + 0.6 * H  # every tick wakes 0.6 h late
            await asyncio.sleep(0)

    clock = LateClock()
    arm = KinematicArm(clock)
    loop, _ = _loop(arm, clock, overrun_ticks=4)
    with pytest.raises(Overrun, match=r"4 ticks in a row more than 10\.0 ms late"):
        asyncio.run(loop.run(_jog(arm, loop, 10.0)))
    assert arm.log[-1][1] == "stop"


def test_an_estop_mid_move_halts_within_a_tick_with_its_code() -> None:
    clock = PausableClock()
    arm = KinematicArm(clock)
    loop, _ = _loop(arm, clock)

    async def scenario() -> int:
        task = asyncio.ensure_future(loop.run(_jog(arm, loop, 20.0)))
        while len(arm.log) < 10:
            await asyncio.sleep(0)
        arm.controller = ControllerStatus(e_stopped=True, motors_on=False, source="test arm")
        n = len(arm.log)
        with pytest.raises(EmergencyStop):
            await task
        return len(arm.log) - n

    after = asyncio.run(scenario())
    assert after <= 2  # at most the set-point in flight, then the stop
    assert arm.log[-1][1] == "stop"


# --- a stalled joint on the emulated IRC5, under EGM ------------------------------------------


@pytest.mark.serial  # the emulated IRC5 over loopback sockets, on the wall clock
def test_a_stalled_joint_on_the_emulator_trips_following_error_naming_it() -> None:
    from cell.runtime.clock import WallClock
    from tests.drivers.abb.test_controller_faults import egm_cell, inject

    async def scenario() -> tuple[FollowingError, float]:
        async with egm_cell() as (emu, driver):
            await inject(emu, fault="stall-joint", joint=4, on=True)
            clock = WallClock()
            lo, hi = driver.joint_limits
            speed = np.full(6, math.radians(30.0))
            bounds = FollowingBounds.derive(
                speed, 1 / 50, 0.03, math.radians(1.0), math.radians(0.01), 0.3
            )
            ctx = MotionContext(
                robot=driver,
                clock=clock,
                limits=SafetyLimits(
                    lower=lo,
                    upper=hi,
                    margin=0.0,
                    max_speed=speed,
                    max_accel=np.full(6, math.radians(300.0)),
                ),
                halt=HaltLatch(),
                stats=LoopStats(1 / 50),
                rate_hz=50.0,
                following=bounds,
                late_s=1.0,  # a loaded test machine: lateness is not under test here
                overrun_ticks=10_000,
            )
            loop = MotionLoop(ctx)
            start = (await driver.state()).q
            goal = start + np.radians([0.0, 0.0, 0.0, 10.0, 0.0, 0.0])
            ctl = JointTrajectoryController(driver, goal, ctx.limits, speed=speed)
            with pytest.raises(FollowingError) as err:
                await loop.run(ctl)
            return err.value, float(bounds.bound[3])

    err, bound = asyncio.run(asyncio.wait_for(scenario(), 60.0))
    assert err.details["joint"] == 4
    assert "joint 4" in err.message
    if "error_deg" in err.details:  # the bound tripped: within one tick's motion of it
        assert err.details["error_deg"] <= math.degrees(bound) + 30.0 / 50 + 1e-6


# --- the cell's reaction, on the simulated cell (virtual time) --------------------------------


def test_an_estop_mid_move_fails_the_job_enters_estop_and_resets_only_once_released(
    small_db: Any,
) -> None:
    from cell.core.states import State, health_ready
    from cell.runtime.coordinator import CellRuntime
    from tests.cell.runtime.simcell import SMALL_CAMERAS, run, wait_ticks

    async def scenario(rt: CellRuntime) -> None:
        pendant = rt.robot.pendant  # type: ignore[attr-defined]
        job = rt.start_move(target="a", duration_s=2.0)
        await wait_ticks(rt, 10)
        pendant.press_estop()
        rec = await rt.wait_job(job.id)
        assert rec.state == "failed" and rec.error is not None
        assert rec.error["code"] == "ESTOP"
        assert rt.state is State.ESTOP and not health_ready(rt.state)
        status = await rt.status()
        assert "ESTOP" in status.controller_faults
        q0 = (await rt.robot.state()).q.copy()
        with pytest.raises(EmergencyStop):
            rt.start_move(target="a", duration_s=2.0)  # nothing moves until reset
        with pytest.raises(EmergencyStop, match="cannot reset yet"):
            await rt.reset()
        pendant.release_estop()
        with pytest.raises(MotorsOff, match="cannot reset yet"):
            await rt.reset()  # released, but the drives are still off
        pendant.motors(True)
        await rt.reset()
        assert rt.machine.state.value == "idle"  # (mypy narrowed rt.state above)
        assert np.allclose((await rt.robot.state()).q, q0)

    run(scenario, small_db, SMALL_CAMERAS)


def test_manual_mode_refuses_task_jobs_and_slows_every_motion(small_db: Any) -> None:
    from cell.core.errors import ManualMode
    from cell.runtime.coordinator import CellRuntime
    from tests.cell.runtime.simcell import SMALL_CAMERAS, run

    async def scenario(rt: CellRuntime) -> tuple[float, float]:
        pendant = rt.robot.pendant  # type: ignore[attr-defined]
        t0 = rt.clock.now()
        await rt.jog(delta_deg=[15.0, 0, 0, 0, 0, 0])
        auto_s = rt.clock.now() - t0
        pendant.set_manual(True)
        await rt.status()  # the runtime reads the controller's mode
        assert rt.manual
        with pytest.raises(ManualMode):
            rt.start_steps([{"step": "jog", "delta_deg": [1, 0, 0, 0, 0, 0]}])
        t0 = rt.clock.now()
        await rt.jog(delta_deg=[-15.0, 0, 0, 0, 0, 0])
        return auto_s, rt.clock.now() - t0

    auto_s, manual_s = run(scenario, small_db, SMALL_CAMERAS)
    # 15° at 30°/s takes 0.5 s, at 25 % of it 2 s (both jogs also settle their stills)
    assert manual_s > 1.8 * auto_s, (auto_s, manual_s)


# --- no motion beside motion -------------------------------------------------------------------


def test_teaching_and_gripping_hold_the_motion_lock_and_a_stop_never_opens_the_gripper(
    small_db: Any,
) -> None:
    from cell.core.errors import Busy, Halted
    from cell.core.states import State
    from cell.runtime.coordinator import CellRuntime
    from tests.cell.runtime.simcell import SMALL_CAMERAS, run

    async def until(cond: Any) -> None:
        for _ in range(100_000):
            if cond():
                return
            await asyncio.sleep(0)
        raise AssertionError("never came")

    async def scenario(rt: CellRuntime) -> None:
        # a jog during a teach, and a teach during a jog: 409 BUSY
        teach = asyncio.ensure_future(rt.teach("t1"))
        await until(lambda: rt.state is State.TEACHING)
        with pytest.raises(Busy):
            await rt.jog(delta_deg=[1.0, 0, 0, 0, 0, 0])
        with pytest.raises(Busy):
            await rt.grip(True)
        await teach
        assert rt.state is State.IDLE
        jog = asyncio.ensure_future(rt.jog(delta_deg=[3.0, 0, 0, 0, 0, 0]))
        await until(lambda: rt.state is State.JOGGING)
        with pytest.raises(Busy):
            await rt.teach("t2")
        await jog
        # a jog during a grip: 409; a stop during the grip ends its wait, gripper closed
        grip = asyncio.ensure_future(rt.grip(True))
        await until(lambda: rt.state is State.GRIPPING)
        with pytest.raises(Busy):
            await rt.jog(delta_deg=[1.0, 0, 0, 0, 0, 0])
        await rt.halt("stop during the grip")
        with pytest.raises(Halted, match="never opens it"):
            await grip
        assert rt.state is State.HALTED
        assert (await rt.robot.state()).gripper_closed  # the stop did not open it

    run(scenario, small_db, SMALL_CAMERAS)
