"""Bad config files, fuzzed: whatever a file holds, ``load_config`` gives a CellConfig or a
``ConfigError`` that names the file, never an exception of another kind."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cell.config import CellConfig, EnvOverrides, load_config, parse_config
from cell.core.errors import ConfigError
from tests.mutate import mutated

_CAMERA = {"name": "left", "source": "sim", "position": [3.2, -0.96, 1.3]}
# Valid configs of each kind of cell, every default filled in, to start the mutations from.
BASES: list[dict[str, Any]] = [
    parse_config(raw).model_dump(mode="json")
    for raw in (
        {},
        {"robot": {"driver": "abb"}, "cameras": [_CAMERA]},
        {"robot": {"driver": "abb-egm", "host": "127.0.0.1"}, "cameras": [_CAMERA]},
        {"cameras": [{"name": "left", "source": "replay", "path": "rec"}]},
        {"cameras": [{"name": "left", "source": "opencv", "device": 0}]},
    )
]
FUZZ = settings(
    max_examples=40, deadline=None, database=None, suppress_health_check=list(HealthCheck)
)


def _load(content: bytes) -> CellConfig | None:
    """``load_config`` of a file holding ``content``; None for a ConfigError naming it."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cell.yaml"
        path.write_bytes(content)
        try:
            return load_config(path, env={})
        except ConfigError as exc:
            assert str(path) in exc.message, exc.message
            assert exc.message.strip() and "\n" not in exc.message.strip(), exc.message
            return None


def test_the_bases_load() -> None:
    for base in BASES:
        assert _load(yaml.safe_dump(base).encode()) is not None


@FUZZ
@given(st.sampled_from(BASES).flatmap(mutated))
def test_a_mutated_config_loads_or_is_refused_with_a_config_error(doc: Any) -> None:
    _load(yaml.safe_dump(doc, allow_unicode=True).encode("utf-8"))


@FUZZ
@given(st.text(max_size=200))
def test_any_text_loads_or_is_refused_with_a_config_error(text: str) -> None:
    _load(text.encode("utf-8", "surrogatepass"))


@FUZZ
@given(st.binary(max_size=200))
def test_any_bytes_load_or_are_refused_with_a_config_error(data: bytes) -> None:
    _load(data)


@FUZZ
@given(
    st.dictionaries(
        st.sampled_from([EnvOverrides.variable(f) for f in EnvOverrides.model_fields]),
        st.text(max_size=12),
        max_size=3,
    )
)
def test_any_environment_loads_or_is_refused_naming_the_variable(env: dict[str, str]) -> None:
    try:
        load_config(None, env=env)
    except ConfigError as exc:
        assert any(var in exc.message for var in env), exc.message
