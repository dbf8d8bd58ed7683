"""``cell bench control``: the control tick the servo loop runs, beside a bare numpy tick.

The tick is timed on a real :class:`cell.runtime.servo_loop.ServoLoop` over two cameras,
stage by stage as its ``run`` calls them: the tick's start (halt latch, loop statistics),
``measure`` (the newest measurement per camera, the affine pose), ``predict`` (the delay
compensation, on a joint history as the loop keeps it), ``step`` (both
trajectory samples, A_ref(t) and A_ref(t + h + Δt), and the controller's law) and the
command's limiter (:func:`cell.core.safety.limit_command`). Only the driver's
``robot.state`` and ``robot.stream`` are left out: that is the robot link's cost
(``cell bench abb``). The watchdogs' stage is timed beside it, as the rest of the tick.

The baseline is the least a tick can do in numpy: e = A_ref − A, one 6×12 product with a
precomputed gain·pseudo-inverse, and a clip, on the same arrays; the ratio says how far
the real tick is from it on this machine, whatever else the machine is doing.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any, cast

import numpy as np

from cell.config import ControlConfig, SafetyConfig
from cell.core import control
from cell.core.jacobian import JacobianEstimate
from cell.core.keepout import KeepOutBox
from cell.core.safety import HaltLatch, SafetyLimits, limit_command
from cell.core.trajectory import AffineTrajectory, split_duration
from cell.core.types import FloatArray, JointState
from cell.runtime.clock import Clock
from cell.runtime.loopstats import LoopStats
from cell.runtime.motion_loop import FollowingBounds, FollowingSupervisor, LoopTick
from cell.runtime.pipeline import Measurement, MeasurementStore
from cell.runtime.servo_loop import Goal, ServoContext, ServoLoop, ServoRequest
from cell.runtime.telemetry import Telemetry, TelemetrySettings
from drivers.base import RobotDriver
from drivers.sim.model import ArmParameters
from tools.bench import time_calls

CAMERAS = ("cam0", "cam1")
_SQUARE = np.array([[-60.0, -30.0], [60.0, -30.0], [40.0, 30.0], [-40.0, 30.0]])


class _TickClock(Clock):
    """A clock held 1.234 s into the move, creeping 1 µs per reading and wrapping every
    10 ms: the ticks sample the trajectory mid-move at ever different times, and the
    measurements stay fresh however long the timing runs."""

    def __init__(self, t: float) -> None:
        self.base = t
        self.t = t

    def now(self) -> float:
        self.t += 1e-6
        if self.t > self.base + 0.01:
            self.t = self.base
        return self.t

    async def sleep_until(self, t: float) -> None:  # pragma: no cover - never awaited here
        raise NotImplementedError("the benchmark calls the tick's stages, not run()")


def build_loop() -> tuple[ServoLoop, Callable[..., FloatArray]]:
    """A servo loop over two cameras, mid-move, with fresh measurements in its store.

    Returns the loop and the tick function that runs its stages once (returns dq).
    """
    rng = np.random.default_rng(0)
    ref = np.stack([_SQUARE + np.array([300.0, 220.0]), _SQUARE * 0.9 + np.array([340.0, 240.0])])
    pts = ref + rng.normal(scale=0.5, size=ref.shape) + np.array([3.0, -2.0])
    jac = rng.normal(size=(12, 6)) * np.tile([300.0, 300.0, 0.5, 0.5, 0.3, 0.3], 2)[:, None]
    est = JacobianEstimate(jacobian=jac, sigma=np.tile([0.05, 0.05, 2e-3, 2e-3, 2e-3, 2e-3], 2))
    cfg = ControlConfig()
    h = 1.0 / cfg.rate_hz
    law_cfg = control.ControlConfig(
        h=h,
        p=4.0,
        i=0.5,
        max_joint_speed=(math.radians(cfg.max_joint_speed_deg_s),) * 6,
    )

    def controller_for(
        est: JacobianEstimate, k: int, rows: list[int] | None = None, p_scale: float = 1.0
    ) -> control.Controller:
        return control.Controller(law_cfg.model_copy(update={"p": law_cfg.p * p_scale}), est)

    arm = ArmParameters()
    lo, hi = arm.limits
    safety = SafetyConfig()
    limits = SafetyLimits(
        lower=lo,
        upper=hi,
        margin=math.radians(safety.joint_margin_deg),
        max_speed=arm.max_speed,
        max_accel=np.full(6, math.radians(safety.max_accel_deg_s2)),
    )
    t0 = 100.0
    clock = _TickClock(t0 + 1.234)
    store = MeasurementStore(list(CAMERAS))
    for c, name in enumerate(CAMERAS):
        t_cap = t0 + 1.2
        store.put(Measurement(name, 1, t_cap, t_cap + 2e-3, pts[c], pts[c], None))
    meter = control.AffinePoseMeter(ref)
    start = meter(pts)
    goal = start + np.tile([25.0, -15.0, 0.1, 0.05, 0.02, -0.01], 2)
    ctx = ServoContext(
        # The robot is never reached: the tick's stages are timed up to the driver's stream.
        robot=cast(RobotDriver, None),
        measurements=store,
        clock=clock,
        limits=limits,
        halt=HaltLatch(),
        stats=LoopStats(h),
        telemetry=Telemetry(TelemetrySettings()),
        control=cfg,
        safety=safety,
        controller_for=controller_for,
        publish=lambda *a, **k: None,
    )
    request = ServoRequest(
        cameras=list(CAMERAS),
        reference=ref,
        estimate=est,
        controller=controller_for(est, 2),
        goal=Goal(goal, None, control.pose_points(ref, goal)),
        start_points=pts,
        duration_s=3.0,
    )
    loop = ServoLoop(ctx, request)
    # What begin() does, without the robot: the trajectory from the start image, t0.
    loop.traj = AffineTrajectory([start, goal], split_duration(3.0, []), profile="min_jerk")
    loop.goal_points = control.pose_points(ref, goal)
    loop._goal_plain = loop.goal_points.tolist()
    loop.q_cmd = np.radians([0.0, 10.0, 10.0, 0.0, 30.0, 0.0])
    loop.t0 = t0

    # The joints' history as the loop keeps it, for the delay compensation's Δq.
    q_now = loop.q_cmd.copy()
    for k in range(20):
        loop.history.append(t0 + 1.0 + 0.02 * k, q_now - np.radians(0.01) * (19 - k))

    js = JointState(q=q_now.copy(), dq=np.zeros(6), t=t0 + 1.2)
    speed = np.full(6, math.radians(cfg.max_joint_speed_deg_s))
    supervisor = FollowingSupervisor(
        FollowingBounds.derive(speed, h, 0.02, math.radians(1.0), math.radians(0.01), 0.3)
    )
    halt = ctx.halt
    # The bench's clock creeps along the trajectory, so the tracking error may grow at every
    # call: the divergence watchdog still runs, its verdict is not wanted here.
    loop.dog.grow_ticks = 2**62
    loop.dog.factor = math.inf

    def tick(rate: float = 1.0) -> FloatArray:
        # What MotionLoop runs each tick between the driver's read and its stream: the
        # halt check, the following-error supervision, the controller's update, the
        # limiter, and the controller's after (watchdogs, report, arrival); ``rate``: the
        # speed override's fraction.
        start = clock.now()
        ctx.stats.tick(start, t0 + 1.234)
        if halt.is_set:
            raise RuntimeError("halted")
        lt = LoopTick(0, t0 + 1.234, start, h, 0.0, 0, js, tau=rate * 1.234, rate=rate)
        supervisor.check(q_now, js.q)
        sp = loop.update(lt, q_now)
        assert sp.q is not None
        cmd = limit_command(limits, q_now, sp.q, loop.v_prev, h, rate)
        loop.after(lt, q_now, start)
        return cmd.q

    return loop, tick


def bench_control(quick: bool = False) -> dict[str, Any]:
    """µs per control tick of the servo loop, k = 2 cameras, beside a bare numpy tick.

    Target: the tick ≤ 100 µs. ``quick`` times shorter batches.
    """
    min_time = 0.05 if quick else 0.2
    loop, tick = build_loop()
    tick()
    assert loop.traj is not None
    traj, law = loop.traj, loop.law
    state = loop.state
    tick()
    probe = loop._tick
    assert probe is not None
    assert probe.points is not None and probe.measured is not None
    points, measured = probe.points, probe.measured
    r0 = traj.sample(1.234)
    r1 = traj.sample(law.feed_forward_time(1.234))
    dq = law.step(state, measured, r0, r1)[0]
    limits, h = loop.ctx.limits, loop.h
    meter = loop.meter

    # The baseline: e = A_ref − A, one 6×12 product, a clip (on the same arrays).
    gain_pinv = 4.0 * h * law.estimate.pinv
    vmax_h = np.full(6, math.radians(30.0) * h)
    q = loop.q_cmd.copy()

    def bare() -> FloatArray:
        dq = gain_pinv @ (r0 - measured)
        return q + np.clip(dq, -vmax_h, vmax_h)

    probe.ref_now = r0

    def watch() -> float:
        return loop.watch(probe)

    def tc(fn: Callable[[], object], clock: Callable[[], float] = time.perf_counter) -> float:
        return time_calls(fn, min_time_s=min_time, clock=clock) * 1e6

    f: dict[str, Any] = {}
    f["tick_us"] = tc(tick)
    f["tick_override_30_us"] = tc(lambda: tick(0.3))
    f["baseline_bare_numpy_tick_us"] = tc(bare)
    f["ratio"] = f["tick_us"] / f["baseline_bare_numpy_tick_us"]
    f["tick_cpu_us"] = tc(tick, time.process_time)
    f["baseline_bare_numpy_tick_cpu_us"] = tc(bare, time.process_time)
    f["ratio_cpu"] = f["tick_cpu_us"] / f["baseline_bare_numpy_tick_cpu_us"]
    f["measure_us"] = tc(lambda: loop.measure(probe))
    f["affine_pose_meter_us"] = tc(lambda: meter(points))
    probe.joints = loop.q_cmd.copy()
    f["delay_compensation"] = loop.compensate
    f["predict_us"] = tc(lambda: loop.predict(probe))
    f["trajectory_sample_us"] = tc(lambda: traj.sample(1.234))
    f["law_step_us"] = tc(lambda: law.step(state, measured, r0, r1))
    f["limit_command_us"] = tc(lambda: limit_command(limits, q, q + dq, loop.v_prev, h))
    # the same with four keep-out boxes (safety.keep_out) that the tick stays clear of
    fenced = dataclasses.replace(limits, keep_out=_far_boxes(q, 4))
    f["limit_command_keep_out_us"] = tc(lambda: limit_command(fenced, q, q + dq, loop.v_prev, h))
    f["watch_us"] = tc(watch)
    f["cameras"] = len(CAMERAS)
    f["target_tick_us"] = 100.0
    print(f"control tick, k=2 (the servo loop's)  : {f['tick_us']:7.2f} µs   (target ≤ 100 µs)")
    print(f"  the same at a 30 % speed override   : {f['tick_override_30_us']:7.2f} µs")
    print(
        f"  baseline: bare numpy tick           : {f['baseline_bare_numpy_tick_us']:7.2f} µs"
        f"   ratio {f['ratio']:.1f}×  (e = A_ref − A, one 6×12 product, a clip)"
    )
    print(
        f"  the same in CPU time                : {f['tick_cpu_us']:7.2f} µs   against "
        f"{f['baseline_bare_numpy_tick_cpu_us']:.2f} µs, ratio {f['ratio_cpu']:.1f}×"
    )
    print(f"  measure (AffinePoseMeter, k=2)      : {f['measure_us']:7.2f} µs")
    print(f"    the meter alone                   : {f['affine_pose_meter_us']:7.2f} µs")
    print(f"  delay compensation (predict, k=2)   : {f['predict_us']:7.2f} µs")
    print(f"  trajectory sample, k=2 (×2 a tick)  : {f['trajectory_sample_us']:7.2f} µs")
    print(f"  law step (vector error, PI)         : {f['law_step_us']:7.2f} µs")
    print(f"  limit_command                       : {f['limit_command_us']:7.2f} µs")
    print(f"    with 4 keep-out boxes             : {f['limit_command_keep_out_us']:7.2f} µs")
    print(f"rest of the tick: the watchdogs' stage: {f['watch_us']:7.2f} µs")
    f.update(_law_variants(quick))
    return f


def _far_boxes(q: FloatArray, n: int) -> tuple[KeepOutBox, ...]:
    """``n`` keep-out boxes 10° beyond ``q`` on one joint each, bounded on every joint."""
    out = []
    for i in range(n):
        lo, hi = q - 0.5, q + 0.5
        lo[i], hi[i] = q[i] + math.radians(10), q[i] + math.radians(30)
        out.append(KeepOutBox(f"box{i}", lo, hi))
    return tuple(out)


def _law_variants(quick: bool) -> dict[str, float]:
    """The law's other forms (affine_pose refit, group error, Broyden), µs per call."""
    from cell.core.control import BroydenConfig, Controller, affine_pose

    min_time = 0.05 if quick else 0.2
    loop, _ = build_loop()
    est = loop.law.estimate
    ref = loop.req.reference
    pts = ref + 0.3
    a_now = affine_pose(ref, pts)
    assert loop.traj is not None
    r0, r1 = loop.traj.sample(1.0), loop.traj.sample(1.02)
    vmax = (1.0,) * 6
    group = Controller(
        control.ControlConfig(h=0.02, p=4.0, max_joint_speed=vmax, error="group"), est
    )
    broyden = BroydenConfig(enabled=True, min_step_rad=1e-9)
    b_ctl = Controller(
        control.ControlConfig(h=0.02, p=4.0, max_joint_speed=vmax, broyden=broyden), est
    )
    b_state = b_ctl.step(b_ctl.initial_state(), a_now, r0, r1, q=np.zeros(6))[1]
    g_state = group.initial_state()
    q_moved = np.full(6, 1e-3)

    def tc(fn: Callable[[], object]) -> float:
        return time_calls(fn, min_time_s=min_time) * 1e6

    f = {
        "affine_pose_refit_us": tc(lambda: affine_pose(ref, pts)),
        "law_step_group_error_us": tc(lambda: group.step(g_state, a_now, r0, r1)),
        "law_step_broyden_update_us": tc(lambda: b_ctl.step(b_state, a_now, r0, r1, q=q_moved)),
    }
    print(f"affine_pose (lie.fit + lie.log), k=2  : {f['affine_pose_refit_us']:7.2f} µs")
    print(f"law step, group error                 : {f['law_step_group_error_us']:7.2f} µs")
    print(f"law step with a Broyden update        : {f['law_step_broyden_update_us']:7.2f} µs")
    return f
