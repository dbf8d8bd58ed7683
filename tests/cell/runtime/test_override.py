"""The speed override on the simulated cell, on virtual time: jogs and a servo move.

The set-points are recorded as the driver receives them (``StreamLog``, the fault tests'
``RecordingRobot`` that also keeps each streamed q), and each tick as the motion loop
saw it (its trajectory time τ and rate s) through the loop's ``on_tick``.
"""

from __future__ import annotations

import functools
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.core.override import RAMP_S
from cell.core.types import FloatArray
from cell.runtime.coordinator import CellRuntime
from cell.runtime.motion_loop import JointTrajectoryController, LoopTick
from tests.cell.runtime.simcell import SMALL_CAMERAS, run, target_pose, truth
from tests.faults.conftest import RecordingRobot
from tools.bench.runtime import tool_error

H = 1.0 / 50.0  # the built-in control rate's period (s)


class StreamLog(RecordingRobot):
    """The real driver, every streamed set-point (rad) kept in order."""

    def __init__(self, inner: Any) -> None:
        super().__init__(inner)
        self.q: list[FloatArray] = []

    async def stream(self, q: FloatArray) -> None:
        self.q.append(np.asarray(q, dtype=float).copy())
        await super().stream(q)


@dataclass
class Jog:
    """One jog as the loop ran it: per tick τ, s, the path's reference at τ, the set-point."""

    tau: list[float] = field(default_factory=list)
    rate: list[float] = field(default_factory=list)
    ref: list[FloatArray] = field(default_factory=list)
    q: list[FloatArray] = field(default_factory=list)
    duration: float = 0.0  # the path's length at 100 % (s)

    def path_ticks(self) -> int:
        """Ticks until τ reached the path's end."""
        return sum(1 for t in self.tau if t < self.duration)

    def velocity(self) -> FloatArray:
        """The streamed set-points' velocity per tick (rad/s), from rest."""
        q = np.asarray(self.q)
        return np.diff(q, axis=0, prepend=q[:1]) / H


async def _jog(rt: CellRuntime, log: StreamLog, delta_deg: list[float], change: Any) -> Jog:
    """Jog by ``delta_deg``, calling ``change(tick)`` on every tick (to set the override)."""
    out = Jog()

    def on_tick(tick: LoopTick) -> None:
        ctl = rt.motion.controller
        assert isinstance(ctl, JointTrajectoryController)
        out.duration = ctl.duration
        out.tau.append(tick.tau)
        out.rate.append(tick.rate)
        out.ref.append(ctl.reference(tick.tau))
        change(tick)

    first = len(log.q)
    rt.motion.ctx.on_tick = on_tick
    try:
        await rt.jog(delta_deg=delta_deg)
    finally:
        rt.motion.ctx.on_tick = None
    out.q = log.q[first:]
    assert len(out.q) == len(out.tau)  # one set-point streamed per tick
    return out


def _recorded(rt: CellRuntime) -> StreamLog:
    log = StreamLog(rt.robot)
    log.now = rt.clock.now
    rt.robot = log
    return log


def test_30_percent_stretches_a_jog_by_1_over_0_3_and_exceeds_no_limit(tmp_path: Path) -> None:
    async def scenario(rt: CellRuntime) -> tuple[Jog, Jog, Any, FloatArray, FloatArray]:
        log = _recorded(rt)
        full = await _jog(rt, log, [20.0, -10.0, 0.0, 0.0, 0.0, 0.0], lambda _t: None)
        at_full = (await rt.robot.state()).q.copy()
        rt.set_override(30)
        slow = await _jog(rt, log, [-20.0, 10.0, 0.0, 0.0, 0.0, 0.0], lambda _t: None)
        back = (await rt.robot.state()).q.copy()
        return full, slow, rt.limits, at_full, back

    # the jogs streamed through the loop, where the override scales the path as it runs
    full, slow, limits, at_full, back = run(
        scenario, tmp_path / "cell.db", SMALL_CAMERAS, joint_moves="stream"
    )
    speed = np.minimum(np.full(6, math.radians(30.0)), limits.max_speed)  # control's speed
    assert slow.rate == [0.3] * len(slow.rate)  # started at 30 %: no ramp
    assert slow.duration == pytest.approx(full.duration)  # the same path, only slower
    assert slow.path_ticks() == pytest.approx(full.path_ticks() / 0.3, abs=2)
    v_full, v_slow = full.velocity(), slow.velocity()
    peak_full, peak_slow = np.abs(v_full).max(axis=0), np.abs(v_slow).max(axis=0)
    assert peak_full[0] > 0.9 * speed[0]  # the jog at 100 % uses its speed
    assert peak_slow[:2] == pytest.approx(0.3 * peak_full[:2], rel=0.03)
    for v in (v_full, v_slow):
        assert (np.abs(v) <= speed + 1e-9).all()
        assert (np.abs(np.diff(v, axis=0)) <= limits.max_accel * H + 1e-6).all()
    assert (np.abs(v_slow) <= 0.3 * speed + 1e-9).all()
    # both arrive as precisely: at rest within the jog's tolerance of their targets
    assert np.abs(full.q[-1] - at_full).max() < math.radians(0.05)
    assert np.abs(slow.q[-1] - back).max() < math.radians(0.05)


