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
from cell.core.types import FloatArray, Frame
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
        urdf: the arm's URDF text, for the telemetry's 3-D view, or None.
    """

    robot: RobotDriver
    cameras: dict[str, Camera]
    clock: Clock
    detectors: dict[str, Callable[[Frame], StageResult]]
    sim: Any | None = None
    urdf: str | None = None


def _build_sim(config: CellConfig) -> CellParts:
    """The simulated robot and its simulated cameras, in one pybullet world."""
    from drivers.sim import SimCell  # imports pybullet: only for a simulated cell
    from drivers.sim.model import urdf

    pacing: Literal["virtual", "realtime"] = (
        "virtual" if config.time_mode == "virtual" else "realtime"
    )
    scene = config.scene()
    sim = SimCell(scene, seed=config.seed, pacing=pacing, render_workers=scene.robot.render_workers)
    clock: Clock = VirtualClock(sim) if pacing == "virtual" else WallClock(sim.wall_origin)
    try:
        real = real_cameras(config, origin=sim.wall_origin)
    except Exception:
        sim.close()
        raise
    cams: dict[str, Camera] = {
        c.name: real[c.name] if c.name in real else sim.cameras[c.name] for c in config.cameras
    }
    try:
        detectors = {
            name: build_detector(config, name, camera_rate_hz=cam.rate_hz)
            for name, cam in cams.items()
        }
    except Exception:
        sim.close()  # a refused tracker setting must not leave the world running
        for cam in real.values():
            cam.close()
        raise
    return CellParts(
        robot=sim.robot,
        cameras=cams,
        clock=clock,
        detectors=detectors,
        sim=sim,
        urdf=urdf(sim.params),
    )


def real_cameras(config: CellConfig, *, origin: float) -> dict[str, Camera]:
    """The config's ``source: opencv`` cameras, opened, on the wall clock whose 0 is the
    ``time.monotonic()`` reading ``origin`` (s).

    Raises:
        DriverUnavailable: a device that cannot be opened.
    """
    from drivers.camera.config import OpenCVCameraConfig

    entries = [(i, c) for i, c in enumerate(config.cameras) if isinstance(c, OpenCVCameraConfig)]
    if not entries:
        return {}
    from drivers.camera.opencv import OpenCVCamera  # imports OpenCV's capture: on demand

    out: dict[str, Camera] = {}
    try:
        for _, c in entries:
            out[c.name] = OpenCVCamera(c, origin=origin)
    except Exception:
        for cam in out.values():
            cam.close()
        raise
    return out


def _build_replay(config: CellConfig) -> CellParts:
    """A replayed cell: every camera plays a recording; the robot never moves."""
    from drivers.camera.config import ReplayCameraConfig
    from drivers.camera.recording import Recording
    from drivers.camera.replay import PlaybackStart, ReplayCamera, ReplayRobot, ReplayTimeline
    from drivers.sim.model import IRB2000

    entries = [c for c in config.cameras if isinstance(c, ReplayCameraConfig)]
    times = {c.time for c in entries}
    recordings = {p: Recording(p) for p in {c.path for c in entries}}
    timeline = ReplayTimeline() if times == {"virtual"} else None
    origin = time.monotonic()
    # keep the cameras of one recording in step: each starts at the recording's first time
    t0 = {
        p: min((r[0].t_capture for n in rec.cameras if (r := rec.records(n))), default=0.0)
        for p, rec in recordings.items()
    }
    starts = {p: PlaybackStart() for p in recordings}  # a recording's cameras play in step
    cams: dict[str, Camera] = {}
    replays = []
    for c in entries:
        cam = ReplayCamera(
            c,
            recordings[c.path],
            timeline=timeline,
            origin=origin,
            t0=t0[c.path],
            start=starts[c.path],
        )
        cams[c.name] = cam
        replays.append(cam)
    clock: Clock = VirtualClock(timeline) if timeline is not None else WallClock(origin)
    detectors = {
        name: build_detector(config, name, camera_rate_hz=cam.rate_hz) for name, cam in cams.items()
    }
    robot = ReplayRobot(replays[0], IRB2000.limits)
    return CellParts(robot=robot, cameras=cams, clock=clock, detectors=detectors)


def _build_abb(config: CellConfig) -> CellParts:
    """An IRC5 over simple_message (the open RAPID server)."""
    from drivers.abb.config import AbbRobotConfig
    from drivers.abb.driver import AbbRobot

    assert isinstance(config.robot, AbbRobotConfig)
    origin = time.monotonic()
    robot = AbbRobot(config.robot, time_origin=origin)
    return _real_robot_cell(config, robot, robot.latest_joints, origin)


def _build_egm(config: CellConfig) -> CellParts:
    """An IRC5 streaming joint references over EGM (UDP, 4 ms)."""
    from drivers.abb.egm_config import EgmRobotConfig
    from drivers.abb.egm_driver import EgmDriver

    assert isinstance(config.robot, EgmRobotConfig)
    origin = time.monotonic()
    robot = EgmDriver(config.robot, time_origin=origin)
    return _real_robot_cell(config, robot, robot.latest_joints, origin)


def _real_robot_cell(
    config: CellConfig,
    robot: RobotDriver,
    joints: Callable[[], FloatArray | None],
    origin: float,
) -> CellParts:
    """A real robot on the wall clock whose 0 is ``origin``; its ``source: sim`` cameras
    watch a simulated world whose arm mirrors ``joints()``, the joints (rad) the driver
    read back last (mirror mode); its ``source: opencv`` cameras watch the real cell."""
    cams: dict[str, Camera] = {}
    sim = None
    if config.simulates:
        from drivers.sim import SimCell  # imports pybullet: only for simulated cameras
        from drivers.sim.mirror import MirrorCamera

        sim = SimCell(config.scene(), seed=config.seed, pacing="virtual")
        cams = {name: MirrorCamera(sim, name, joints, origin) for name in sim.camera_names}
    real: dict[str, Camera] = {}
    try:
        real = real_cameras(config, origin=origin)
        cams = {c.name: real[c.name] if c.name in real else cams[c.name] for c in config.cameras}
        detectors = {
            name: build_detector(config, name, camera_rate_hz=cam.rate_hz)
            for name, cam in cams.items()
        }
    except Exception:
        if sim is not None:
            sim.close()
        for cam in real.values():
            cam.close()
        raise
    return CellParts(
        robot=robot, cameras=cams, clock=WallClock(origin), detectors=detectors, sim=sim
    )


#: robot.driver -> builder. A camera source other than the robot's own comes with the
#: drivers that add one (issue #15); the simulated robot brings its simulated cameras, and
#: a real one may be watched by simulated cameras (mirror mode).
_BUILDERS: dict[str, Callable[[CellConfig], CellParts]] = {
    "sim": _build_sim,
    "abb": _build_abb,
    "abb-egm": _build_egm,
}
#: robot.driver -> the camera sources its builder takes.
_SOURCES: dict[str, tuple[str, ...]] = {
    "sim": ("sim", "opencv"),
    "abb": ("sim", "opencv"),
    "abb-egm": ("sim", "opencv"),
}


def build_cell(config: CellConfig) -> CellParts:
    """Build the robot driver, the cameras and the clock that ``config`` describes.

    A config whose cameras are ``source: replay`` builds a replayed, measurement-only cell
    (its ``robot`` section is not read); ``source: opencv`` cameras join any robot's.

    Raises:
        ConfigError: the config names a driver or a camera source this build lacks.
    """
    check_buildable(config)
    if any(c.source == "replay" for c in config.cameras):
        return _build_replay(config)
    return _BUILDERS[config.driver](config)


def check_buildable(config: CellConfig) -> None:
    """Refuse, before anything opens, a valid config whose parts this build cannot put
    together (a simulated robot that no simulated camera sees, a replay mixed with live
    cameras, ...). ``cell serve`` and ``cell config check`` call it first.

    Raises:
        ConfigError: naming the key.
    """
    sources = [c.source for c in config.cameras]
    if "replay" in sources:
        if (
            set(sources) != {"replay"}
            or len({getattr(c, "time", None) for c in config.cameras}) != 1
        ):
            raise ConfigError(
                "cameras: a replay plays every camera from recordings, all on one time "
                "(wall or virtual); do not mix it with live cameras",
                key="cameras",
            )
        return
    if config.driver not in _BUILDERS:
        raise ConfigError(
            f"robot.driver: the {config.driver!r} driver is not part of this build yet",
            key="robot.driver",
        )
    for i, source in enumerate(sources):
        if source not in _SOURCES.get(config.driver, ()):
            raise ConfigError(
                f"cameras[{i}].source: a {source!r} camera with a {config.driver!r} "
                "robot is not part of this build yet",
                key=f"cameras[{i}].source",
            )
    if config.driver == "sim" and "sim" not in sources:
        raise ConfigError(
            "cameras: a simulated robot needs a simulated camera; real cameras watch a real "
            "robot, or replay a recording (source: replay)",
            key="cameras",
        )
    if "opencv" in sources and config.time_mode == "virtual" and "sim" in sources:
        i = sources.index("opencv")
        raise ConfigError(
            f"cameras[{i}].source: an opencv camera runs on the wall clock; set robot.time: wall",
            key=f"cameras[{i}].source",
        )
