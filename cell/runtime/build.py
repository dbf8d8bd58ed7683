"""From a config to the cell's devices: the robot driver, the cameras and the clock.

The one module of the runtime that imports drivers, and only the drivers that the config
names, on demand: a cell without a simulated part never imports the simulator (pybullet).
Each ``robot.driver`` has a builder here; a driver that this build does not have was
already refused when the config was loaded (:mod:`cell.config`), and is refused again
here, in one sentence, should a config be built by hand.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from cell.config import CellConfig
from cell.core.errors import ConfigError
from cell.core.types import Frame
from cell.runtime.clock import Clock, VirtualClock, WallClock
from cell.runtime.tracking import StageResult, build_detector
from drivers.base import Camera, RobotDriver

__all__ = ["CellParts", "build_cell"]


@dataclass(frozen=True)
class CellParts:
    """What a config builds.

    Attributes:
        robot: the robot driver.
        cameras: camera name -> camera, in the config's order.
        clock: the clock the controller runs on (virtual for a lockstep simulation).
        detectors: camera name -> the tracker stage's detect-and-filter callable.
        sim: the simulated world (ground truth, for the API's ``/sim/truth`` and the
            tools), or None where nothing is simulated.
    """

    robot: RobotDriver
    cameras: dict[str, Camera]
    clock: Clock
    detectors: dict[str, Callable[[Frame], StageResult]]
    sim: Any | None = None


def _build_sim(config: CellConfig) -> CellParts:
    """The simulated robot and its simulated cameras, in one pybullet world."""
    from drivers.sim import SimCell  # imports pybullet: only for a simulated cell

    pacing: Literal["virtual", "realtime"] = (
        "virtual" if config.time_mode == "virtual" else "realtime"
    )
    sim = SimCell(config.scene(), seed=config.seed, pacing=pacing)
    clock: Clock = VirtualClock(sim) if pacing == "virtual" else WallClock(sim.wall_origin)
    cams: dict[str, Camera] = {name: sim.cameras[name] for name in sim.camera_names}
    try:
        detectors = {
            name: build_detector(config, name, camera_rate_hz=cam.rate_hz)
            for name, cam in cams.items()
        }
    except Exception:
        sim.close()  # a refused tracker setting must not leave the world running
        raise
    return CellParts(robot=sim.robot, cameras=cams, clock=clock, detectors=detectors, sim=sim)


def _build_abb(config: CellConfig) -> CellParts:
    """An IRC5 over simple_message; its ``source: sim`` cameras watch a simulated world
    whose arm mirrors the joints the driver reads back (mirror mode)."""
    from drivers.abb.config import AbbRobotConfig
    from drivers.abb.driver import AbbRobot

    assert isinstance(config.robot, AbbRobotConfig)
    origin = time.monotonic()
    robot = AbbRobot(config.robot, time_origin=origin)
    cams: dict[str, Camera] = {}
    sim = None
    if config.simulates:
        from drivers.sim import SimCell  # imports pybullet: only for simulated cameras
        from drivers.sim.mirror import MirrorCamera

        sim = SimCell(config.scene(), seed=config.seed, pacing="virtual")
        cams = {
            name: MirrorCamera(sim, name, robot.latest_joints, origin) for name in sim.camera_names
        }
    try:
        detectors = {
            name: build_detector(config, name, camera_rate_hz=cam.rate_hz)
            for name, cam in cams.items()
        }
    except Exception:
        if sim is not None:
            sim.close()
        raise
    return CellParts(
        robot=robot, cameras=cams, clock=WallClock(origin), detectors=detectors, sim=sim
    )


#: robot.driver -> builder. A camera source other than the robot's own comes with the
#: drivers that add one (issue #15); the simulated robot brings its simulated cameras, and
#: a real one may be watched by simulated cameras (mirror mode).
_BUILDERS: dict[str, Callable[[CellConfig], CellParts]] = {"sim": _build_sim, "abb": _build_abb}
#: robot.driver -> the camera sources its builder takes.
_SOURCES: dict[str, tuple[str, ...]] = {"sim": ("sim",), "abb": ("sim",)}


def build_cell(config: CellConfig) -> CellParts:
    """Build the robot driver, the cameras and the clock that ``config`` describes.

    Raises:
        ConfigError: the config names a driver or a camera source this build lacks.
    """
    builder = _BUILDERS.get(config.driver)
    if builder is None:
        raise ConfigError(
            f"robot.driver: the {config.driver!r} driver is not part of this build yet",
            key="robot.driver",
        )
    for i, cam in enumerate(config.cameras):
        if cam.source not in _SOURCES.get(config.driver, ()):
            raise ConfigError(
                f"cameras[{i}].source: a {cam.source!r} camera with a {config.driver!r} "
                "robot is not part of this build yet",
                key=f"cameras[{i}].source",
            )
    return builder(config)
