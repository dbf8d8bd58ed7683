"""``robot: {driver: abb-egm, ...}`` in a cell config: defaults, refusals, no driver loaded."""

from __future__ import annotations

import pytest

from cell.config import parse_config
from cell.core.errors import ConfigError
from drivers.abb.egm_config import EgmRobotConfig

_CAMERA = {"name": "left", "source": "sim", "distance": 2.5, "azimuth": 0, "elevation": 0}


def test_an_egm_robot_loads_with_its_defaults() -> None:
    cfg = parse_config(
        {"robot": {"driver": "abb-egm", "host": "192.168.125.1"}, "cameras": [_CAMERA]}
    )
    assert isinstance(cfg.robot, EgmRobotConfig)
    assert (cfg.robot.host, cfg.robot.egm_port, cfg.robot.timeout_ms) == (
        "192.168.125.1",
        6510,
        100.0,
    )
    assert cfg.driver == "abb-egm" and cfg.time_mode == "wall"


@pytest.mark.parametrize(
    ("robot", "key"),
    [
        ({"driver": "abb-egm"}, "robot.host"),
        ({"driver": "abb-egm", "host": "10.0.0.2", "egm_port": 70000}, "robot.egm_port"),
        ({"driver": "abb-egm", "host": "10.0.0.2", "timeout_ms": 2}, "robot.timeout_ms"),
        ({"driver": "abb-egm", "host": "10 0 0 2"}, "robot.host"),
        ({"driver": "abb-egm", "host": "10.0.0.2", "rate": 250}, "robot.rate"),
        ({"driver": "abb-egm", "host": "h", "limits_deg": [[0] * 6, [0] * 6]}, "robot"),
    ],
)
def test_bad_egm_keys_are_refused_by_name(robot: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config({"robot": robot, "cameras": [_CAMERA]})
    assert str(info.value.details["key"]).startswith(key)


def test_an_egm_cell_lists_its_cameras() -> None:
    with pytest.raises(ConfigError, match="lists its cameras"):
        parse_config({"robot": {"driver": "abb-egm", "host": "10.0.0.2"}})
