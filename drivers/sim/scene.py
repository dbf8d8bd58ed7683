"""The scene format's old home: everything here now lives in :mod:`drivers.sim.config`."""

from drivers.sim.config import (
    CELL_ONLY_KEYS,
    COLOURS,
    CameraConfig,
    ObjectConfig,
    PlaceConfig,
    RobotConfig,
    SceneConfig,
    TableConfig,
    WorldConfig,
    load_scene,
    parse_scene,
    robot_capsules,
    work_point,
)

__all__ = [
    "CELL_ONLY_KEYS",
    "COLOURS",
    "CameraConfig",
    "ObjectConfig",
    "PlaceConfig",
    "RobotConfig",
    "SceneConfig",
    "TableConfig",
    "WorldConfig",
    "load_scene",
    "parse_scene",
    "robot_capsules",
    "work_point",
]
