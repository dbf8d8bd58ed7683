"""The servo law's controller: one visual-servo move, run by the cell's motion loop.

The motion loop (:mod:`cell.runtime.motion_loop`) owns time, the robot's reading, the
supervision and the write; each tick it asks this controller for a set-point and then lets
it watch the outcome::

    loop: read ─▶ supervise ─▶ update ──────────────────▶ write ─▶ after
                                 │                                   │
                                 ├ measure: newest measurement per   ├ divergence watchdog
                                 │  camera; stale → degrade or fault ├ progress, telemetry
                                 ├ predict: the delay compensation   └ arrival: settled on
                                 └ step: the pure Controller.step       the goal?

The coordinator builds a :class:`ServoRequest` (what to servo to and with which Jacobian),
runs a :class:`ServoLoop` on it, cancels it through its task, and records the
:class:`ServoResult` or the :class:`~cell.core.errors.MoveFault` it raises. It never
touches the state machine, the store or a job.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from cell.config import ControlConfig, SafetyConfig
from cell.core import arrival, control, delay, jacobian, lie, trajectory
from cell.core.errors import (
    Diverged,
    MoveTimeout,
    StaleMeasurement,
    TargetUnreachable,
)
from cell.core.override import SpeedOverride
from cell.core.safety import (
    DivergenceWatchdog,
    HaltLatch,
    SafetyLimits,
    stale_cameras,
)
from cell.core.types import FloatArray, JointState
from cell.runtime.clock import Clock
from cell.runtime.joint_history import JointHistory
from cell.runtime.loopstats import LoopStats
from cell.runtime.motion_loop import LoopTick, MotionContext, MotionLoop, Setpoint
from cell.runtime.pipeline import Measurement, MeasurementStore
from cell.runtime.telemetry import Telemetry
from drivers.base import RobotDriver

_REACH_FRACTION = 0.05  # of a move's length, allowed outside J's range (curvature)
_DIVERGENCE_FLOOR_PX = 5.0  # tracking errors below this never count as divergence (px)
# Off-range part of a given affine goal always allowed (px), when no converge_px is set.
_REACH_FLOOR_PX = 0.05

Profile = Literal["ramp", "min_jerk"]


class ControllerFactory(Protocol):
    """Builds the controller for an estimate (the coordinator's gain configuration).

    ``k`` is the number of cameras the gain matrix is configured for (the calibration's);
    ``rows`` picks the rows of that 6k gain matrix that ``est`` has (degraded mode: ``est``
    is restricted to the same rows). ``p_scale`` multiplies the proportional gain (the
    settle gain). Raises ``UnstableGain``.
    """

    def __call__(
        self,
        est: jacobian.JacobianEstimate,
        k: int,
        rows: list[int] | None = None,
        p_scale: float = 1.0,
    ) -> control.Controller: ...


@dataclass(frozen=True)
class ViaPose:
    """A pose the trajectory passes through (thesis Fig. 4.15: above the die, then down).

    Attributes:
        affine: the stacked pose (6k), algebra coordinates against the reference image.
        share: the fraction of the move's duration spent reaching it from the pose before,
            or None for an equal split of what the other shares leave
            (:func:`cell.core.trajectory.split_duration`).
        check_reach: a given affine pose: refuse it when no joint motion reaches it.
    """

    affine: FloatArray
    share: float | None = None
    check_reach: bool = False


@dataclass(frozen=True)
class Goal:
    """Where a move goes, in the active calibration's cameras.

    Exactly one of ``affine`` (with ``points``) or ``relative`` is set.

    Attributes:
        affine: goal pose A* (6k), algebra coordinates against the reference image.
        relative: a goal relative to the start pose (6k): A* = exp(rel)·exp(A_start) per
            camera, resolved when the move starts.
        points: the goal's marker image (k, 4, 2) px, for the residual and the arrival.
        check_reach: a given affine goal (not one taught by showing): refuse it when no
            joint motion reaches it.
        via: the poses the reference trajectory passes through on the way, in order.
    """

    affine: FloatArray | None
    relative: FloatArray | None
    points: FloatArray | None
    check_reach: bool = False
    via: tuple[ViaPose, ...] = ()


@dataclass
class ServoRequest:
    """One servo move, fully resolved before the loop starts.

    Attributes:
        cameras: the calibration's cameras, in its row order.
        reference: the calibration's reference marker image (k, 4, 2) px.
        estimate: the Jacobian estimate J (6k × 6).
        controller: the law over ``estimate`` (already checked for stability).
        goal: where to go.
        start_points: the marker image (k, 4, 2) px the move starts from.
        duration_s: the reference trajectory's length (s).
        profile: the trajectory's time profile.
        progress: a dict the loop keeps up to date for ``/status`` (t, residual_px,
            tracking_px, ticks).
        settle_s: this move's ``control.settle_s`` (s), where it needs less precision
            than the cell's (a job's via point); None: the config's.
    """

    cameras: list[str]
    reference: FloatArray
    estimate: jacobian.JacobianEstimate
    controller: control.Controller
    goal: Goal
    start_points: FloatArray
    duration_s: float = 3.0
    profile: Profile = "min_jerk"
    progress: dict[str, Any] = field(default_factory=dict)
    settle_s: float | None = None


@dataclass
class ServoResult:
    """How a servo move ended.

    Attributes:
        residual_px: RMS over all dots of all cameras in use of each dot's displacement
            from its target, as the settle window reads it at the final set-point: the
            window's frames moved there by J and averaged (px).
        ticks: control ticks run.
        duration_s: cell time from start to arrival (s).
        cameras: cameras used at the end (fewer than configured after degradation).
        jacobian_updates: Broyden updates of J during the move (0 when refinement is off).
        refined_calibration_id: the calibration stored with the refined J, if one was.
    """

    residual_px: float
    ticks: int
    duration_s: float
    cameras: list[str]
    jacobian_updates: int = 0
    refined_calibration_id: str | None = None


@dataclass
class ServoContext:
    """What the loop talks to, given by the coordinator once.

    Attributes:
        robot: the robot driver; the loop streams set-points and holds it on a fault.
        measurements: the newest marker measurement per camera.
        clock: the clock the loop ticks on (the loop thread's own on wall time).
        limits: joint, speed and acceleration limits for every set-point.
        halt: the operator's halt latch, read every tick.
        stats: the loop's timing statistics.
        telemetry: the per-tick recorder.
        control: the ``control`` config section.
        safety: the ``safety`` config section.
        controller_for: builds controllers (the settle law, degraded subsets).
        publish: the event bus (``CAMERA_DROPPED``).
        accuracy_px: the tracker's systematic accuracy (``calibration.accuracy_px``), px.
        loop: the cell's motion loop, which runs the move as its controller; None builds
            one from this context (a loop of its own, as the tests and benchmarks use).
        override: the speed override for a loop of its own (the cell's loop has its own).
    """

    robot: RobotDriver
    measurements: MeasurementStore
    clock: Clock
    limits: SafetyLimits
    halt: HaltLatch
    stats: LoopStats
    telemetry: Telemetry
    control: ControlConfig
    safety: SafetyConfig
    controller_for: ControllerFactory
    publish: Callable[..., object]
    accuracy_px: float = 0.05
    loop: MotionLoop | None = None
    override: SpeedOverride | None = None


@dataclass
class _Tick:
    """One tick's reading: when it began and what the cameras in use saw."""

    start: float  # cell time (s)
    t: float  # since the move began (s)
    tau: float  # the reference trajectory's time at the tick (s; t at a 100 % override)
    rate: float  # the speed override's fraction in force (dτ/dt)
    late: float  # how late the tick began after its deadline (s)
    seen: dict[str, Measurement | None]
    points: FloatArray | None = None  # (k_active, 4, 2) px
    measured: FloatArray | None = None  # A (6·k_active)
    ref_now: FloatArray | None = None  # A_ref(t)
    joints: FloatArray | None = None  # the robot's joint reading (rad), for refinement
    predicted: FloatArray | None = None  # Â (6·k_active): A moved to the tick (delay comp.)


class ServoLoop:
    """Servo the marker image along a geodesic to the goal and hold until it settles.

    Every tick: the newest measurements (stale → hold and fault, or degrade), the affine
    pose, one pure controller step, safety limiting, one streamed set-point, the
    watchdogs, and the arrival check. :meth:`run` raises a ``MoveFault`` (the robot
    holding) on a stale camera, divergence, overrun or timeout, and ``LimitViolation`` for
    a set-point beyond the limits.
    """

    def __init__(self, ctx: ServoContext, request: ServoRequest) -> None:
        self.ctx = ctx
        self.req = request
        c = ctx.control
        self.h = 1.0 / c.rate_hz
        cams = request.cameras
        self.active = list(range(len(cams)))  # indices into request.cameras still in use
        self.meter = control.AffinePoseMeter(request.reference)
        self.tracking_px = control.DotDistance(request.reference)
        self._goal_plain: list[list[list[float]]] = []  # the goal's dots in use, as floats
        self.law = request.controller
        self.fine = ctx.controller_for(request.controller.estimate, len(cams), None, c.settle_gain)
        self.state = self.law.initial_state()
        self.dog = DivergenceWatchdog(
            grow_ticks=ctx.safety.divergence_ticks,
            factor=ctx.safety.divergence_factor,
            floor=_DIVERGENCE_FLOOR_PX,
        )
        # Arrival from the noise calibration measured (cell.core.arrival).
        self.settle_s = c.settle_s if request.settle_s is None else request.settle_s
        self.criterion = arrival.ArrivalCriterion(settle_s=self.settle_s, converge_px=c.converge_px)
        self.settle: arrival.SettleWindow | None = None
        # when the settle law took over (cell time from t0, s); restarts with a new camera set
        self.settle_start: float | None = None
        self.verdict: arrival.ArrivalVerdict | None = None
        self._settle_seq: dict[str, int] = {}
        self.averaged = np.zeros(len(cams), dtype=np.int64)  # frames per camera since settling
        self.ticks = 0
        self.residual = math.inf
        self.q_cmd = np.zeros(6)
        self.v_prev = np.zeros(6)
        self._last_seq = {name: -1 for name in cams}
        self._last_tick: float | None = None
        self._tick: _Tick | None = None  # the tick update() read, for after()
        self._t_end = 0.0  # the last tick's start (cell time, s)
        # when τ reached the trajectory's end (s since t0): settle and timeout count from it
        self._t_traj_end: float | None = None
        self.traj: trajectory.AffineTrajectory | None = None
        self.goal_points = np.zeros((0, 4, 2))
        self._ref_now: tuple[FloatArray | None, list[int]] = (None, [])
        self.t0 = 0.0
        # Delay compensation (cell.core.delay): the joints since the oldest frame a tick
        # may still use (stale_ms), read once per tick.
        self.compensate = c.delay_compensation
        self.history = JointHistory(int(c.stale_ms / 1e3 / self.h) + 8)

    @property
    def cameras(self) -> list[str]:
        """The cameras in use now, in the calibration's order."""
        return [self.req.cameras[i] for i in self.active]

    def reference_image(self, camera: str) -> FloatArray | None:
        """Where the trajectory's reference puts the marker points now, (4, 2) px in
        ``camera``, once the loop has ticked; for telemetry (read from any thread)."""
        ref_now, active = self._ref_now  # one read: the loop replaces the pair each tick
        names = [self.req.cameras[i] for i in active]
        if ref_now is None or camera not in names:
            return None
        row = names.index(camera)
        ref = self.req.reference[self.req.cameras.index(camera)][None]
        out: FloatArray = control.pose_points(ref, ref_now[6 * row : 6 * row + 6])[0]
        return out

    def goal_image(self, camera: str) -> FloatArray | None:
        """The goal's marker points (4, 2) px in ``camera``, once the goal is resolved."""
        if camera not in self.req.cameras or not len(self.goal_points):
            return None
        out: FloatArray = self.goal_points[self.req.cameras.index(camera)]
        return out

    # --- the move as the motion loop's controller ----------------------------------------

    name = "servo"
    streams = True

    async def run(self) -> ServoResult:
        """Run the move to arrival in the cell's motion loop; the robot holds at the end,
        and on any fault."""
        loop = self.ctx.loop if self.ctx.loop is not None else MotionLoop(self._motion_context())
        await loop.run(self)
        return self.result()

    def _motion_context(self) -> MotionContext:
        ctx = self.ctx
        return MotionContext(
            robot=ctx.robot,
            clock=ctx.clock,
            limits=ctx.limits,
            halt=ctx.halt,
            stats=ctx.stats,
            rate_hz=ctx.control.rate_hz,
            following=None,
            late_s=0.5 * self.h,
            overrun_ticks=ctx.safety.overrun_ticks,
            override=ctx.override,
        )

    def result(self) -> ServoResult:
        """How the move ended, once the loop has run it to arrival."""
        b = self.state.broyden
        return ServoResult(
            self.residual,
            self.ticks,
            self._t_end - self.t0,
            self.cameras,
            jacobian_updates=0 if b is None else b.updates,
        )

    def update(self, tick: LoopTick, q_cmd: FloatArray) -> Setpoint:
        """Measure, predict and step: the set-point q_cmd + dq (rad); nothing on a tick
        that dropped a stale camera (degraded mode: the next tick runs on fewer)."""
        self.q_cmd = q_cmd
        t = self._tick = _Tick(
            start=tick.start,
            t=tick.start - self.t0,
            tau=tick.tau_start,
            rate=tick.rate,
            late=tick.late,
            seen={},
        )
        w0 = time.perf_counter()
        if not self.measure(t):
            return Setpoint(None)
        t.joints = tick.joints.q.copy()
        self.history.append(tick.joints.t, t.joints)
        if self.compensate:
            self.predict(t)
        w1 = time.perf_counter()
        # the period actually measured, where the loop's clock says it differs from h
        period = None if abs(tick.period - self.h) < 1e-6 else tick.period
        dq = self.step(t, period)
        w2 = time.perf_counter()
        self.ctx.stats.stage("measure", w1 - w0)
        self.ctx.stats.stage("control", w2 - w1)
        return Setpoint(q_cmd + dq)

    def end(self) -> None:
        """Nothing to release: the loop holds the robot."""

    def after(self, tick: LoopTick, q_cmd: FloatArray, t_cmd: float | None) -> bool:
        """The watchdogs, the report and the arrival check, once the set-point is out."""
        t = self._tick
        self.q_cmd = q_cmd
        if t is None or t.measured is None:
            return False
        if t_cmd is not None:
            self._record_latency(t, t_cmd)
        self.ticks += 1
        tracking = self.watch(t)
        w4 = time.perf_counter()
        self._report(t, tracking)
        self.ctx.stats.stage("report", time.perf_counter() - w4)  # telemetry's share
        self._t_end = tick.start
        if t.tau >= self.duration:
            settled = self.arrival(t.t)
            if settled is not None:
                self.residual = settled
                return True
        return False

    @property
    def refining(self) -> bool:
        """The law refines J online (Broyden, ``control.broyden``)."""
        return bool(self.law.config.broyden.enabled)

    def refined_estimate(self) -> jacobian.JacobianEstimate | None:
        """The estimate with the J refined during the move, to store; None when refinement
        is off, made no update, or ran on fewer cameras than calibrated (a part of J)."""
        b = self.state.broyden
        if b is None or b.updates == 0 or len(self.active) != len(self.req.cameras):
            return None
        return self.law.refined_estimate(self.state)

    @property
    def trajectory_end_s(self) -> float | None:
        """When the reference trajectory ended (s after the move's start, real time), once
        it has: its duration stretched by the speed override."""
        return self._t_traj_end

    @property
    def duration(self) -> float:
        """The reference trajectory's length (s); arrival is checked after it."""
        return math.inf if self.traj is None else self.traj.duration

    async def begin(
        self, joints: JointState | None = None, now: float | None = None, h: float | None = None
    ) -> float:
        """Resolve the goal against the start image, build the trajectory, start the clock.

        The motion loop calls it first, with the robot's reading ``joints`` and the cell
        time ``now`` (s); without them it reads both itself. Returns the cell time the
        ticks count from. Raises ``TargetUnreachable`` for a given affine goal that no
        joint motion reaches.
        """
        del h  # the loop's period is the control rate's, as self.h
        req, c = self.req, self.ctx.control
        start = self.meter(req.start_points)
        goal = req.goal
        if goal.relative is not None:
            vec = compose_relative(start, goal.relative)
            points = control.pose_points(req.reference, vec)
            goal = Goal(vec, None, points, goal.check_reach, goal.via)
        assert goal.affine is not None and goal.points is not None
        if goal.check_reach:
            check_reachable(req.reference, req.estimate, start, goal.affine, c.converge_px)
        for via in goal.via:
            if via.check_reach:
                check_reachable(req.reference, req.estimate, start, via.affine, c.converge_px)
        durations = trajectory.split_duration(req.duration_s, [v.share for v in goal.via])
        self.traj = trajectory.AffineTrajectory(
            [start, *(v.affine for v in goal.via), goal.affine], durations, profile=req.profile
        )
        self.goal_points = goal.points
        self._goal_plain = goal.points[self.active].tolist()
        js = joints if joints is not None else await self.ctx.robot.state()
        self.q_cmd = js.q.copy()
        self.history.append(js.t, js.q)  # where the frames exposed before the move saw it
        t0 = self.ctx.clock.now() if now is None else now
        if not self.ctx.clock.virtual:
            # Ticks on the grid k·h of the cell clock, the grid triggered cameras aim at.
            t0 = math.ceil(t0 / self.h) * self.h
        self.t0 = self._t_end = t0
        self._t_traj_end = None
        self.ctx.stats.restart()
        return t0

    # --- the stages -------------------------------------------------------------------------

    def measure(self, tick: _Tick) -> bool:
        """Read the newest measurement of every camera in use into ``tick``.

        Returns False when a stale camera was dropped (degraded mode) and this tick is
        skipped. Raises ``StaleMeasurement`` when a camera is stale and the move cannot
        carry on without it.
        """
        cams = self.req.cameras
        # The newest accepted measurement per camera; its age decides staleness.
        seen = {cams[i]: self.ctx.measurements.last_seen(cams[i]) for i in self.active}
        ages = {n: None if m is None else tick.start - m.t_capture for n, m in seen.items()}
        bad = stale_cameras(ages, self.ctx.control.stale_ms / 1e3)
        if bad:
            self.degrade(bad)
            return False
        tick.seen = seen
        tick.points = np.stack([_points(seen[cams[i]]) for i in self.active])
        tick.measured = self.meter(tick.points)
        return True

    def degrade(self, bad: list[str]) -> None:
        """Carry on without the stale cameras ``bad`` when allowed and J keeps rank 6.

        Raises ``StaleMeasurement`` otherwise.
        """
        c = self.ctx.control
        cams = self.req.cameras
        keep = [i for i in self.active if cams[i] not in bad]
        rows = [6 * i + r for i in keep for r in range(6)]
        sub = _restrict(self.req.estimate, rows) if keep else None
        if c.degrade and sub is not None and sub.diagnostics.rank == 6:
            self.active = keep
            # The gain matrix is configured for all the calibration's cameras: pick the
            # kept cameras' rows from it, as from J.
            self.law = self.ctx.controller_for(sub, len(cams), rows)
            self.fine = self.ctx.controller_for(sub, len(cams), rows, c.settle_gain)
            self.state = self.law.initial_state()
            self.meter = control.AffinePoseMeter(self.req.reference[self.active])
            self.tracking_px = control.DotDistance(self.req.reference[self.active])
            self._goal_plain = self.goal_points[self.active].tolist()
            self.reset_arrival()
            self.ctx.publish(
                "fault",
                code="CAMERA_DROPPED",
                message=f"camera(s) {', '.join(bad)} lost; continuing without them",
            )
            return
        lost = [n for n in bad if _marker_lost(self.ctx.measurements.latest(n))]
        raise StaleMeasurement(
            (
                f"the marker is lost in camera(s) {', '.join(lost)}"
                if lost
                else f"no fresh marker measurement from camera(s) {', '.join(bad)} "
                f"within {c.stale_ms:g} ms"
            )
            + "; the robot is holding",
            cameras=bad,
        )

    def predict(self, tick: _Tick) -> None:
        """Delay compensation: ``tick.predicted``, the measured pose moved by J·Δq, Δq each
        camera's joint motion since its frame's exposure (:func:`cell.core.delay.predict_pose`).

        J is the law's (the refined one while refinement is on): the secant then pairs the
        predicted pose with the joints read at the tick, which the true J satisfies, rather
        than a frame of the past with the joints of now.
        """
        assert tick.measured is not None and tick.joints is not None
        cams = self.req.cameras
        dq = np.empty((len(self.active), 6))
        for j, i in enumerate(self.active):
            m = tick.seen[cams[i]]
            assert m is not None
            dq[j] = tick.joints - self.history.at(m.t_capture)
        b = self.state.broyden
        jac = self.law.estimate.jacobian if b is None else b.jacobian
        tick.predicted = delay.predict_pose(tick.measured, jac, dq)

    def step(self, tick: _Tick, period: float | None = None) -> FloatArray:
        """One pure controller step on the tick's affine pose: the joint increment dq (rad).

        ``period``: the time since the previous tick (s) where it is not h. The reference
        is sampled at the trajectory time ``tick.tau`` and the feed-forward s·(h + Δt)
        ahead of it; the law's speed clamp scales by the override's s (``tick.rate``)."""
        assert self.traj is not None and tick.measured is not None
        law = self.law
        # the law acts on the pose predicted for now where delay compensation is on
        a = tick.measured if tick.predicted is None else tick.predicted
        tau, rate = tick.tau, tick.rate
        tick.ref_now = _rows(self.traj.sample(tau), self.active)
        ref_next = _rows(self.traj.sample(law.feed_forward_time(tau, rate)), self.active)
        if tau < self.traj.duration:
            dq, self.state, _info = law.step(
                self.state,
                a,
                tick.ref_now,
                ref_next,
                q=tick.joints,
                period=period,
                speed_scale=rate,
            )
            return dq
        if self._t_traj_end is None:
            self._t_traj_end = tick.t - (tau - self.traj.duration) / rate
        # Settling: the settle law, its gain falling as k/(1 + k·t) so that the arm holds
        # the mean of every frame since the trajectory ended, not the last few frames'
        # noise (cell.core.arrival.averaging_gain).
        self._add_to_window(tick)
        dq, self.state, _info = self.fine.step(
            self.state,
            a,
            tick.ref_now,
            ref_next,
            q=tick.joints,
            period=period,
            speed_scale=rate,
        )
        k = self.fine.config.p
        if self.settle_start is None:
            self.settle_start = tick.t
        return np.asarray(dq * arrival.averaging_gain(tick.t - self.settle_start, k))

    def _add_to_window(self, tick: _Tick) -> None:
        """Put the tick's new frames into the settle window of the arrival test."""
        assert tick.measured is not None and tick.ref_now is not None
        if self.settle is None:
            est = self.fine.estimate
            # The tracker's systematic sub-pixel error does not average away: it bounds the
            # window's standard error (a noise-free camera would otherwise read an offset
            # of a hundredth of a pixel as significant).
            floor = arrival.systematic_floor(self.req.reference[self.active], self.ctx.accuracy_px)
            self.settle = arrival.SettleWindow(
                est.jacobian, est.sigma, max(self.settle_s, self.h), floor
            )
            self.averaged = np.zeros(len(self.active), dtype=np.int64)
            # Cameras that read the joints poorly settle longer, up to settle_max_s; a
            # move with a settle of its own (a via point) needs no precision of its own.
            sd = self.ctx.control.settle_sd_deg if self.req.settle_s is None else None
            need = (
                0.0
                if sd is None
                else arrival.precision_frames(est.jacobian, est.sigma, math.radians(sd))
            )
            self.criterion = dataclasses.replace(
                self.criterion, precision_frames=need, max_s=self.ctx.control.settle_max_s
            )
        goal = tick.ref_now  # the trajectory has ended: A_ref(t) is the goal
        cams = self.req.cameras
        for j, i in enumerate(self.active):
            m = tick.seen.get(cams[i])
            if m is None or self._settle_seq.get(cams[i]) == m.seq:
                continue
            self._settle_seq[cams[i]] = m.seq
            e = goal[6 * j : 6 * j + 6] - tick.measured[6 * j : 6 * j + 6]
            self.settle.add(j, m.t_capture, e, self.q_cmd)
            self.averaged[j] += 1

    def watch(self, tick: _Tick) -> float:
        """The divergence watchdog on the tracking error (the loop watches the period).

        Returns the tracking error (px); raises ``Diverged``.
        """
        assert tick.points is not None and tick.ref_now is not None
        total, n = 0.0, 0
        for cam, goal in zip(tick.points.tolist(), self._goal_plain, strict=True):
            for (x, y), (gx, gy) in zip(cam, goal, strict=True):
                total += (x - gx) ** 2 + (y - gy) ** 2
                n += 1
        self.residual = math.sqrt(total / n)
        tracking = self.tracking_px(tick.points, tick.ref_now)
        reason = self.dog.update(tracking)
        if reason is not None:
            raise Diverged(f"the move diverged: {reason}; the robot is holding")
        return tracking

    def reset_arrival(self) -> None:
        """Forget the settle window: the cameras in use changed (degraded mode), so the
        displacements before and after are of different cameras and a different law."""
        self.settle = None  # the arrival test's rows were those of the old camera set
        # The new law starts its average afresh: full gain, a full settle_s of its own frames.
        self.settle_start = None

    def arrival(self, t: float) -> float | None:
        """The arrival check, once the trajectory has ended.

        Arrived ``settle_s`` after the trajectory's end once the joint correction that the
        frames of the last ``settle_s`` ask for is within its own standard error, from the
        noise σ calibration
        measured (:class:`cell.core.arrival.ArrivalCriterion`); with ``control.converge_px``
        set, the dots' displacement from the goal that the window reads at the current
        set-point (:meth:`_settled_px`) must also be below it.

        ``t``: real time since the move began (s). Returns that settled residual (px) on
        arrival, else None. Raises ``MoveTimeout`` ``timeout_s`` after the trajectory's end
        (the real time τ reached it: a move at a low override does not time out sooner).
        """
        c = self.ctx.control
        if self.settle is None:
            return None
        settled_px = self._settled_px()
        end = self.duration if self._t_traj_end is None else self._t_traj_end
        since = t - (end if self.settle_start is None else self.settle_start)
        verdict = self.criterion.decide(
            since, self.settle, self.q_cmd, settled_px, int(self.averaged.min())
        )
        self.verdict = verdict
        if verdict.arrived:
            return settled_px
        if t > end + c.timeout_s:
            raise MoveTimeout(
                f"the move did not settle within {c.timeout_s:g} s after its trajectory "
                f"ended: {verdict.reason} (residual {settled_px:.3f} px, pixel noise "
                f"alone {verdict.noise_px:.3f} px)",
                residual_px=settled_px,
                noise_px=verdict.noise_px,
                statistic=verdict.statistic if math.isfinite(verdict.statistic) else None,
                bound=verdict.bound,
                converge_px=c.converge_px,
            )
        return None

    def _settled_px(self) -> float:
        """The dots' displacement from the goal (RMS, px) that the settle window reads at the
        current set-point: each camera's mean error, moved by J from the set-points its
        frames were seen at (:meth:`cell.core.arrival.SettleWindow.estimate`), as dots.

        The plain mean of the displacements over ``settle_s`` would also count the
        approach: a marker converging from 0.3 px onto its goal within the window reads
        as a fraction of that 0.3 px however close it ended.
        """
        assert self.settle is not None and self.traj is not None
        ref = self.req.reference[self.active]
        goal = _rows(self.traj.sample(self.traj.duration), self.active)
        at_goal = control.pose_points(ref, goal)
        seen = control.pose_points(ref, goal - self.settle.estimate(self.q_cmd))
        return control.rms_px(seen - at_goal)

    # --- bookkeeping ------------------------------------------------------------------------

    def _record_latency(self, tick: _Tick, t_cmd: float) -> None:
        stats = self.ctx.stats
        for name, m in tick.seen.items():
            if m is not None and m.seq != self._last_seq[name]:
                self._last_seq[name] = m.seq
                stats.stage("exposure_to_command", t_cmd - m.t_capture)
                # where that latency goes: camera (exposure to host), tracker, loop
                t_rx = m.t_capture if m.t_received is None else m.t_received
                stats.stage("frame_delivery", t_rx - m.t_capture)
                stats.stage("tracking", m.t_done - t_rx)
                stats.stage("measurement_wait", t_cmd - m.t_done)
                # the latency that counts (the targets): from the frame's arrival at the
                # host, as a camera that stamps frames on arrival (OpenCV) reports it
                stats.stage("arrival_to_command", t_cmd - t_rx)

    def _report(self, tick: _Tick, tracking: float) -> None:
        self.req.progress.update(
            t=tick.t, residual_px=self.residual, tracking_px=tracking, ticks=self.ticks
        )
        tel = self.ctx.telemetry
        if tel.enabled:
            assert tick.measured is not None and tick.ref_now is not None
            last = self._last_tick
            period = None if last is None else (tick.start - last) * 1e3
            tel.tick(
                self.ctx.stats.ticks,
                tick.start,
                self.cameras,
                tick.measured,
                tick.ref_now,
                self.q_cmd,
                tracking,
                period,
                tick.late * 1e3,
                tick.joints,
            )
            self._ref_now = (tick.ref_now, list(self.active))
        self._last_tick = tick.start


def check_reachable(
    reference: FloatArray,
    est: jacobian.JacobianEstimate,
    start: FloatArray,
    goal: FloatArray,
    converge_px: float | None,
) -> None:
    """Refuse an affine goal that no joint motion reaches, before the robot moves.

    The first-order part of the goal outside J's range is what the servo would be left
    with; beyond ``converge_px`` it could never settle. The 5 % allowance is for J's
    curvature: goals taught by showing read up to 3.4 % on a 69 px move.

    Raises:
        TargetUnreachable: with the unreachable and total move lengths (px).
    """
    off_px, move_px = control.unreachable_part(reference, start, goal, est.jacobian, est.pinv)
    limit = max(converge_px or _REACH_FLOOR_PX, _REACH_FRACTION * move_px)
    if off_px > limit:
        raise TargetUnreachable(
            f"the goal is not a motion the marker can make: {off_px:.2f} px of the "
            f"{move_px:.2f} px move is outside what any joint motion produces (limit "
            f"{limit:.2f} px). Several cameras' goals must agree (the same image shift "
            "in two cameras is rarely a rigid motion); teach the pose by showing instead",
            unreachable_px=off_px,
            move_px=move_px,
            limit_px=limit,
        )


def compose_relative(start: FloatArray, rel: FloatArray) -> FloatArray:
    """Goal = exp(rel)·exp(start) per camera, back in algebra coordinates (6k)."""
    out = []
    for i in range(0, start.size, 6):
        out.append(lie.log(lie.compose(lie.exp(rel[i : i + 6]), lie.exp(start[i : i + 6]))))
    return np.concatenate(out)


def _points(m: Measurement | None) -> FloatArray:
    assert m is not None and m.points is not None
    return m.points


def _marker_lost(m: Measurement | None) -> bool:
    return m is None or m.raw is None


def _rows(v: FloatArray, active: list[int]) -> FloatArray:
    if 6 * len(active) == v.size:
        return v  # every camera in use (the indices are distinct): nothing to pick
    return np.concatenate([v[6 * i : 6 * i + 6] for i in active])


def _restrict(est: jacobian.JacobianEstimate, rows: list[int]) -> jacobian.JacobianEstimate:
    """The estimate restricted to some cameras' rows (graceful degradation)."""
    return jacobian.JacobianEstimate(
        jacobian=est.jacobian[rows],
        sigma=est.sigma[rows],
        weighting=est.weighting,
        damping=est.damping,
        q0=est.q0,
        excitation=est.excitation,
        movements=est.movements,
    )
