"""The runtime on virtual time against the simulated cell: real renders, real tracker.

One calibration is made per test session and its database is copied for each test, since
the test movements take ~20 s of simulated time. Assertions are on behaviour and on the
precision figures from the simulator's ground truth, never on wall-clock time. The tests
of behaviour alone (refusals, halts, faults, the state machine) run on the cameras at
320×240 (``small_db``, ``SMALL_CAMERAS``); those of precision on the built-in 640×480.
"""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.core.errors import Busy, Halted, LimitViolation, NotCalibrated, TargetUnknown
from cell.core.states import State
from cell.runtime.coordinator import CellRuntime
from cell.runtime.store import Store
from tests.cell.runtime.simcell import (
    RENDER_WORKERS,
    SMALL_CAMERAS,
    run,
    target_pose,
    truth,
    wait_ticks,
    world,
)
from tools.bench.runtime import tool_error


def test_calibration_is_persisted_with_diagnostics(db: Path) -> None:
    store = Store(db)
    cal = store.active_calibration()
    assert cal is not None
    assert cal.cameras == ["left", "right"]
    est = cal.estimate["estimate"]
    assert np.asarray(est["jacobian"]).shape == (12, 6)
    assert len(cal.estimate["reference_points"]) == 2
    assert est["diagnostics"]["rank"] == 6
    assert est["diagnostics"]["condition_number"] < 1000
    store.close()


def _assert_on_target(result: dict[str, Any], pose: np.ndarray, calibrated_db: Path) -> None:
    """The move's residual and the tool's truth error against the taught pose: the targets."""
    dp, ang = tool_error(pose, target_pose(calibrated_db))
    assert result["residual_px"] < 0.2
    assert dp < 1.0, f"tool position error {dp:.3f} mm"
    assert ang < 0.2, f"tool orientation error {ang:.3f} deg"


def test_move_converges_to_taught_target(db: Path, calibrated_db: Path) -> None:
    async def move(rt: CellRuntime) -> tuple[dict[str, Any], np.ndarray]:
        job = rt.start_move(target="a", duration_s=3.0)
        rec = await rt.wait_job(job.id)
        assert rec.state == "succeeded", rec.error
        assert rt.state is State.IDLE
        return rec.result or {}, truth(rt)["tool_pose"]

    result, pose = run(move, db, render_workers=RENDER_WORKERS)
    _assert_on_target(result, pose, calibrated_db)


def test_restart_keeps_calibration_targets_and_jobs(small_db: Path) -> None:
    async def first(rt: CellRuntime) -> str:
        job = rt.start_move(target="a", duration_s=2.0)
        await rt.wait_job(job.id)
        return job.id

    job_id = run(first, small_db, SMALL_CAMERAS)

    async def second(rt: CellRuntime) -> None:
        assert rt.store.get_target("a") is not None
        job = rt.store.get_job(job_id)
        assert job is not None and job.state == "succeeded"
        info = rt.calibration_info()
        assert info.rank == 6

    run(second, small_db, SMALL_CAMERAS)


def test_jog_beyond_limits_is_refused_before_motion(small_db: Path) -> None:
    async def jog(rt: CellRuntime) -> None:
        before = truth(rt)["joints"].copy()
        with pytest.raises(LimitViolation, match="J3"):
            await rt.jog(delta_deg=[0, 0, 70, 0, 0, 0])
        assert np.allclose(truth(rt)["joints"], before)

    run(jog, small_db, SMALL_CAMERAS)


def test_unknown_target_and_uncalibrated(small_db: Path, tmp_path: Path) -> None:
    async def unknown(rt: CellRuntime) -> None:
        with pytest.raises(TargetUnknown, match="no taught target named 'nope'"):
            rt.start_move(target="nope")

    run(unknown, small_db, SMALL_CAMERAS)

    async def uncalibrated(rt: CellRuntime) -> None:
        with pytest.raises(NotCalibrated):
            rt.start_move(target="a")
        with pytest.raises(NotCalibrated):
            await rt.teach("b")

    run(uncalibrated, tmp_path / "empty.db", SMALL_CAMERAS)


def test_second_motion_job_is_busy(small_db: Path) -> None:
    async def busy(rt: CellRuntime) -> None:
        job = rt.start_move(target="a", duration_s=2.0)
        with pytest.raises(Busy):
            rt.start_calibration()
        with pytest.raises(Busy):
            rt.start_move(target="a")
        await rt.wait_job(job.id)

    run(busy, small_db, SMALL_CAMERAS)


