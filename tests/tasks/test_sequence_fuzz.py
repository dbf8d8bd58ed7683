"""Bad sequence files, fuzzed: ``load_sequence`` gives the file's steps or a ``ConfigError``
naming the file in one line; a loaded sequence's parameters are checked at submission with
``TaskParamsInvalid``, and the substituted steps with a clear error, never anything else."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cell.core.errors import ConfigError
from tasks.registry import TaskParamsInvalid, parse_params
from tasks.sequence import load_sequence, sequence_task
from tests.mutate import mutated, values

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE: dict[str, Any] = yaml.safe_load(
    (ROOT / "examples" / "sequences" / "show_and_return.yaml").read_text(encoding="utf-8")
)
# Every step kind and parameter type once, so that the mutations reach each of them.
EVERY_KIND: dict[str, Any] = {
    "name": "every_kind",
    "params": {
        "t": {"type": "target", "default": "a"},
        "j": {"type": "joints", "default": [0, 10, -5, 0, 85, 0]},
        "n": {"type": "integer", "default": 2},
        "b": {"type": "boolean", "default": True},
        "s": {"type": "string"},
        "x": {"type": "number"},
    },
    "steps": [
        {"step": "calibrate"},
        {"step": "jog", "joints_deg": "${j}"},
        {"step": "jog", "delta_deg": [1, 0, 0, 0, 0, "${x}"]},
        {"step": "teach", "name": "${s}_${n}"},
        {"step": "move", "relative": [5, 0, 0, 0, 0, 0], "profile": "ramp"},
        {"step": "grip", "closed": "${b}"},
        {"step": "wait", "seconds": "${x}"},
        {"step": "release"},
    ],
}
FUZZ = settings(
    max_examples=60, deadline=None, database=None, suppress_health_check=list(HealthCheck)
)


def _load(content: bytes) -> Any:
    """The sequence in a file holding ``content``; None for a ConfigError naming it."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "seq.yaml"
        path.write_bytes(content)
        try:
            return load_sequence(path)
        except ConfigError as exc:
            assert exc.message.startswith(f"sequence {path}: "), exc.message
            assert "\n" not in exc.message, exc.message
            return None


def test_the_bases_load() -> None:
    for doc in (EXAMPLE, EVERY_KIND):
        assert _load(yaml.safe_dump(doc).encode()) is not None


@FUZZ
@given(st.sampled_from([EXAMPLE, EVERY_KIND]).flatmap(mutated))
def test_a_mutated_sequence_loads_or_is_refused_with_a_config_error(doc: Any) -> None:
    _load(yaml.safe_dump(doc, allow_unicode=True).encode("utf-8"))


@FUZZ
@given(st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode)))
def test_any_bytes_load_or_are_refused_with_a_config_error(data: bytes) -> None:
    _load(data)


@FUZZ
@given(st.dictionaries(st.sampled_from(["t", "j", "n", "b", "s", "x", "zz"]), values))
def test_any_parameters_are_refused_with_task_params_invalid(params: dict[str, Any]) -> None:
    seq, _ = _load(yaml.safe_dump(EVERY_KIND).encode())
    spec = sequence_task(seq, "every_kind.yaml")
    try:
        parse_params(spec, params)
    except TaskParamsInvalid as exc:
        assert exc.message.startswith("task 'every_kind': parameter ")


def test_a_key_of_newlines_is_named_on_one_line() -> None:
    """Hypothesis found it: an unknown key written as a YAML string of newlines put the
    newlines into the message; the key now shows as its repr."""
    doc = {**EXAMPLE}
    doc["\n\n  "] = None
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "seq.yaml"
        path.write_text(yaml.safe_dump(doc))
        with pytest.raises(ConfigError) as info:
            load_sequence(path)
    assert "\n" not in info.value.message
    assert "'\\n\\n  '" in info.value.message
