"""The cell's one motion loop: read → supervise → update → write, at a fixed rate.

Shaped like ros2_control's controller manager: the loop owns time and the robot's
set-points; a *controller* owns only what to command next. Every motion the cell makes
(a servo move, a jog, a calibration test movement, a task's alignment) runs through
:meth:`MotionLoop.run` with its controller switched in, so the halt latch, the following
error, the limits and the loop's timing watchdogs are written once and apply to all::

    wait for the deadline ─▶ read ─▶ supervise ─▶ update ─▶ write ─▶ after
      (missed periods are      │        │            │         │        └ the controller's
       skipped, not replayed)  │        │            │         │          watchdogs, arrival
                               │        │            │         └ limit_command, robot.stream
                               │        │            └ the controller's next set-point
                               │        └ halt latch, lateness, the robot controller's
                               │          e-stop and drives, following error
                               └ robot.state() once per tick

Between motions the robot holds on its own controller (the driver's ``stop``): the hold
is the loop's exit, so nothing streams while no controller runs. The loop never touches
the state machine, the store or a job.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cell.core.errors import (
    EmergencyStop,
    FollowingError,
    Halted,
    KeepOut,
    KeepOutEntered,
    MotorsOff,
    MoveFault,
    MoveTimeout,
    Overrun,
)
from cell.core.override import SpeedOverride, TimeScale
from cell.core.safety import HaltLatch, OverrunWatchdog, SafetyLimits, limit_command
from cell.core.states import Event, controller_event
from cell.core.types import ControllerStatus, FloatArray, JointState
from cell.runtime.clock import Clock
from cell.runtime.loopstats import LoopStats
from drivers.base import RobotDriver

# The law never sees a period beyond this many h: a longer gap is a stall the lateness
# watchdog answers, and a law scaled by it could leave its stability bound.
_MAX_PERIOD_FACTOR = 2.0


@dataclass(frozen=True)
class LoopTick:
    """One tick of the motion loop, as the controller sees it.

    Attributes:
        index: ticks since the motion began (0 first).
        deadline: cell time the tick was due (s).
        start: cell time it began (s).
        period: cell time since the previous tick began (s); h on the first tick.
        late: how late it began after its deadline (s, >= 0).
        skipped: periods skipped before it because the previous tick overran.
        joints: the robot's reading at the tick's start (rad, rad/s).
        tau: the motion's trajectory time at the tick's deadline (s from its start), which
            advances at ``rate`` (:class:`~cell.core.override.TimeScale`): controllers
            sample their references at it, not at the cell time.
        rate: the speed override's fraction s in force this tick (0 < s ≤ 1): the
            trajectory time advances at s, the loop's speed clamp is the limits' × s.
    """

    index: int
    deadline: float
    start: float
    period: float
    late: float
    skipped: int
    joints: JointState
    tau: float = 0.0
    rate: float = 1.0

    @property
    def tau_start(self) -> float:
        """The trajectory time at the tick's start (s): ``tau`` moved on by its lateness."""
        return self.tau + self.rate * self.late


@dataclass(frozen=True)
class Setpoint:
    """What a controller asks of one tick.

    Attributes:
        q: the joint set-point (rad) to stream, before the loop's limits; None sends
            nothing this tick (a degraded servo tick, a trajectory the driver runs).
        done: the motion has ended; the loop writes ``q`` (if any), then exits and holds.
    """

    q: FloatArray | None
    done: bool = False


class MotionController(Protocol):
    """A motion the loop runs: the servo law, a joint trajectory.

    ``begin`` returns the cell time the ticks count from (the first deadline is one
    period later). ``update`` computes the tick's set-point from the tick's reading and
    the last commanded set-point. ``after`` runs once the set-point has been written
    (``t_cmd``: the cell time it was, None when nothing was written): watchdogs,
    reporting, arrival; it returns True when the motion is over. ``end`` runs once the
    loop exits, however it exits. Any ``CellError`` from these ends the motion with the
    robot holding.
    """

    name: str
    streams: bool  # writes set-points each tick (the following error is supervised then)

    async def begin(self, joints: JointState, now: float, h: float) -> float: ...

    def update(self, tick: LoopTick, q_cmd: FloatArray) -> Setpoint: ...

    def after(self, tick: LoopTick, q_cmd: FloatArray, t_cmd: float | None) -> bool: ...

    def end(self) -> None: ...