def test_halt_stops_within_a_tick_and_latches(small_db: Path) -> None:
    async def halt(rt: CellRuntime) -> None:
        h = 1.0 / rt.config.control.rate_hz
        job = rt.start_move(target="a", duration_s=3.0)
        await wait_ticks(rt, 39)
        q_before = truth(rt)["joints"].copy()
        await wait_ticks(rt, 40)  # 0.8 s into the move: the arm is speeding up
        active = rt._job
        assert active is not None
        ticks_at_halt = active.progress["ticks"]
        qs = [q_before, truth(rt)["joints"].copy()]
        await rt.halt("test stop")
        for _ in range(25):  # the joints, tick by tick, from the halt on
            await rt.clock.sleep(h)
            qs.append(truth(rt)["joints"].copy())
        rec = await rt.wait_job(job.id)
        assert rec.state == "cancelled"
        assert rt.state is State.HALTED
        # Within a tick: the servo loop ran at most the tick under way, no later one.
        assert active.progress["ticks"] - ticks_at_halt <= 1
        # ... and the arm brakes from the first tick on: its joint speed (rad/s) over each
        # tick falls from the halt on, where it was rising, and it is at rest in 0.5 s.
        speed = np.linalg.norm(np.diff(np.asarray(qs), axis=0), axis=1) / h
        assert speed[0] > np.radians(1.0), "the arm was moving when halted"
        assert speed[1] < 0.9 * speed[0]
        assert np.all(np.diff(speed[1:]) <= 1e-9)
        assert speed[-1] < np.radians(1e-3)
        # Once halted, the arm comes to rest and stays there.
        await rt.clock.sleep(1.0)
        q1 = truth(rt)["joints"].copy()
        await rt.clock.sleep(0.5)
        assert np.allclose(truth(rt)["joints"], q1, atol=1e-6)
        with pytest.raises(Halted, match="reset it first"):
            rt.start_move(target="a")
        await rt.reset()
        assert rt.state is State.IDLE

    run(halt, small_db, SMALL_CAMERAS)


def test_lost_marker_holds_and_faults(small_db: Path) -> None:
    async def lost(rt: CellRuntime) -> None:
        job = rt.start_move(target="a", duration_s=3.0)
        await wait_ticks(rt, 20)
        world(rt).set_covered("right", True)
        rec = await rt.wait_job(job.id)
        assert rec.state == "failed"
        assert rec.error is not None and rec.error["code"] == "MARKER_NOT_VISIBLE"
        assert "right" in rec.error["message"]
        assert rt.state is State.FAULT
        await rt.clock.sleep(1.0)
        q1 = truth(rt)["joints"].copy()
        await rt.clock.sleep(0.5)
        assert np.allclose(truth(rt)["joints"], q1, atol=1e-6)

    run(lost, small_db, SMALL_CAMERAS)


def test_stale_camera_holds_and_faults(small_db: Path) -> None:
    async def stale(rt: CellRuntime) -> None:
        job = rt.start_move(target="a", duration_s=3.0)
        await wait_ticks(rt, 20)
        rt.cameras["left"].close()  # the camera is gone: no more frames at all
        rec = await rt.wait_job(job.id)
        assert rec.state == "failed"
        assert rec.error is not None and "left" in rec.error["message"]
        assert "within 150 ms" in rec.error["message"]
        assert rt.state is State.FAULT

    run(stale, small_db, SMALL_CAMERAS)


def test_degraded_mode_carries_on_with_one_camera(db: Path, calibrated_db: Path) -> None:
    async def degrade(rt: CellRuntime) -> dict[str, Any]:
        job = rt.start_move(target="a", duration_s=3.0)
        await wait_ticks(rt, 20)
        world(rt).set_covered("right", True)
        rec = await rt.wait_job(job.id)
        assert rec.state == "succeeded", rec.error
        return rec.result or {}

    result = run(degrade, db, degrade=True)
    assert result["cameras"] == ["left"]
    assert result["residual_px"] < 0.2


def test_wrong_jacobian_diverges_and_is_aborted(small_db: Path) -> None:
    # Corrupt the stored Jacobian: flip its sign, so every correction pushes the wrong way.
    store = Store(small_db)
    cal = store.active_calibration()
    assert cal is not None
    data = cal.estimate
    data["estimate"]["jacobian"] = (-np.asarray(data["estimate"]["jacobian"])).tolist()
    store.save_calibration(cal.cameras, cal.joints, data)
    store.close()

    async def diverge(rt: CellRuntime) -> None:
        job = rt.start_move(target="a", duration_s=3.0)
        rec = await rt.wait_job(job.id)
        assert rec.state == "failed"
        assert rec.error is not None and rec.error["code"] in ("DIVERGED", "LIMIT_VIOLATION")
        assert rt.state is State.FAULT

    run(diverge, small_db, SMALL_CAMERAS)


def test_a_goal_off_the_jacobians_range_is_refused_before_any_motion(db: Path) -> None:
    from cell.core.errors import TargetUnreachable

    async def scenario(rt: CellRuntime) -> None:
        q0 = truth(rt)["joints"].copy()
        shift = [3.0, -2.0, 0.0, 0.0, 0.0, 0.0] * 2  # the same shift in both cameras
        with pytest.raises(TargetUnreachable) as exc:
            rt.start_move(relative=shift, duration_s=1.0)
        assert 0.2 < exc.value.details["unreachable_px"] < 0.3  # what the servo was left with
        # in a steps job the servo's own check fails the step, still before any motion
        job = rt.start_steps([{"step": "move", "relative": shift, "duration_s": 1.0}])
        rec = await rt.wait_job(job.id)
        assert rec.state == "failed" and (rec.error or {}).get("code") == "TARGET_UNREACHABLE"
        assert np.allclose(truth(rt)["joints"], q0, atol=1e-9)

    run(scenario, db)


