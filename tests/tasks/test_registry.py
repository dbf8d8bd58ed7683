"""The task registry: lookup, parameter validation, and a task run as a job on the sim."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from cell.core.errors import NotCalibrated, TaskUnknown
from cell.runtime.coordinator import CellRuntime
from tasks.registry import (
    TASKS,
    TaskParamsInvalid,
    TaskSpec,
    library_tasks,
    lookup,
    parse_params,
    start_task,
)
from tests.cell.runtime.simcell import SMALL_CAMERAS, run
from tests.public_names import assert_public_names

SAMPLE = library_tasks("tests.tasks.sample_library")


def test_a_library_package_gives_its_modules_specs_by_name() -> None:
    assert list(SAMPLE) == ["show_and_return"]
    assert isinstance(SAMPLE["show_and_return"], TaskSpec)
    assert all(spec.name == name for name, spec in TASKS.items())


def test_an_unknown_task_names_the_known_ones() -> None:
    with pytest.raises(TaskUnknown, match="no task named 'dance'; known tasks: show_and_return"):
        lookup("dance", SAMPLE)


def test_bad_params_name_the_task_and_the_parameter() -> None:
    spec = SAMPLE["show_and_return"]
    with pytest.raises(TaskParamsInvalid, match="'show_and_return': parameter 'delta_deg'") as e:
        parse_params(spec, {"delta_deg": [1.0, 2.0]})
    assert e.value.code == "VALIDATION_ERROR" and e.value.details["param"] == "delta_deg"
    with pytest.raises(TaskParamsInvalid, match="parameter 'speed'") as e:
        parse_params(spec, {"delta_deg": [0.0] * 6, "speed": 3})
    assert e.value.details["problems"][0]["type"] == "extra_forbidden"
    ok = parse_params(spec, {"delta_deg": [1.0] * 6})
    assert ok.model_dump() == {"delta_deg": [1.0] * 6, "name": "shown", "duration_s": 1.0}


def test_the_check_runs_at_submission_before_any_job(tmp_path: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        with pytest.raises(NotCalibrated, match="calibrate the cell first"):
            start_task(rt, "show_and_return", {"delta_deg": [2.0] * 6}, SAMPLE)
        assert rt.store.list_jobs(10) == []

    run(scenario, tmp_path / "cell.db")


def test_a_task_runs_as_one_job_with_named_progress_and_a_json_result(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> dict[str, Any]:
        params = {"delta_deg": [2.0, 0.0, 0.0, 0.0, 0.0, 2.0], "name": "b"}
        job = start_task(rt, "show_and_return", params, SAMPLE)
        rec = await rt.wait_job(job.id)
        assert rec.state == "succeeded", rec.error
        assert rec.kind == "show_and_return"
        assert rec.request == {"task": "show_and_return", "params": {**params, "duration_s": 1.0}}
        events = [e.data for e in rt.events.recent() if e.type == "job"]
        return {"result": rec.result, "events": events}

    out = run(
        scenario, small_db, SMALL_CAMERAS, settle_s=1.0
    )  # a shorter settle than the default: quicker
    assert out["result"]["taught"] == "b" and out["result"]["residual_px"] < 0.5
    steps = [e["step"] for e in out["events"] if "step" in e]
    assert steps == ["jog_away", "teach", "jog_back", "move"]
    teach = next(e for e in out["events"] if e.get("step") == "teach")
    assert teach["name"] == "b" and teach["state"] == "running"
    assert out["events"][-1]["state"] == "succeeded"


def test_the_registrys_public_names() -> None:
    import tasks.registry

    assert_public_names(
        tasks.registry,
        {
            "TASKS",
            "ProgressFn",
            "TaskParamsInvalid",
            "TaskSpec",
            "library_tasks",
            "lookup",
            "parse_params",
            "start_task",
        },
    )
