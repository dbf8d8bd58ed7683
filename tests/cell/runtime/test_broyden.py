"""Online refinement in the servo loop (thesis §5.4): the secant over the joint motion that
happened, and the refined Jacobian stored as the active calibration."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from cell.core import control, jacobian
from cell.runtime.coordinator import CellRuntime
from cell.runtime.servo_loop import Goal, ServoRequest
from tests.cell.runtime.simcell import SMALL_CAMERAS, run


class RecordingController(control.Controller):
    """The real law, recording the joint reading and the dq of every step."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.calls: list[tuple[np.ndarray | None, np.ndarray]] = []

    def step(
        self,
        state: Any,
        measured: Any,
        ref_now: Any,
        ref_next: Any,
        *,
        q: Any = None,
        **kw: Any,
    ) -> Any:
        dq, new, info = super().step(state, measured, ref_now, ref_next, q=q, **kw)
        self.calls.append((None if q is None else np.array(q, dtype=float), dq.copy()))
        return dq, new, info


def test_the_secant_is_taken_over_the_joint_motion_that_happened(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> tuple[RecordingController, float]:
        cal = rt.store.active_calibration()
        assert cal is not None
        est = jacobian.JacobianEstimate.from_dict(cal.estimate["estimate"])
        base = rt._controller(est, 2)
        law = RecordingController(base.config, est)
        target = rt.store.get_target("a")
        assert target is not None
        pts = np.asarray(target.points, dtype=float)
        ref = np.asarray(cal.estimate["reference_points"], dtype=float)
        goal = Goal(control.affine_pose(ref, pts), None, pts)
        req = ServoRequest(
            cameras=cal.cameras,
            reference=ref,
            estimate=est,
            controller=law,
            goal=goal,
            start_points=await rt.stills.fresh_points(cal.cameras),
            duration_s=1.0,
        )
        await rt.servo_loop(req).run()
        return law, float(rt.limits.max_accel[0])

    law, accel = run(scenario, small_db, SMALL_CAMERAS, broyden=True)
    h = 1.0 / 50.0
    assert law.calls, "the law was never stepped"
    qs = [q for q, _ in law.calls]
    assert all(q is not None for q in qs), "the refinement was given no joint reading"
    q_arr = np.asarray(qs)
    moved = np.diff(q_arr, axis=0)
    # the readings move as a limited command can: no faster than the speed limit allows
    assert np.all(np.abs(moved) <= math.radians(30.0) * h * 1.05 + 1e-9)
    # while the controller's own dq, integrated, goes elsewhere: a 1 s move to a pose
    # ~15 deg away asks for more than the acceleration limit gives
    asked = np.sum([dq for _, dq in law.calls[:-1]], axis=0)
    assert accel > 0
    assert float(np.max(np.abs(asked - (q_arr[-1] - q_arr[0])))) > math.radians(0.05)


def test_a_refining_move_stores_the_refined_jacobian_as_the_active_calibration(
    small_db: Path,
) -> None:
    async def scenario(rt: CellRuntime) -> None:
        before = rt.store.active_calibration()
        assert before is not None
        job = rt.start_move(target="a", duration_s=3.0)
        rec = await rt.wait_job(job.id)
        assert rec.state == "succeeded", rec.error
        result = rec.result or {}
        assert result["jacobian_updates"] > 0
        after = rt.store.active_calibration()
        assert after is not None and after.id == result["refined_calibration_id"] != before.id
        assert after.cameras == before.cameras and after.joints == before.joints
        assert after.estimate["reference_points"] == before.estimate["reference_points"]
        j0 = np.asarray(before.estimate["estimate"]["jacobian"])
        j1 = np.asarray(after.estimate["estimate"]["jacobian"])
        assert j1.shape == j0.shape and not np.allclose(j1, j0)
        assert np.linalg.norm(j1 - j0) < 0.5 * np.linalg.norm(j0)  # refined, not replaced
        assert (await rt.status()).calibration_id == after.id
        # the taught target still works with the refined calibration
        back = await rt.wait_job(rt.start_move(target="a", duration_s=1.0).id)
        assert back.state == "succeeded", back.error

    run(scenario, small_db, SMALL_CAMERAS, broyden=True)
