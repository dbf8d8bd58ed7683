"""A camera knocked after calibration (the simulated image slid 5 px, as a pan of 5/f rad
slides it): CAMERA_MOVED before any motion, and its calibration and targets stay invalid
until redone; a camera left alone never trips it, whatever the arm's pose. Virtual time,
on the shared 320×240 calibration (``small_db``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cell.core.errors import CameraMoved
from cell.core.states import State
from cell.runtime.coordinator import CellRuntime
from tests.cell.runtime.simcell import SMALL_CAMERAS, run, truth, world


async def _frames(rt: CellRuntime) -> None:
    """Let every camera deliver a frame taken after what the test just changed."""
    await rt.clock.sleep(0.2)


def test_an_unmoved_camera_does_not_trip_whatever_the_arm_pose(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> list[float]:
        assert rt.state is State.IDLE and not rt.faults  # checked at start: nothing found
        shifts = []
        for delta in ([15.0, -10, 10, 20, -15, 30], [-20.0, 12, -8, -25, 20, -40]):
            await rt.jog(delta_deg=delta)  # the arm far from its calibration pose
            await _frames(rt)
            for _cal, shift in rt.camera_guard.compare(rt._latest_images()).values():
                assert shift.found
                shifts.append(shift.shift_px)
            rt.check_cameras()  # raises nothing
            await rt.jog(delta_deg=[-x for x in delta])
        # and a job starts (a short wait: the check is the job's start)
        rec = await rt.wait_job(rt.start_steps([{"step": "wait", "seconds": 0.05}]).id)
        assert rec.state == "succeeded", rec.error
        return shifts

    shifts = run(scenario, small_db, SMALL_CAMERAS)
    assert len(shifts) == 4 and max(shifts) < 0.5, shifts  # the bound is 2 px


def test_a_camera_moved_5px_is_refused_before_any_motion(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        q0 = truth(rt)["joints"].copy()
        world(rt).set_bumped("left", 5.0, 0.0)
        await _frames(rt)
        with pytest.raises(CameraMoved) as err:
            rt.start_move(target="a")
        assert err.value.code == "CAMERA_MOVED"
        assert err.value.details["camera"] == "left"
        assert err.value.details["dx_px"] == pytest.approx(5.0, abs=0.5)
        assert "camera 'left' moved since calibration" in err.value.message
        assert rt._job is None  # no job was made, nothing moved
        assert np.allclose(truth(rt)["joints"], q0, atol=1e-6)
        # a fault of the cell, with its code in /status's faults
        assert rt.state is State.FAULT and rt.faults[-1].code == "CAMERA_MOVED"
        await rt.reset()
        # put back (or not), the calibration stays invalid until it is redone
        world(rt).set_bumped("left", 0.0, 0.0)
        await _frames(rt)
        with pytest.raises(CameraMoved, match="re-calibrated"):
            rt.start_move(target="a")
        with pytest.raises(CameraMoved, match="re-calibrated"):
            rt.start_steps([{"step": "wait", "seconds": 0.05}])
        with pytest.raises(CameraMoved):
            await rt.teach("b")
        assert rt.machine.state is State.IDLE  # known already: refused, not a new fault
        assert np.allclose(truth(rt)["joints"], q0, atol=1e-6)

    run(scenario, small_db, SMALL_CAMERAS)

    # the move is on disk: a restart keeps refusing
    async def after_restart(rt: CellRuntime) -> None:
        with pytest.raises(CameraMoved):
            rt.start_move(target="a")

    run(after_restart, small_db, SMALL_CAMERAS)


@pytest.mark.slow
def test_recalibrating_then_reteaching_clears_it(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        world(rt).set_bumped("right", 0.0, -6.0)
        await _frames(rt)
        with pytest.raises(CameraMoved):
            rt.start_move(target="a")
        await rt.reset()
        rec = await rt.wait_job(rt.start_calibration().id)  # calibrating is never refused
        assert rec.state == "succeeded", rec.error
        rt.check_cameras()  # the new reference is the camera where it is now
        with pytest.raises(CameraMoved, match="target 'a' was taught before camera 'right'"):
            rt.start_move(target="a")
        await rt.teach("a")
        job = rt.start_move(target="a", duration_s=1.0)
        done = await rt.wait_job(job.id)
        assert done.state == "succeeded", done.error
        assert math.isfinite(done.result["residual_px"]) if done.result else False

    run(scenario, small_db, SMALL_CAMERAS)
