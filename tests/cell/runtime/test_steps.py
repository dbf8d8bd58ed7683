"""The step interpreter on the simulated cell: typed steps, refused by step and field before
the job, run in order; a move passes through its via points."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.core.errors import ConfigError, NotCalibrated, RequestInvalid, TargetUnknown
from cell.runtime.coordinator import CellRuntime
from cell.runtime.pipeline import Measurement
from cell.runtime.steps import MoveStep, ReleaseStep, Via, check_ready, check_steps, parse_steps
from tests.cell.runtime.simcell import RENDER_WORKERS, run


def test_unknown_or_no_steps_are_refused_before_the_job() -> None:
    with pytest.raises(ConfigError, match="at least one step"):
        check_steps([])
    with pytest.raises(ConfigError, match=r"step 2: unknown step 'dance'; known: calibrate"):
        check_steps([{"step": "wait", "seconds": 0.1}, {"step": "dance"}])


@pytest.mark.parametrize(
    ("step", "message", "field"),
    [
        ({"step": "wait", "seconds": -1}, r"step 1 \(wait\): field 'seconds': .*0", "seconds"),
        ({"step": "grip", "force": 3}, r"step 1 \(grip\): field 'force': Extra inputs", "force"),
        (
            {"step": "move", "target": "a", "via": [{"target": "b", "affine": [0.0] * 12}]},
            r"step 1 \(move\): field 'via.0': give exactly one of target, affine",
            "via.0",
        ),
        (
            {"step": "move", "target": "a", "via": [{"target": "b", "share": 1.5}]},
            r"field 'via.0.share'",
            "via.0.share",
        ),
        ({"step": "jog"}, r"step 1 \(jog\): field '\(the step\)': give exactly one", "(the step)"),
    ],
)
def test_a_bad_step_names_its_index_kind_and_field(
    step: dict[str, Any], message: str, field: str
) -> None:
    with pytest.raises(ConfigError, match=message) as e:
        parse_steps([step])
    assert e.value.details["step"] == 1 and e.value.details["field"] == field


def test_steps_are_typed_with_their_defaults() -> None:
    move, release = parse_steps(
        [
            {"step": "move", "target": "a", "via": [{"affine": [1.0] * 12, "share": 0.3}]},
            {"step": "release"},
        ]
    )
    assert isinstance(move, MoveStep) and isinstance(release, ReleaseStep)
    assert move.via == [Via(affine=[1.0] * 12, share=0.3)]
    assert (move.duration_s, move.profile) == (3.0, "min_jerk")


def test_readiness_needs_every_target_taught_before_its_move() -> None:
    known = {"a"}.__contains__
    steps = parse_steps(
        [
            {"step": "teach", "name": "b"},
            {"step": "move", "target": "a", "via": [{"target": "b"}]},
            {"step": "move", "target": "a", "via": [{"target": "c"}]},
        ]
    )
    with pytest.raises(TargetUnknown, match=r"step 3 \(move\): field 'via.0.target'.*'c'") as e:
        check_ready(steps, known=known, calibrated=True)
    assert e.value.details["field"] == "via.0.target"
    check_ready(steps[:2], known=known, calibrated=True)
    with pytest.raises(NotCalibrated, match=r"step 1 \(teach\) needs a calibration"):
        check_ready(steps[:2], known=known, calibrated=False)
    check_ready(
        parse_steps([{"step": "calibrate"}, *[s.model_dump() for s in steps[:2]]]),
        known=known,
        calibrated=False,
    )


VIA_DELTA_DEG = [-3.0, 2.0, 0.0, 0.0, 0.0, -5.0]


def test_a_steps_job_passes_through_its_via_point_and_reports_each_steps_result(
    db: Path,
) -> None:
    async def scenario(rt: CellRuntime) -> dict[str, Any]:
        seen: list[Measurement] = []
        put = rt.measurements.put

        def record(m: Measurement) -> None:
            if rt._job is not None and rt._job.progress.get("kind") == "move":
                seen.append(m)
            put(m)

        job = rt.start_steps(
            [
                {"step": "jog", "delta_deg": VIA_DELTA_DEG},
                {"step": "teach", "name": "b"},
                {"step": "jog", "delta_deg": [-x for x in VIA_DELTA_DEG]},
                # out to b and back: the goal is where the move starts
                {"step": "move", "relative": [0.0] * 12, "via": [{"target": "b"}]},
                {"step": "release"},
                {"step": "wait", "seconds": 0.2},
            ]
        )
        rt.measurements.put = record  # type: ignore[method-assign]
        rec = await rt.wait_job(job.id)
        assert rec.state == "succeeded", rec.error
        return {"result": rec.result, "seen": seen, "b": rt.store.get_target("b")}

    # a shorter settle than the default, and the cameras rendered side by side: quicker
    out = run(scenario, db, render_workers=RENDER_WORKERS, settle_s=1.0)
    steps = out["result"]["steps"]
    assert len(steps) == 6
    assert steps[0]["joints_deg"][5] == pytest.approx(-5.0, abs=0.05)
    assert steps[1] == {"name": "b"}
    assert steps[3]["residual_px"] < 0.5 and steps[3]["cameras"] == ["left", "right"]
    assert steps[4]["closed"] is False
    assert steps[5] == {"waited_s": 0.2}
    b = out["b"]
    for c, cam in enumerate(b.cameras):
        path = np.stack([m.points for m in out["seen"] if m.camera == cam and m.points is not None])
        # the marker's worst dot against the via point's image (px): at its closest pass,
        # and at the move's two ends (home)
        off_b = np.linalg.norm(path - np.asarray(b.points[c]), axis=2).max(axis=1)
        assert off_b.min() < 1.0 and min(off_b[0], off_b[-1]) > 10.0, (cam, off_b.min())


def test_via_shares_that_leave_the_goal_no_time_are_refused_by_step() -> None:
    steps = parse_steps(
        [{"step": "move", "target": "a", "via": [{"target": "a", "share": 0.5}] * 2}]
    )
    with pytest.raises(RequestInvalid, match=r"step 1 \(move\): field 'via': .* add up to 1"):
        check_ready(steps, known={"a"}.__contains__, calibrated=True)
