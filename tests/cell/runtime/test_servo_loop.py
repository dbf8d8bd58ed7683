"""The servo loop on its own, on the simulated cell's robot, cameras and virtual clock.

The loop is started here the way the coordinator starts it, from a typed request, so its
stages (measure, step, command, watch, arrival) are exercised without a job around them.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.core import control, jacobian
from cell.core.arrival import SettleWindow, pose_covariance, systematic_floor
from cell.core.errors import MoveFault, MoveTimeout
from cell.runtime.coordinator import CellRuntime
from cell.runtime.servo_loop import Goal, ServoLoop, ServoRequest, ServoResult
from tests.cell.runtime.simcell import (
    RENDER_WORKERS,
    SMALL_CAMERAS,
    config,
    run,
    wait_ticks,
    world,
)


async def _request(rt: CellRuntime, goal: Goal, duration_s: float = 1.0) -> ServoRequest:
    cal = rt.store.active_calibration()
    assert cal is not None
    est = jacobian.JacobianEstimate.from_dict(cal.estimate["estimate"])
    ref = np.asarray(cal.estimate["reference_points"], dtype=float)
    return ServoRequest(
        cameras=cal.cameras,
        reference=ref,
        estimate=est,
        controller=rt._controller(est, len(cal.cameras)),
        goal=goal,
        start_points=await rt.stills.fresh_points(cal.cameras),
        duration_s=duration_s,
    )


def _stay() -> Goal:
    """A goal relative to the start pose: stay where the marker is."""
    return Goal(None, np.zeros(12), None)


def test_a_move_to_where_the_marker_is_settles_after_the_window(db: Path) -> None:
    async def scenario(rt: CellRuntime) -> tuple[ServoResult, dict[str, float], float]:
        req = await _request(rt, _stay(), duration_s=0.5)
        q0 = (await rt.robot.state()).q.copy()
        res = await rt.servo_loop(req).run()
        q1 = (await rt.robot.state()).q.copy()
        return res, dict(req.progress), float(np.max(np.abs(q1 - q0)))

    res, progress, moved = run(scenario, db, render_workers=RENDER_WORKERS)
    h = 1.0 / 50.0
    settle_ticks = round(config(db).control.settle_s / h)
    # The window opens at the trajectory's end and must span settle_s before arrival.
    assert res.ticks >= round(0.5 / h) + settle_ticks - 1
    assert res.cameras == ["left", "right"]
    assert res.residual_px < 0.05
    assert res.duration_s == pytest.approx(res.ticks * h, abs=2 * h)
    assert progress["ticks"] == res.ticks
    assert math.degrees(moved) < 0.2  # the arm only follows the noise when it stays


def _fill(loop: ServoLoop, end: float, noise: np.ndarray, offset_q: np.ndarray) -> None:
    """Frames of 30 Hz cameras over the settle window: J·offset plus noise (6k per frame)."""
    est = loop.law.estimate
    win = SettleWindow(est.jacobian, est.sigma, loop.ctx.control.settle_s)
    e = -est.jacobian @ offset_q
    for i, n in enumerate(noise):
        for c in range(2):
            win.add(c, end + i / 30.0, (e + n)[6 * c : 6 * c + 6], loop.q_cmd)
    loop.settle = win


def test_arrival_is_decided_from_the_calibrated_noise(db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        loop: ServoLoop = rt.servo_loop(await _request(rt, _stay(), duration_s=0.5))
        await loop.begin()
        c = loop.ctx.control
        assert c.converge_px is None  # no pixel constant by default
        end = loop.duration
        sigma = loop.law.estimate.sigma
        frames = round(c.settle_s * 30.0)
        rng = np.random.default_rng(1)
        # Frames as noisy as calibration measured (0.1 px per dot on the left camera, 20
        # times the old 0.05 px bound over √90 frames), on the goal: arrives once settle_s
        # has passed.
        noise = rng.normal(size=(frames, 12)) * sigma
        _fill(loop, end, noise, np.zeros(6))
        assert loop.arrival(end + 0.5 * c.settle_s) is None
        assert loop.verdict is not None and "settling" in loop.verdict.reason
        assert loop.arrival(end + c.settle_s) is not None

        # An offset of 10 standard errors of the window never averages away: timeout.
        sd = np.sqrt(np.diag(pose_covariance(loop.law.estimate.jacobian, sigma, frames)))
        offset = np.zeros(6)
        offset[5] = 10.0 * sd[5]
        _fill(loop, end, rng.normal(size=(frames, 12)) * sigma, offset)
        assert loop.arrival(end + c.settle_s) is None
        assert loop.verdict is not None and "standard errors" in loop.verdict.reason
        with pytest.raises(MoveTimeout, match="did not settle") as exc:
            loop.arrival(end + c.timeout_s + loop.h)
        assert isinstance(exc.value, MoveFault)
        assert exc.value.details["noise_px"] > 0.0

    run(scenario, db)


def test_a_move_that_cannot_settle_fails_move_timeout_and_faults(small_db: Path) -> None:
    from cell.core.states import State

    async def scenario(rt: CellRuntime) -> None:
        job = rt.start_move(target="a", duration_s=1.0)
        rec = await rt.wait_job(job.id)
        assert rec.state == "failed"
        assert rec.error is not None and rec.error["code"] == "MOVE_TIMEOUT"
        assert "did not settle within 0.5 s" in rec.error["message"]
        assert rec.error["details"]["residual_px"] > 1e-9
        assert rt.state is State.FAULT
        assert rt.faults[-1].code == "MOVE_TIMEOUT"

    run(scenario, small_db, SMALL_CAMERAS, converge_px=1e-9, timeout_s=0.5)


async def _lose(rt: CellRuntime, camera: str, phase: str, duration_s: float) -> dict[str, Any]:
    """Move to 'a' and cover ``camera`` during the trajectory or while settling."""
    job = rt.start_move(target="a", duration_s=duration_s)
    active = rt._job
    assert active is not None
    if phase == "trajectory":
        await wait_ticks(rt, 20)
    else:  # the trajectory has ended: the settle window is filling
        while active.progress.get("t", 0.0) < duration_s + 0.2:
            await asyncio.sleep(0)
    world(rt).set_covered(camera, True)
    rec = await rt.wait_job(job.id)
    assert rec.state == "succeeded", rec.error
    return rec.result or {}


@pytest.mark.parametrize("phase", ["trajectory", "settling"])
@pytest.mark.parametrize("camera", ["left", "right"])
def test_degraded_mode_carries_on_without_any_one_camera(
    small_db: Path, camera: str, phase: str
) -> None:
    async def scenario(rt: CellRuntime) -> dict[str, Any]:
        return await _lose(rt, camera, phase, 2.0)

    result = run(scenario, small_db, SMALL_CAMERAS, degrade=True)
    assert result["cameras"] == [c for c in ("left", "right") if c != camera]
    # One camera left: arrival accepts what its 4 dots cannot tell from the goal, up to about
    # 4 standard errors of the tracker's 0.05 px accuracy floor (χ², 6 modes, 99 %).
    assert result["residual_px"] < 0.3


def test_degraded_mode_keeps_a_per_camera_gain_matrix(small_db: Path) -> None:
    g = [1.0, 1.0, 0.8, 0.8, 0.8, 0.8, 0.9, 0.9, 0.7, 0.7, 0.7, 0.7]

    async def scenario(rt: CellRuntime) -> dict[str, Any]:
        return await _lose(rt, "left", "trajectory", 2.0)

    result = run(scenario, small_db, SMALL_CAMERAS, degrade=True, gains={"g": g})
    assert result["cameras"] == ["right"]
    assert result["residual_px"] < 0.3  # one camera: as above


def test_a_lost_camera_without_degraded_mode_faults_naming_it(small_db: Path) -> None:
    from cell.core.states import State

    async def scenario(rt: CellRuntime) -> None:
        job = rt.start_move(target="a", duration_s=2.0)
        await wait_ticks(rt, 20)
        world(rt).set_covered("left", True)
        rec = await rt.wait_job(job.id)
        assert rec.state == "failed" and rec.error is not None
        assert rec.error["code"] == "MARKER_NOT_VISIBLE"
        assert rec.error["details"]["cameras"] == ["left"]
        assert rt.state is State.FAULT

    run(scenario, small_db, SMALL_CAMERAS)


def test_a_user_bound_on_the_residual_still_applies(db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        loop: ServoLoop = rt.servo_loop(await _request(rt, _stay(), duration_s=0.5))
        await loop.begin()
        c = loop.ctx.control
        end = loop.duration
        frames = round(c.settle_s * 30.0)
        # Noise-free frames a joint-5 offset off the goal that reads 0.1 px RMS: within the
        # χ² bound's standard errors (the tracker floor), above the user's 0.05 px.
        est = loop.law.estimate
        ref = loop.req.reference
        goal = loop.traj.sample(loop.traj.duration) if loop.traj else None
        assert goal is not None
        offset = np.zeros(6)
        offset[5] = 1e-3
        px = control.rms_px(
            control.pose_points(ref, goal - est.jacobian @ offset) - control.pose_points(ref, goal)
        )
        offset *= 0.1 / px
        win = SettleWindow(est.jacobian, est.sigma, c.settle_s, systematic_floor(ref, 0.05))
        for i in range(frames):
            for cam in range(2):
                e = -est.jacobian @ offset
                win.add(cam, end + i / 30.0, e[6 * cam : 6 * cam + 6], loop.q_cmd)
        loop.settle = win
        assert loop.arrival(end + c.settle_s) is None
        assert loop.verdict is not None and "converge_px" in loop.verdict.reason
        assert loop.verdict.residual_px > 0.05
        _fill(loop, end, np.zeros((frames, 12)), np.zeros(6))
        assert loop.arrival(end + c.settle_s) is not None

    run(scenario, db, converge_px=0.05)


def test_the_residual_is_where_the_window_reads_the_marker_now(db: Path) -> None:
    """The settled residual is the window's frames moved by J to the final set-point.

    Frames seen while the set-point closed a 0.3 px offset read the goal once moved to
    where the arm is now. Before, the residual was the plain mean of the displacements over
    settle_s and reported about half of that approach (0.26 px on the single-camera bench
    for a marker within 0.03 px of its goal).
    """

    async def scenario(rt: CellRuntime) -> tuple[float, float]:
        loop: ServoLoop = rt.servo_loop(await _request(rt, _stay(), duration_s=0.5))
        await loop.begin()
        c = loop.ctx.control
        est = loop.law.estimate
        end = loop.duration
        frames = round(c.settle_s * 30.0)
        win = SettleWindow(est.jacobian, est.sigma, c.settle_s)
        q_now = loop.q_cmd.copy()
        # A joint offset that reads 0.3 px RMS at the start, closed linearly over the window.
        step = np.zeros(6)
        step[5] = 1e-3
        ref = loop.req.reference
        goal = loop.traj.sample(loop.traj.duration) if loop.traj else None
        assert goal is not None
        px = control.rms_px(
            control.pose_points(ref, goal - est.jacobian @ step) - control.pose_points(ref, goal)
        )
        step *= 0.3 / px
        for i in range(frames):
            q_i = q_now - step * (1.0 - i / frames)  # the set-point the frame was seen at
            e = est.jacobian @ (q_now - q_i)  # the marker was off by J·(q_now − q_i)
            for cam in range(2):
                win.add(cam, end + i / 30.0, e[6 * cam : 6 * cam + 6], q_i)
        loop.settle = win
        settled = loop.arrival(end + c.settle_s)
        assert settled is not None
        mean_approach = control.rms_px(
            np.mean(
                [
                    control.pose_points(ref, goal - est.jacobian @ (step * (1.0 - i / frames)))
                    - control.pose_points(ref, goal)
                    for i in range(frames)
                ],
                axis=0,
            )
        )
        return settled, mean_approach

    settled, mean_approach = run(scenario, db)
    assert mean_approach > 0.1  # what the plain mean over the window read
    assert settled < 0.01
