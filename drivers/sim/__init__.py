"""The simulated cell (thesis §2.4, the "Virtual Robot") in pybullet.

An IRB 2000-class arm with a gripper and the thesis's marker, a table with dice, and any
number of cameras, on a virtual clock. ``SimCell.from_scene(None)`` builds the default
cell; ``cell.robot`` and ``cell.cameras[name]`` are its ``RobotDriver`` and ``Camera``.

The simulator itself (pybullet) is imported on first use of ``SimCell``, ``SimRobot``,
``SimCamera`` or ``PHYSICS_HZ``, so that reading a config (:mod:`drivers.sim.config`)
does not load it.
"""

from importlib import import_module
from typing import TYPE_CHECKING, Any

from drivers.sim.config import (
    CameraConfig,
    ObjectConfig,
    PlaceConfig,
    RobotConfig,
    SceneConfig,
    TableConfig,
    WorldConfig,
    load_scene,
    parse_scene,
)
from drivers.sim.model import IRB2000, ArmParameters, forward_kinematics, inverse_kinematics

if TYPE_CHECKING:
    from drivers.sim.cell import PHYSICS_HZ, SimCell
    from drivers.sim.driver import SimCamera, SimRobot

# name -> module that defines it: imported lazily, as these pull in pybullet
_LAZY = {
    "PHYSICS_HZ": "drivers.sim.cell",
    "SimCell": "drivers.sim.cell",
    "SimCamera": "drivers.sim.driver",
    "SimRobot": "drivers.sim.driver",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "IRB2000",
    "PHYSICS_HZ",
    "ArmParameters",
    "CameraConfig",
    "ObjectConfig",
    "PlaceConfig",
    "RobotConfig",
    "SceneConfig",
    "SimCamera",
    "SimCell",
    "SimRobot",
    "TableConfig",
    "WorldConfig",
    "forward_kinematics",
    "inverse_kinematics",
    "load_scene",
    "parse_scene",
]
