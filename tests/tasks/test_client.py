"""tasks.client.Cell against the real server on 127.0.0.1 (simulated cell, virtual time):
the worked example end to end, the tasks listed, and refusals raised with the API's code
before anything moves."""

from __future__ import annotations

import importlib.util
import shutil
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

from tasks.client import Cell, CellApiError
from tests.api.conftest import TOKEN, Server, small_cell_config, start_server

ROOT = Path(__file__).resolve().parents[2]


def _example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("scripted_job", ROOT / "examples/scripted_job.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def server(small_calibrated_db: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A calibrated cell (target 'a' taught) with the example sequences listed."""
    tmp = tmp_path_factory.mktemp("client")
    shutil.copy(small_calibrated_db, tmp / "cell.db")
    # shorter settles and teaches than the defaults, and the cameras at 320×240 (the
    # client's calls are under test, not the precision), keep the test quick
    config = small_cell_config(
        tmp,
        tasks={"dirs": [str(ROOT / "examples/sequences")]},
        control={"settle_s": 1.0},
        calibration={"teach_frames": 30},
    )
    srv = start_server(config)
    yield srv
    srv.client.close()
    srv.thread.stop()


@pytest.fixture
def cell(server: Server) -> Iterator[Cell]:
    with Cell(server.url, TOKEN, poll_s=0.05) as c:
        yield c


def test_refusals_carry_the_apis_code_and_nothing_moves(cell: Cell) -> None:
    before = cell.status()["joints_deg"]
    jobs = cell.request("GET", "/jobs")["jobs"]
    with pytest.raises(CellApiError) as e:
        cell.run_job("dance_party")
    assert (e.value.code, e.value.status) == ("TASK_UNKNOWN", 404)
    assert "show_and_return" in e.value.details["known"]
    with pytest.raises(CellApiError, match="parameter 'goal': Field required") as e:
        cell.run_job("show_and_return", {})
    assert e.value.code == "VALIDATION_ERROR" and e.value.details["param"] == "goal"
    with pytest.raises(CellApiError, match=r"step 2 \(move\): field 'target'.*'nowhere'") as e:
        cell.run_job("show_and_return", {"goal": "nowhere"})
    assert e.value.code == "TARGET_UNKNOWN"
    with pytest.raises(CellApiError, match=r"via point 0.*'nowhere'") as e:
        cell.move("a", via=["nowhere"])
    assert (e.value.code, e.value.status) == ("TARGET_UNKNOWN", 404)
    with pytest.raises(CellApiError) as e:
        cell.move("a", via=[{"target": "a", "share": 0.7}, {"target": "a", "share": 0.3}])
    assert e.value.code == "VALIDATION_ERROR" and "keep their sum below 1" in e.value.message
    assert e.value.status == 422
    with pytest.raises(CellApiError) as e:
        cell.run_steps([{"step": "move", "target": "a", "via": [{"target": "b"}]}])
    assert e.value.code == "TARGET_UNKNOWN" and e.value.details["field"] == "via.0.target"
    assert cell.status()["joints_deg"] == before
    assert cell.request("GET", "/jobs")["jobs"] == jobs
    with Cell("http://127.0.0.1:9", TOKEN) as nowhere, pytest.raises(CellApiError) as e:
        nowhere.status()
    assert e.value.code == "UNREACHABLE"


def test_tasks_lists_the_users_sequences_with_their_parameter_schemas(cell: Cell) -> None:
    listed = {t["name"]: t for t in cell.tasks()}
    seq = listed["show_and_return"]
    assert seq["source"].endswith("examples/sequences/show_and_return.yaml")
    assert seq["params"]["required"] == ["goal"]
    assert seq["params"]["properties"]["dwell_s"]["default"] == 0.5
    assert all(t["source"] == "builtin" for n, t in listed.items() if n != "show_and_return")


def test_the_worked_example_runs_against_the_server(
    cell: Cell, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _example().run(cell)
    assert out["move_residual_px"] < 0.3
    assert out["sequence_steps"] == ["teach", "move", "wait", "release", "move"]
    assert len(out["sequence_residuals_px"]) == 2
    assert all(r < 0.3 for r in out["sequence_residuals_px"])
    printed = capsys.readouterr().out
    assert "step 2/5: move" in printed and "show_and_return: succeeded" in printed
    jobs = cell.request("GET", "/jobs")["jobs"]
    assert [j["kind"] for j in jobs[:2]] == ["show_and_return", "move"]
    assert jobs[0]["request"]["params"]["goal"] == "scripted_pose"
    assert jobs[1]["request"]["via"][0]["share"] == 0.6


def test_a_stop_ends_the_waited_job_with_its_code(cell: Cell) -> None:
    job = cell.run_steps([{"step": "wait", "seconds": 600.0}], wait=False)
    cell.stop("the operator's test stop")
    with pytest.raises(CellApiError) as e:
        cell.wait(job, timeout_s=60.0)
    assert e.value.code == "CANCELLED" and e.value.job is not None
    assert "the operator's test stop" in e.value.message
    assert cell.reset()["state"] == "idle"
