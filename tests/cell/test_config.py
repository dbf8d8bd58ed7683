"""The config file: defaults, clear errors with the key named, environment overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from cell.config import load_config, parse_config
from cell.core.errors import ConfigError


def test_defaults_are_the_built_in_cell() -> None:
    cfg = parse_config({})
    assert cfg.driver == "sim" and cfg.time_mode == "virtual"
    assert [c.name for c in cfg.scene().cameras] == ["left", "right"]


@pytest.mark.parametrize(
    ("raw", "key"),
    [
        ({"control": {"rate_hz": 500}}, "control.rate_hz"),
        ({"control": {"speed": 1}}, "control.speed"),
        ({"robot": {"time": "sometimes"}}, "robot.time"),
    ],
)
def test_bad_values_name_the_key(raw: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError, match=key.split(".")[-1]):
        parse_config(raw)


@pytest.mark.parametrize("g", [[], [1.0] * 5, [1.0] * 6 + [0.0] * 6, [-1.0] * 6])
def test_bad_gain_matrix_is_refused_at_load(g: list[float]) -> None:
    with pytest.raises(ConfigError, match=r"control\.gains\.g"):
        parse_config({"control": {"gains": {"g": g}}})


def test_environment_overrides_the_file(tmp_path: Path) -> None:
    path = tmp_path / "cell.yaml"
    path.write_text("control: {rate_hz: 50}\nstore: {path: a.db}\n", encoding="utf-8")
    cfg = load_config(path, env={"CELL_CONTROL_RATE_HZ": "100", "CELL_STORE_PATH": "b.db"})
    assert cfg.control.rate_hz == 100 and cfg.store.path == "b.db"


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("control: [1, 2\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
