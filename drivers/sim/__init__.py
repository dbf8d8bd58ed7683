"""The simulated cell (thesis §2.4, the "Virtual Robot") in pybullet.

An IRB 2000-class arm with a gripper and the thesis's marker, a table with dice, and any
number of cameras, on a virtual clock. ``SimCell.from_scene(None)`` builds the default
cell; ``cell.robot`` and ``cell.cameras[name]`` are its ``RobotDriver`` and ``Camera``.
"""

from drivers.sim.driver import SimCamera, SimRobot
from drivers.sim.model import IRB2000, ArmParameters, forward_kinematics, inverse_kinematics
from drivers.sim.scene import (
    CameraConfig,
    ObjectConfig,
    RobotConfig,
    SceneConfig,
    TableConfig,
    load_scene,
    parse_scene,
)
from drivers.sim.timing import PHYSICS_HZ
from drivers.sim.world import SimCell

__all__ = [
    "IRB2000",
    "PHYSICS_HZ",
    "ArmParameters",
    "CameraConfig",
    "ObjectConfig",
    "RobotConfig",
    "SceneConfig",
    "SimCamera",
    "SimCell",
    "SimRobot",
    "TableConfig",
    "forward_kinematics",
    "inverse_kinematics",
    "load_scene",
    "parse_scene",
]
