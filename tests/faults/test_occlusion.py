"""The marker is hidden from one of the two cameras (its lens covered: frames still come,
the marker is not in them), during the trajectory and while the move settles, on virtual
time. ``control.degrade`` is the policy: false (the default) holds the robot and faults
until a reset; true carries on with the other camera, reporting ``CAMERA_DROPPED``."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.core.errors import Halted
from cell.core.states import State
from cell.runtime.coordinator import CellRuntime
from tests.cell.runtime.simcell import SMALL_CAMERAS, run, truth, wait_ticks, world

_DURATION_S = 1.0


async def _hide(rt: CellRuntime, phase: str) -> str:
    """Start a move to 'a' and hide the marker from the right camera in ``phase``."""
    job = rt.start_move(target="a", duration_s=_DURATION_S)
    active = rt._job
    assert active is not None
    if phase == "trajectory":
        await wait_ticks(rt, 20)  # 0.4 s into the 1 s trajectory
    else:  # the trajectory has ended: the settle window is filling
        while active.progress.get("t", 0.0) < _DURATION_S + 0.2:
            await asyncio.sleep(0)
    world(rt).set_covered("right", True)
    return job.id


def test_hold_policy_holds_and_faults_until_a_reset(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        for phase in ("trajectory", "settling"):  # one cell: a reset between the two
            job_id = await _hide(rt, phase)
            rec = await rt.wait_job(job_id)
            assert rec.state == "failed" and rec.error is not None, phase
            assert rec.error["code"] == "MARKER_NOT_VISIBLE"
            assert rec.error["message"].startswith("the marker is lost in camera(s) right")
            assert rt.state is State.FAULT
            assert rt.faults[-1].code == "MARKER_NOT_VISIBLE"
            await rt.clock.sleep(0.3)  # braking
            q1 = truth(rt)["joints"].copy()
            world(rt).set_covered("right", False)  # the marker is back: still nothing moves
            await rt.clock.sleep(0.3)
            assert np.allclose(truth(rt)["joints"], q1, atol=1e-6), phase
            with pytest.raises(Halted, match="reset it first"):
                rt.start_move(target="a")
            await rt.reset()
            assert rt.state is State.IDLE

    run(scenario, small_db, SMALL_CAMERAS)


def test_continue_policy_carries_on_with_the_other_camera(small_db: Path) -> None:
    """While settling (the settle average starts afresh on one camera); the trajectory
    phase, and either camera, are in tests/cell/runtime/test_servo_loop.py."""

    async def scenario(rt: CellRuntime) -> dict[str, Any]:
        job_id = await _hide(rt, "settling")
        rec = await rt.wait_job(job_id)
        assert rec.state == "succeeded", rec.error
        assert rt.state is State.IDLE
        dropped = [e.data for e in rt.events.recent() if e.type == "fault"]
        assert [d["code"] for d in dropped] == ["CAMERA_DROPPED"]
        assert "right" in dropped[0]["message"]
        return rec.result or {}

    result = run(scenario, small_db, SMALL_CAMERAS, degrade=True, settle_s=1.0)
    assert result["cameras"] == ["left"]
    assert result["residual_px"] < 0.3  # one camera: see tests/cell/runtime/test_servo_loop.py