@dataclass(frozen=True)
class FollowingBounds:
    """The following-error supervision's bounds, per joint.

    A joint is in fault when its measured angle is further than ``bound`` from the last
    set-point the loop commanded, or when, over ``stall_ticks`` ticks, the set-points
    moved it by more than ``stall_min`` and the measurement by less than 20 % of that.

    The bound is the distance a joint commanded at its full speed can lag in the time a
    set-point takes to show in the reading: ``speed · (latency + h) + margin`` (rad).
    ``stall_min`` is the larger of 3× the readings' noise and ``speed · (latency + h)``,
    the motion that the lag alone can hide: a servo dithering on camera noise commands
    hundredths of a degree back and forth that the joints' bandwidth filters out.

    Attributes:
        bound: the largest lag allowed per joint (rad).
        stall_min: the least commanded motion over the window that the check judges (rad).
        stall_ticks: the window of the stall check (ticks).
    """

    bound: FloatArray
    stall_min: FloatArray
    stall_ticks: int

    @classmethod
    def derive(
        cls,
        speed: FloatArray,
        h: float,
        latency_s: float,
        margin: float,
        noise: float,
        stall_s: float,
    ) -> FollowingBounds:
        """The bounds from the joint speed limits (rad/s), the loop period (s), the
        driver's latency from set-point to reading (s), a margin (rad), the readings'
        noise (rad) and the stall window (s)."""
        speed = np.asarray(speed, dtype=float)
        bound = speed * (latency_s + h) + margin
        ticks = max(3, math.ceil(stall_s / h))
        return cls(bound, np.maximum(3.0 * noise, speed * (latency_s + h)), ticks)


class FollowingSupervisor:
    """Compares each tick's reading with what the loop commanded (pure; no I/O)."""

    def __init__(self, bounds: FollowingBounds) -> None:
        self.bounds = bounds
        self._cmd: deque[FloatArray] = deque(maxlen=bounds.stall_ticks + 1)
        self._meas: deque[FloatArray] = deque(maxlen=bounds.stall_ticks + 1)
        self.worst = np.zeros_like(bounds.bound)  # the largest |error| seen per joint (rad)

    def check(self, commanded: FloatArray, measured: FloatArray) -> None:
        """Feed one tick: the set-point in force (rad) and the joints read (rad).

        Raises:
            FollowingError: naming the joint, its error and its bound (degrees).
        """
        err = np.abs(measured - commanded)
        np.maximum(self.worst, err, out=self.worst)
        over = err > self.bounds.bound
        if over.any():
            j = int(np.argmax(err - self.bounds.bound))
            raise FollowingError(
                f"joint {j + 1} is {math.degrees(err[j]):.2f}° from its set-point, beyond "
                f"its following bound of {math.degrees(self.bounds.bound[j]):.2f}°; the "
                "arm does not follow the loop: the robot is holding",
                joint=j + 1,
                error_deg=math.degrees(err[j]),
                bound_deg=math.degrees(self.bounds.bound[j]),
            )
        self._cmd.append(commanded.copy())
        self._meas.append(measured.copy())
        if len(self._cmd) <= self.bounds.stall_ticks:
            return
        moved_cmd = np.abs(self._cmd[-1] - self._cmd[0])
        moved = np.abs(self._meas[-1] - self._meas[0])
        # A stalled joint's error grows by what it was commanded; a lagging one that turns
        # back (its set-point reversed) closes its error instead.
        grew = np.abs(self._cmd[-1] - self._meas[-1]) - np.abs(self._cmd[0] - self._meas[0])
        stalled = (
            (moved_cmd > self.bounds.stall_min)
            & (moved < 0.2 * moved_cmd)
            & (grew > 0.6 * moved_cmd)
        )
        if stalled.any():
            j = int(np.argmax(np.where(stalled, moved_cmd, 0.0)))
            n = self.bounds.stall_ticks
            raise FollowingError(
                f"joint {j + 1} does not move: commanded {math.degrees(moved_cmd[j]):.2f}° "
                f"over the last {n} ticks, it moved {math.degrees(moved[j]):.3f}°; the robot "
                "is holding",
                joint=j + 1,
                commanded_deg=math.degrees(moved_cmd[j]),
                moved_deg=math.degrees(moved[j]),
                ticks=n,
            )