def test_a_job_cancelled_before_it_starts_ends_cancelled(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        job = rt.start_move(target="a", duration_s=2.0)
        rec = await rt.cancel_job(job.id)  # before the job's task has run at all
        assert rec.state == "cancelled", rec.state
        assert rec.error is not None and rec.error["code"] == "CANCELLED"
        assert rt.state is State.IDLE
        # and the cell takes the next job
        again = await rt.wait_job(rt.start_move(target="a", duration_s=1.0).id)
        assert again.state == "succeeded", again.error

    run(scenario, small_db, SMALL_CAMERAS)


def test_a_job_halted_before_it_starts_ends_cancelled_with_the_halt(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        q0 = truth(rt)["joints"].copy()
        job = rt.start_move(target="a", duration_s=2.0)
        await rt.halt("e-stop pressed")
        rec = await rt.wait_job(job.id)
        assert rec.state == "cancelled", rec.state
        assert rec.error is not None and rec.error["message"] == "e-stop pressed"
        assert rt.state is State.HALTED
        assert np.allclose(truth(rt)["joints"], q0, atol=1e-9)

    run(scenario, small_db, SMALL_CAMERAS)


def test_a_job_that_waits_for_a_jog_and_is_halted_ends_cancelled(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        jog = asyncio.create_task(rt.jog(delta_deg=[10.0, 0, 0, 0, 0, 0]))
        while rt.state is not State.JOGGING:
            await asyncio.sleep(0)
        with pytest.raises(Busy):
            rt.start_move(target="a")
        await rt.halt("stop")
        with pytest.raises(Halted, match=r"the jog was halted \(stop\)"):
            await jog
        assert rt.state is State.HALTED
        with pytest.raises(Halted):
            await rt.jog(delta_deg=[1.0, 0, 0, 0, 0, 0])

    run(scenario, small_db, SMALL_CAMERAS)


def test_a_jog_is_a_motion_of_the_state_machine(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        seen: list[State] = []
        jog = asyncio.create_task(rt.jog(delta_deg=[3.0, 0, 0, 0, 0, 0]))
        while not jog.done():
            seen.append(rt.state)
            st = await rt.status()
            assert st.state == rt.state.value
            await rt.clock.sleep(0.05)
        res = await jog
        assert State.JOGGING in seen
        assert rt.state is State.IDLE
        assert res.joints_deg == pytest.approx(list(np.degrees(truth(rt)["joints"])), abs=1e-6)

    run(scenario, small_db, SMALL_CAMERAS)


def test_a_taught_target_survives_a_recalibration_elsewhere(db: Path, calibrated_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> tuple[dict[str, Any], np.ndarray]:
        old = rt.store.active_calibration()
        assert old is not None
        # calibrate again from another pose: a new reference image
        await rt.jog(delta_deg=[-3.0, 2.0, -2.0, -5.0, -4.0, 4.0])
        cal = await rt.wait_job(rt.start_calibration().id)
        assert cal.state == "succeeded", cal.error
        new = rt.store.active_calibration()
        assert new is not None and new.id != old.id
        assert not np.allclose(
            new.estimate["reference_points"], old.estimate["reference_points"], atol=1.0
        )
        rec = await rt.wait_job(rt.start_move(target="a", duration_s=3.0).id)
        assert rec.state == "succeeded", rec.error
        return rec.result or {}, truth(rt)["tool_pose"]

    result, pose = run(scenario, db, render_workers=RENDER_WORKERS)
    _assert_on_target(result, pose, calibrated_db)


def test_a_taught_goal_matches_cameras_by_name(db: Path) -> None:
    from cell.runtime.calibration import active_calibration
    from cell.runtime.coordinator import taught_goal

    store = Store(db)
    try:
        cal = active_calibration(store, ["left", "right"])
        rec = store.get_target("a")
        assert rec is not None
        goal = taught_goal(rec, cal)
        assert goal.points is not None and goal.affine is not None
        assert np.allclose(goal.points, rec.points)
        # the same image stored in the other camera order gives the same goal
        swapped = dataclasses.replace(
            rec, cameras=rec.cameras[::-1], points=rec.points[::-1], affine=[]
        )
        again = taught_goal(swapped, cal)
        assert again.affine is not None
        assert np.allclose(again.affine, goal.affine) and np.allclose(again.points, goal.points)
        # a target without an image from a camera the calibration uses is refused
        one = dataclasses.replace(rec, cameras=["left"], points=rec.points[:1])
        with pytest.raises(NotCalibrated, match=r"no image from camera\(s\) right"):
            taught_goal(one, cal)
    finally:
        store.close()
