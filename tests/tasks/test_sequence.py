"""Users' sequence files: loading, parameter substitution and typing, errors that name the
file, the step and the field; ``cell task check``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from cell.core.errors import ConfigError
from cell.runtime.steps import MoveStep, TeachStep, WaitStep
from tasks.registry import TaskParamsInvalid, parse_params
from tasks.sequence import SequenceFile, catalogue, load_sequence, resolve, sequence_task
from tools.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "sequences" / "show_and_return.yaml"


def _write(tmp: Path, doc: dict[str, Any], name: str = "seq.yaml") -> Path:
    path = tmp / name
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return path


def _doc(steps: list[Any], **params: Any) -> dict[str, Any]:
    return {"name": "mine", "params": params, "steps": steps}


def test_the_example_loads_with_its_defaults_substituted() -> None:
    seq, steps = load_sequence(EXAMPLE)
    assert seq.name == "show_and_return" and set(seq.params) == {
        "goal",
        "above",
        "dwell_s",
        "label",
    }
    teach, move, wait = steps[0], steps[1], steps[2]
    assert isinstance(teach, TeachStep) and teach.name == "start_pose"
    assert isinstance(move, MoveStep) and move.via[0].share == 0.6
    assert move.via[0].affine == [0.0, -20.0, 0.0, 0.0, 0.0, 0.0] * 2
    assert isinstance(wait, WaitStep) and wait.seconds == 0.5


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        (
            _doc([{"step": "wait", "seconds": 1}, {"step": "dance"}]),
            r"step 2: unknown step 'dance'",
        ),
        (
            _doc([{"step": "move", "target": "a", "speed": 2}]),
            r"step 1 \(move\): field 'speed': Extra inputs are not permitted",
        ),
        (
            _doc([{"step": "wait", "seconds": "${pause}"}]),
            r"step 1 \(wait\): refers to \$\{pause\}, which is no declared parameter",
        ),
        (
            _doc([{"step": "move", "target": "${t}"}], t={"type": "number", "default": 2.0}),
            r"step 1 \(move\): field 'target': Input should be a valid string",
        ),
        (
            _doc([{"step": "wait", "seconds": "${t}"}], t={"type": "number", "default": "x"}),
            r"params.t.default: Input should be a valid number \(the parameter is a number\)",
        ),
        (
            _doc([{"step": "wait", "seconds": 1}], t={"type": "colour"}),
            r"params.t.type: Input should be 'target'",
        ),
        ({**_doc([{"step": "release"}]), "loop": True}, r": loop: Extra inputs"),
        (_doc([]), r": steps: List should have at least 1 item"),
    ],
)
def test_a_bad_file_is_refused_naming_the_file_and_the_place(
    tmp_path: Path, doc: dict[str, Any], message: str
) -> None:
    path = _write(tmp_path, doc)
    with pytest.raises(ConfigError, match=message) as e:
        load_sequence(path)
    assert e.value.message.startswith(f"sequence {path}: ")
    assert "\n" not in e.value.message


@given(seconds=st.floats(0.0, 3600.0), name=st.from_regex(r"[a-z][a-z0-9_]{0,20}", fullmatch=True))
def test_references_become_typed_values_or_text(seconds: float, name: str) -> None:
    seq = SequenceFile.model_validate(
        _doc(
            [{"step": "wait", "seconds": "${s}"}, {"step": "teach", "name": "at_${n}"}],
            s={"type": "number"},
            n={"type": "string"},
        )
    )
    wait, teach = resolve(seq, {"s": seconds, "n": name})
    assert wait == WaitStep(step="wait", seconds=seconds)
    assert teach == TeachStep(step="teach", name=f"at_{name}")


def test_a_sequence_tasks_params_are_typed_and_each_value_checked_in_its_step() -> None:
    seq = SequenceFile.model_validate(
        _doc([{"step": "wait", "seconds": "${s}"}], s={"type": "number"})
    )
    spec = sequence_task(seq, "seq.yaml")
    assert spec.schema()["required"] == ["s"] and spec.source == "seq.yaml"
    with pytest.raises(TaskParamsInvalid, match="parameter 's': Field required"):
        parse_params(spec, {})
    with pytest.raises(TaskParamsInvalid, match="parameter 's': Input should be a valid number"):
        parse_params(spec, {"s": "1"})
    assert spec.check is not None
    with pytest.raises(TaskParamsInvalid, match=r"'mine': step 1 \(wait\): field 'seconds'"):
        spec.check(None, parse_params(spec, {"s": -1.0}))  # type: ignore[arg-type]


def test_sequences_come_from_the_configured_folders_and_names_stay_unique(tmp_path: Path) -> None:
    _write(tmp_path, _doc([{"step": "release"}]), "a.yaml")
    assert "mine" in catalogue([tmp_path])
    _write(tmp_path, _doc([{"step": "calibrate"}]), "b.yml")
    with pytest.raises(ConfigError, match=r"b.yml: the name 'mine' is taken by .*a.yaml"):
        catalogue([tmp_path])
    with pytest.raises(ConfigError, match=r"tasks.dirs: .* is no folder"):
        catalogue([tmp_path / "nowhere"])


def test_cell_task_check_prints_the_resolved_steps(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["task", "check", str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    shown = yaml.safe_load(out)
    assert shown["steps"][1]["target"] == "${goal}" and shown["steps"][2]["seconds"] == 0.5
    assert "# required at submission: goal" in out
    bad = _write(tmp_path, _doc([{"step": "wait"}]))
    assert main(["task", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert (
        err == f"cell task check: sequence {bad}: step 1 (wait): field 'seconds': Field required\n"
    )