def controller_fault(status: ControllerStatus) -> MoveFault | None:
    """The fault the robot controller's own state is (pure): ``EmergencyStop`` while it
    reports an emergency stop, ``MotorsOff`` while its drives are off, else None."""
    ev = controller_event(status)
    if ev is Event.ESTOP:
        return EmergencyStop(
            f"the robot controller reports an emergency stop ({status.source}); release it, "
            "switch the motors on and reset the cell",
            source=status.source,
        )
    if ev is Event.MOTORS_OFF:
        return MotorsOff(
            f"the robot controller's drives are off ({status.source}); switch them on and "
            "reset the cell",
            source=status.source,
        )
    return None


class LatenessWatchdog:
    """Holds the robot when ticks start late, several in a row (wall time).

    Extends the work overrun count (:class:`~cell.core.safety.OverrunWatchdog`) to a tick's
    start: a loop starved by the OS misses its deadlines though each tick's work is short.
    """

    def __init__(self, bound_s: float, max_consecutive: int) -> None:
        self.bound_s = bound_s
        self.dog = OverrunWatchdog(max_consecutive)

    def update(self, late_s: float, skipped: int) -> str | None:
        """Feed one tick's lateness (s) and the periods skipped before it; the reason
        when the loop cannot keep its deadlines."""
        why = self.dog.update(late_s > self.bound_s or skipped > 0)
        if why is None:
            return None
        return (
            f"the control loop started {self.dog.consecutive} ticks in a row more than "
            f"{self.bound_s * 1e3:.1f} ms late"
        )


@dataclass
class MotionContext:
    """What the loop talks to, given by the coordinator once.

    Attributes:
        robot: the robot driver; only the loop streams to it during a motion.
        clock: the clock the loop ticks on (the loop thread's own on wall time).
        limits: joint, speed and acceleration limits for every set-point.
        halt: the operator's halt latch, read every tick and around every write.
        stats: the loop's timing statistics.
        rate_hz: the control rate 1/h (Hz).
        following: the following-error bounds at that rate; None turns supervision off.
        late_s: a tick that starts later than this is late (s).
        overrun_ticks: late or overrunning ticks in a row that hold the robot.
        on_tick: called with each tick once it is written (tests, telemetry).
        override: the operator's speed override, read once per tick: every motion's
            trajectory time and speed clamp scale by it (None: 100 %).
    """

    robot: RobotDriver
    clock: Clock
    limits: SafetyLimits
    halt: HaltLatch
    stats: LoopStats
    rate_hz: float
    following: FollowingBounds | None
    late_s: float
    overrun_ticks: int
    on_tick: Callable[[LoopTick], None] | None = field(default=None)
    override: SpeedOverride | None = field(default=None)


