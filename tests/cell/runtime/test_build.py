"""Config -> devices: the runtime's one door to the drivers (cell/runtime/build.py)."""

from __future__ import annotations

import pytest

from cell.config import parse_config
from cell.core.errors import ConfigError
from cell.runtime.build import build_cell
from cell.runtime.clock import VirtualClock, WallClock

SOLO = {"name": "solo", "distance": 2.5, "azimuth": 10, "elevation": 10, "resolution": [160, 120]}


@pytest.mark.parametrize(("time", "clock"), [("virtual", VirtualClock), ("wall", WallClock)])
def test_a_simulated_cell_gets_the_configs_cameras_and_clock(time: str, clock: type) -> None:
    cfg = parse_config({"robot": {"time": time, "motion": "instant"}, "cameras": [SOLO]})
    parts = build_cell(cfg)
    try:
        assert list(parts.cameras) == list(parts.detectors) == ["solo"]
        assert isinstance(parts.clock, clock)
        assert parts.sim is not None and parts.robot is parts.sim.robot
        assert parts.sim.scene.world == cfg.world  # the world the config describes
    finally:
        parts.sim.close()


def test_a_driver_this_build_lacks_is_refused_even_in_a_hand_built_config() -> None:
    cfg = parse_config({"cameras": [SOLO]})
    # model_copy skips validation, as code that assembles a config by hand might
    kuka = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"driver": "kuka"})})
    with pytest.raises(ConfigError) as info:
        build_cell(kuka)
    assert info.value.message == "robot.driver: the 'kuka' driver is not part of this build yet"