def test_a_change_mid_move_ramps_the_speed_with_no_velocity_step(tmp_path: Path) -> None:
    async def scenario(rt: CellRuntime) -> tuple[Jog, Any]:
        log = _recorded(rt)

        def change(tick: LoopTick) -> None:
            if tick.index == 20:  # 0.4 s into a 1.25 s path: near its top speed
                rt.set_override(30)

        return await _jog(rt, log, [20.0, 0.0, 0.0, 0.0, 0.0, 0.0], change), rt.limits

    jog, limits = run(scenario, tmp_path / "cell.db", SMALL_CAMERAS, joint_moves="stream")
    rate = np.asarray(jog.rate)
    assert (rate[:21] == 1.0).all()  # the change applies from the next tick on
    ramping = np.flatnonzero((rate > 0.3) & (rate < 1.0))
    assert ramping[0] == 21 and len(ramping) * H <= RAMP_S
    assert (rate[ramping[-1] + 1 :] == 0.3).all()
    assert np.all(np.diff(np.asarray(jog.tau)) > 0.0)
    # The time scaling itself is smooth: the limiter never had to act (the set-points the
    # driver received are the path at τ), and no velocity step exceeds the limiter's bound.
    np.testing.assert_allclose(np.asarray(jog.q), np.asarray(jog.ref), atol=1e-9)
    v = jog.velocity()
    dv = np.abs(np.diff(v, axis=0))
    assert (dv <= limits.max_accel * H + 1e-6).all()
    # A step to 30 % at once would have cut joint 1's speed by 0.7·v in one tick.
    assert dv[:, 0].max() < 0.25 * 0.7 * np.abs(v[20, 0])
    # at 30 % once the ramp is over (a set-point's velocity is its tick's mean: one later)
    assert np.abs(v[ramping[-1] + 2 :, 0]).max() <= 0.3 * math.radians(30.0) + 1e-9


def test_a_servo_move_at_30_percent_takes_1_over_0_3_as_long_and_arrives_as_precisely(
    small_db: Path, small_calibrated_db: Path, tmp_path: Path
) -> None:
    duration = 3.0

    async def move(rt: CellRuntime, percent: int) -> tuple[dict[str, Any], float | None, Any]:
        rt.set_override(percent)
        job = rt.start_move(target="a", duration_s=duration)
        rec = await rt.wait_job(job.id)
        assert rec.state == "succeeded", rec.error
        assert rt._servo is not None
        return rec.result or {}, rt._servo.trajectory_end_s, truth(rt)["tool_pose"]

    # control.timeout_s 6 counts from the trajectory's end in real time (10 s at 30 %), not
    # from its 3 s at 100 %: that would fault at 9 s, before the trajectory had even ended.
    # Each move from the same start (home), on a copy of the same calibrated store.
    runs = []
    for percent in (30, 100):
        copy = tmp_path / f"cell-{percent}.db"
        shutil.copy(small_db, copy)
        runs.append(
            run(
                functools.partial(move, percent=percent),
                copy,
                SMALL_CAMERAS,
                timeout_s=6.0,
                settle_max_s=4.5,
            )
        )
    (slow, t_slow, pose_slow), (full, t_full, pose_full) = runs
    assert t_full == pytest.approx(duration, abs=2 * H)
    assert t_slow == pytest.approx(duration / 0.3, abs=2 * H)
    assert slow["duration_s"] > duration / 0.3 + 3.0 - 2 * H  # then settle_s
    errors = {}
    for name, result, pose in (("30 %", slow, pose_slow), ("100 %", full, pose_full)):
        dp, ang = tool_error(pose, target_pose(small_calibrated_db))
        errors[name] = (result["residual_px"], dp, ang)
        # the targets of the precision tests (test_coordinator's _assert_on_target)
        assert result["residual_px"] < 0.2, errors
        assert dp < 1.0, errors
        assert ang < 0.2, errors
