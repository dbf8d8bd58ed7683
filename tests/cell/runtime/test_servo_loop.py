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

from cell.core import jacobian
from cell.core.errors import MoveFault, MoveTimeout
from cell.runtime.coordinator import CellRuntime
from cell.runtime.servo_loop import Goal, ServoLoop, ServoRequest, ServoResult
from tests.cell.runtime.simcell import run, wait_ticks, world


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

    res, progress, moved = run(scenario, db)
    h = 1.0 / 50.0
    settle_ticks = round(1.0 / h)
    # The window opens at the trajectory's end and must fill before the check can pass.
    assert res.ticks >= round(0.5 / h) + settle_ticks - 1
    assert res.cameras == ["left", "right"]
    assert res.residual_px < 0.05
    assert res.duration_s == pytest.approx(res.ticks * h, abs=2 * h)
    assert progress["ticks"] == res.ticks
    assert math.degrees(moved) < 0.2  # the arm only follows the noise when it stays


def test_arrival_averages_noise_but_not_an_offset(db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        loop: ServoLoop = rt.servo_loop(await _request(rt, _stay(), duration_s=0.5))
        await loop.begin()
        n = loop.settle_ticks
        end = loop.duration
        # Zero-mean noise of 0.3 px, well above the 0.05 px bound frame by frame: arrives
        # exactly when the window is full.
        rng = np.random.default_rng(1)
        noise = rng.normal(0.0, 0.3, size=(n, 2, 4, 2))
        noise -= noise.mean(axis=0)
        for i in range(n - 1):
            assert loop.arrival(end + i * loop.h, noise[i]) is None
        settled = loop.arrival(end + (n - 1) * loop.h, noise[-1])
        assert settled is not None and settled < 1e-9

        # A steady 0.1 px offset never averages away: the move times out.
        loop.window.clear()
        offset = np.full((2, 4, 2), 0.1 / math.sqrt(2.0))
        for i in range(n + 5):
            assert loop.arrival(end + i * loop.h, offset) is None
        with pytest.raises(MoveTimeout, match="did not converge") as exc:
            loop.arrival(end + loop.ctx.control.timeout_s + loop.h, offset)
        assert isinstance(exc.value, MoveFault)
        assert exc.value.details["residual_px"] == pytest.approx(0.1)

    run(scenario, db)


def test_a_move_that_cannot_settle_fails_move_timeout_and_faults(db: Path) -> None:
    from cell.core.states import State

    async def scenario(rt: CellRuntime) -> None:
        job = rt.start_move(target="a", duration_s=1.0)
        rec = await rt.wait_job(job.id)
        assert rec.state == "failed"
        assert rec.error is not None and rec.error["code"] == "MOVE_TIMEOUT"
        assert "did not converge within 0.5 s" in rec.error["message"]
        assert rec.error["details"]["residual_px"] > 1e-9
        assert rt.state is State.FAULT
        assert rt.faults[-1].code == "MOVE_TIMEOUT"

    run(scenario, db, converge_px=1e-9, timeout_s=0.5)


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
def test_degraded_mode_carries_on_without_any_one_camera(db: Path, camera: str, phase: str) -> None:
    async def scenario(rt: CellRuntime) -> dict[str, Any]:
        return await _lose(rt, camera, phase, 2.0)

    result = run(scenario, db, degrade=True)
    assert result["cameras"] == [c for c in ("left", "right") if c != camera]
    assert result["residual_px"] < 0.2


def test_degraded_mode_keeps_a_per_camera_gain_matrix(db: Path) -> None:
    g = [1.0, 1.0, 0.8, 0.8, 0.8, 0.8, 0.9, 0.9, 0.7, 0.7, 0.7, 0.7]

    async def scenario(rt: CellRuntime) -> dict[str, Any]:
        return await _lose(rt, "left", "trajectory", 2.0)

    result = run(scenario, db, degrade=True, gains={"g": g})
    assert result["cameras"] == ["right"]
    assert result["residual_px"] < 0.2


def test_a_lost_camera_without_degraded_mode_faults_naming_it(db: Path) -> None:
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

    run(scenario, db)