class MotionLoop:
    """Runs one controller at a time at the control rate, with the robot holding after."""

    def __init__(self, ctx: MotionContext) -> None:
        self.ctx = ctx
        self.h = 1.0 / ctx.rate_hz
        self.controller: MotionController | None = None  # the one running now
        self.q_cmd = np.zeros(6)  # the last set-point written (rad)
        self.skipped = 0  # periods skipped over all motions (a tick overran them)

    async def run(self, controller: MotionController) -> None:
        """Run ``controller`` until it is done; the robot holds at the end and on any
        fault, halt or cancellation (the loop's stop is the robot's last command)."""
        self.controller = controller
        try:
            await self._run(controller)
        except (Exception, asyncio.CancelledError):
            await self._hold()
            raise
        finally:
            controller.end()
            self.controller = None
        await self._hold()

    async def _run(self, controller: MotionController) -> None:
        ctx, h = self.ctx, self.h
        if ctx.halt.is_set:
            raise Halted(f"halted: {ctx.halt.reason}")
        js = await ctx.robot.state()
        self.q_cmd = js.q.copy()
        v_prev = np.zeros(6)
        t0 = await controller.begin(js, ctx.clock.now(), h)
        ctx.stats.restart()
        supervisor = None if ctx.following is None else FollowingSupervisor(ctx.following)
        late_dog = LatenessWatchdog(ctx.late_s, ctx.overrun_ticks)
        work_dog = OverrunWatchdog(ctx.overrun_ticks)
        streaming = controller.streams
        wall = not ctx.clock.virtual
        override = ctx.override
        # The motion's trajectory time, from the override in force at its start.
        scale = TimeScale(1.0 if override is None else override.fraction)
        deadline, last_start, index = t0, None, 0
        while True:
            deadline += h
            await ctx.clock.sleep_until(deadline)
            now = ctx.clock.now()
            skipped = 0
            if now - deadline >= h:
                # Overran: skip the missed periods rather than replay them in a burst. On
                # virtual time only a driver's own move (downloaded) runs the clock ahead:
                # not an overrun.
                skipped = int((now - deadline) // h)
                deadline += skipped * h
                if wall:
                    self.skipped += skipped
                    for _ in range(skipped):
                        ctx.stats.overrun()
                else:
                    skipped = 0
            if controller.streams:  # the control loop's statistics: its streamed ticks
                ctx.stats.tick(now, deadline)
            if ctx.halt.is_set:
                raise Halted(f"halted: {ctx.halt.reason}")
            if wall:
                why = late_dog.update(now - deadline, skipped)
                if why is not None:
                    raise Overrun(why)
            w0 = time.perf_counter()
            js = await ctx.robot.state()
            period = h if last_start is None else now - last_start
            last_start = now
            # A change of the override takes effect at this tick, ramped (TimeScale).
            tau = scale.advance(deadline - t0, 1.0 if override is None else override.fraction)
            rate = scale.rate
            late = max(0.0, now - deadline)
            tick = LoopTick(index, deadline, now, period, late, skipped, js, tau, rate)
            index += 1
            fault = controller_fault(js.controller)
            if fault is not None:
                raise fault
            if supervisor is not None and streaming:
                supervisor.check(self.q_cmd, js.q)
            sp = controller.update(tick, self.q_cmd)
            t_cmd: float | None = None
            if sp.q is not None:
                try:
                    cmd = limit_command(ctx.limits, self.q_cmd, sp.q, v_prev, h, rate)
                except KeepOut as exc:
                    # mid-motion: a fault of the cell (it halts), not a refused request
                    raise KeepOutEntered(f"{exc.message}; the robot holds", **exc.details) from exc
                if ctx.halt.is_set:  # a /stop since the tick's check: send nothing
                    raise Halted(f"halted: {ctx.halt.reason}")
                w2 = time.perf_counter()
                await ctx.robot.stream(cmd.q)
                if ctx.halt.is_set:
                    # The /stop came while the set-point was on its way (another thread,
                    # an await in the driver): stop again so a stop is the last word.
                    raise Halted(f"halted: {ctx.halt.reason}")
                t_cmd = ctx.clock.now()
                ctx.stats.stage("command", time.perf_counter() - w2)
                self.q_cmd, v_prev = cmd.q, cmd.velocity
            done = controller.after(tick, self.q_cmd, t_cmd)
            if ctx.on_tick is not None:
                ctx.on_tick(tick)
            if wall and time.perf_counter() - w0 > h:
                ctx.stats.overrun()
                why = work_dog.update(True)
                if why is not None:
                    raise Overrun(why)
            else:
                work_dog.update(False)
            if done or sp.done:
                return

    async def _hold(self) -> None:
        with contextlib.suppress(Exception):
            await self.ctx.robot.stop()


def min_jerk_duration(
    dq: FloatArray, speed: FloatArray, accel: FloatArray, floor_s: float
) -> float:
    """The shortest min-jerk duration (s) for a joint move ``dq`` (rad) within the speed
    (rad/s) and acceleration (rad/s²) limits per joint: its peak speed is 1.875·|dq|/T and
    its peak acceleration 5.774·|dq|/T²."""
    a = np.abs(np.asarray(dq, dtype=float))
    t_v = float(np.max(1.875 * a / np.asarray(speed, dtype=float)))
    t_a = float(np.max(np.sqrt(5.7735 * a / np.asarray(accel, dtype=float))))
    return max(floor_s, t_v, t_a)


def min_jerk(s: float) -> float:
    """The min-jerk profile 10s³ − 15s⁴ + 6s⁵ on s in [0, 1] (clipped)."""
    s = min(1.0, max(0.0, s))
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


class JointTrajectoryController:
    """A point-to-point joint move as a controller: a min-jerk path from where the arm
    stands to ``target`` (rad), then arrival once the arm rests within ``tolerance``.

    ``speed``: the joints' speed limits for the path (rad/s; the configured speed), at
    most the limits'. On a streaming driver the loop streams the path tick by tick. With
    ``download`` (``control.joint_moves: driver``), or on a driver that cannot stream, the
    driver gets the whole move once (``move_joints``, its own interpolator); the loop then
    supervises it (halt, the controller's e-stop and drives, its timing) until the driver
    reports arrival, without a following error: the driver's own profile is not known.

    The path is sampled at the loop's trajectory time (``LoopTick.tau``), so the speed
    override stretches it, also mid-move; a downloaded move runs at ``override`` as it is
    when the move starts (its duration divided by the fraction), a later change not.

    Raises (from the loop): ``MoveTimeout`` when the arm has not come to rest within
    ``settle_timeout_s`` (real time) after the path's end.
    """

    name = "joint_trajectory"

    def __init__(
        self,
        robot: RobotDriver,
        target: FloatArray,
        limits: SafetyLimits,
        *,
        speed: FloatArray | None = None,
        download: bool = False,
        min_duration_s: float = 0.2,
        tolerance: float = math.radians(0.002),
        rest_speed: float = math.radians(0.02),
        settle_timeout_s: float = 3.0,
        override: SpeedOverride | None = None,
    ) -> None:
        self.robot = robot
        self.target = np.asarray(target, dtype=float).copy()
        self.limits = limits
        self.speed = limits.max_speed if speed is None else np.minimum(speed, limits.max_speed)
        self.min_duration_s = min_duration_s
        self.tolerance = tolerance
        self.rest_speed = rest_speed
        self.settle_timeout_s = settle_timeout_s
        # the driver runs the path itself (its own interpolator), or cannot stream at all
        self.download = download or not robot.capabilities.streaming
        self.streams = not self.download
        self.override = override
        self.q0 = np.zeros(6)
        self.t0 = 0.0
        self.duration = 0.0
        self.t_path_end: float | None = None  # when the path ended (s after t0), once it has
        self._download: asyncio.Task[None] | None = None
        self._download_s = 0.0  # the downloaded move's duration (s)

    async def begin(self, joints: JointState, now: float, h: float) -> float:
        """Plan the path from the reading; a non-streaming driver gets it downloaded,
        stretched by the override."""
        self.q0 = joints.q.copy()
        dq = self.target - self.q0
        if self.download:
            # The driver's own interpolator plans the profile: it gets the duration of the
            # configured speed on average, as a point-to-point move always has here.
            self.duration = max(self.min_duration_s, float(np.max(np.abs(dq) / self.speed)))
        else:
            self.duration = min_jerk_duration(
                dq, self.speed, self.limits.max_accel, self.min_duration_s
            )
        self.t0 = now
        self.t_path_end = None
        if self.download:
            rate = 1.0 if self.override is None else self.override.fraction
            self._download_s = self.duration / rate
            self._download = asyncio.ensure_future(
                self.robot.move_joints(self.target, self._download_s)
            )
        return now

    def reference(self, t: float) -> FloatArray:
        """The path's set-point (rad) ``t`` s after its start."""
        s = min_jerk(t / self.duration) if self.duration > 0 else 1.0
        out: FloatArray = self.q0 + s * (self.target - self.q0)
        return out

    def update(self, tick: LoopTick, q_cmd: FloatArray) -> Setpoint:
        """The path's next set-point; nothing on a driver that runs the move itself."""
        if self._download is not None:
            return Setpoint(None)
        return Setpoint(self.reference(tick.tau))

    def after(self, tick: LoopTick, q_cmd: FloatArray, t_cmd: float | None) -> bool:
        """Arrived once the path has ended and the arm rests at the target."""
        t = tick.start - self.t0
        if self._download is not None:
            if not self._download.done():
                if t > self._download_s + self.settle_timeout_s + 30.0:
                    raise MoveTimeout("the robot did not finish its joint move")
                return False
            exc = self._download.exception()
            if exc is not None:
                raise exc
            return True
        tau = tick.tau_start
        if tau < self.duration:
            return False
        if self.t_path_end is None:
            # when τ reached the path's end (real time since the start): the settle
            # timeout counts from there, so a move at a low override does not time out
            self.t_path_end = t - (tau - self.duration) / tick.rate
        js = tick.joints
        err = float(np.max(np.abs(js.q - self.target)))
        resting = float(np.max(np.abs(js.dq))) <= self.rest_speed
        if err <= self.tolerance and resting:
            return True
        if t > self.t_path_end + self.settle_timeout_s:
            raise MoveTimeout(
                f"the joint move did not come to rest at its target within "
                f"{self.settle_timeout_s:g} s of its end ({math.degrees(err):.3f}° off)",
                error_deg=math.degrees(err),
            )
        return False

    def end(self) -> None:
        """Drop a download still running (the loop holds the robot)."""
        if self._download is not None and not self._download.done():
            self._download.cancel()


__all__ = [
    "FollowingBounds",
    "FollowingSupervisor",
    "JointTrajectoryController",
    "LatenessWatchdog",
    "LoopTick",
    "MotionContext",
    "MotionController",
    "MotionLoop",
    "Setpoint",
    "min_jerk",
    "min_jerk_duration",
]
