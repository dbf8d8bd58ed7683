"""The step interpreter on the simulated cell: a steps job runs its steps in order."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from cell.core.errors import ConfigError
from cell.runtime.coordinator import CellRuntime
from cell.runtime.steps import check_steps
from tests.cell.runtime.simcell import run


def test_unknown_or_no_steps_are_refused_before_the_job() -> None:
    with pytest.raises(ConfigError, match="at least one step"):
        check_steps([])
    with pytest.raises(ConfigError, match=r"step 2: unknown step 'dance'; known: calibrate"):
        check_steps([{"step": "wait", "seconds": 0.1}, {"step": "dance"}])


def test_a_steps_job_reports_each_steps_typed_result(db: Path) -> None:
    async def scenario(rt: CellRuntime) -> dict[str, Any]:
        job = rt.start_steps(
            [
                {"step": "jog", "delta_deg": [2.0, 0.0, 0.0, 0.0, 0.0, 2.0]},
                {"step": "teach", "name": "b"},
                {"step": "jog", "delta_deg": [-2.0, 0.0, 0.0, 0.0, 0.0, -2.0]},
                {"step": "move", "target": "b", "duration_s": 1.0},
                {"step": "wait", "seconds": 0.2},
            ]
        )
        rec = await rt.wait_job(job.id)
        assert rec.state == "succeeded", rec.error
        assert rt.store.get_target("b") is not None
        return rec.result or {}

    steps = run(scenario, db)["steps"]
    assert len(steps) == 5
    assert steps[0]["joints_deg"][0] == pytest.approx(2.0, abs=0.05)
    assert steps[1] == {"name": "b"}
    assert steps[3]["residual_px"] < 0.2 and steps[3]["cameras"] == ["left", "right"]
    assert steps[4] == {"waited_s": 0.2}
