"""The simulated cell's own config keys: pydantic models, YAML loading, clear errors.

The simulator owns three parts of a cell config (:mod:`cell.config`): ``robot`` when
``robot.driver`` is ``sim`` (:class:`RobotConfig`), each camera whose ``source`` is
``sim`` (:class:`CameraConfig`), and the simulated world, ``world:`` (:class:`WorldConfig`:
objects and the table). A scene file, the simulator's whole input, holds ``robot``,
``cameras`` and ``world`` (or today's top-level ``objects`` and ``table``), each optional:
what a file leaves out comes from the built-in default scene (thesis §2.4 and Fig. 2.4:
three dice on a table, two cameras about 2.5 m from the tool and 45° apart). The keys a
full cell configuration adds (``control``, ``api``, ...) are skipped by :func:`load_scene`,
so one file serves both.

Pure: pydantic, numpy and the arm's geometry (:mod:`drivers.sim.model`,
:mod:`drivers.sim.optics`); importing this module starts no simulator and imports no
pybullet, so a config loads without them.

Units: metres, degrees, pixels, hertz. Positions in the world frame (z up, robot base at
the origin, robot facing +x).

Every problem becomes a ``cell.core.errors.ConfigError`` whose message starts with the
offending key, e.g. ``cameras[1].fov_deg: ...``.
"""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path
from typing import Annotated, Any, Final, Literal

import numpy as np
import yaml
from pydantic import (
    BeforeValidator,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from cell.core.errors import ConfigError
from cell.core.schema import Section, config_error, unique_names
from drivers.sim import model
from drivers.sim.optics import PinholeCamera, look_at_pose, orbit_position

# The sections of a cell config that the simulator does not read (skipped by load_scene).
CELL_ONLY_KEYS: Final = frozenset(
    {"control", "calibration", "safety", "tracker", "api", "telemetry", "store"}
)

DEFAULT_FOV_DEG: Final = 30.0
"""A simulated camera's vertical field of view when its entry gives neither it nor a focal
length (deg)."""

COLOURS: Final[dict[str, tuple[float, float, float]]] = {
    "red": (0.85, 0.08, 0.08),
    "green": (0.10, 0.65, 0.20),
    "blue": (0.10, 0.20, 0.90),
    "yellow": (0.95, 0.85, 0.10),
    "orange": (0.95, 0.50, 0.08),
    "white": (0.92, 0.92, 0.92),
    "black": (0.06, 0.06, 0.06),
    "grey": (0.50, 0.50, 0.50),
    "brown": (0.45, 0.30, 0.18),
    "purple": (0.50, 0.15, 0.60),
    "wood": (0.62, 0.47, 0.32),
}


@cache
def work_point() -> tuple[float, float, float]:
    """The marker's centre at the home pose, world m: what every camera must see."""
    pts = model.marker_points_tool() @ model.forward_kinematics(model.IRB2000.home)[:3, :3].T
    centre = pts.mean(axis=0) + model.forward_kinematics(model.IRB2000.home)[:3, 3]
    return (float(centre[0]), float(centre[1]), float(centre[2]))


def _colour(v: Any) -> Any:
    if isinstance(v, str):
        if v.lower() not in COLOURS:
            raise ValueError(f"unknown colour {v!r}; use one of {', '.join(COLOURS)} or [r, g, b]")
        return COLOURS[v.lower()]
    return v


def _size3(v: Any) -> Any:
    if isinstance(v, int | float) and not isinstance(v, bool):
        return (v, v, v)
    return v


Unit = Annotated[float, Field(ge=0.0, le=1.0)]
Colour = Annotated[tuple[Unit, Unit, Unit], BeforeValidator(_colour)]
Coord = Annotated[float, Field(ge=-20.0, le=20.0, allow_inf_nan=False)]
Vec3 = tuple[Coord, Coord, Coord]
Extent = Annotated[float, Field(ge=0.005, le=0.5)]
Size3 = Annotated[tuple[Extent, Extent, Extent], BeforeValidator(_size3)]


class RobotConfig(Section):
    """``robot:`` the simulated arm's motion model.

    Attributes:
        driver: always ``sim`` in a scene.
        motion: ``dynamic`` (joint servo with speed and acceleration limits and a
            first-order lag) or ``instant`` (the thesis's virtual robot: joints jump to the
            set-point).
        time_constant_s: the lag's time constant, s (dynamic only).
        max_accel_deg_s2: per-joint acceleration limits, deg/s²; default from the table.
        time: ``virtual`` (the cell steps in lockstep with the controller, as fast as the
            CPU allows) or ``wall`` (the simulation follows the wall clock).
        seed: seed of the simulation's random draws (camera noise).
        render_workers: on virtual time, render each camera in a process of its own, the
            cameras due at one moment side by side (wall time always does): the same
            images, faster on several cores for a long run (``cell demo``), ~1–2 s to start.
    """

    driver: Literal["sim"] = "sim"
    time: Literal["virtual", "wall"] = "virtual"
    seed: int = Field(default=0, ge=0, strict=True, description="seed of the camera noise")
    render_workers: bool = Field(
        default=False,
        description="virtual time: render each camera in a worker process, side by side",
    )
    motion: Literal["dynamic", "instant"] = "dynamic"
    time_constant_s: float = Field(default=0.03, ge=0.0, le=1.0)
    max_accel_deg_s2: (
        tuple[
            Annotated[float, Field(gt=0.0, le=1e5)],
            Annotated[float, Field(gt=0.0, le=1e5)],
            Annotated[float, Field(gt=0.0, le=1e5)],
            Annotated[float, Field(gt=0.0, le=1e5)],
            Annotated[float, Field(gt=0.0, le=1e5)],
            Annotated[float, Field(gt=0.0, le=1e5)],
        ]
        | None
    ) = None


class CameraConfig(Section):
    """One entry of ``cameras:``.

    Pose: either ``position`` and ``look_at``, or ``distance``, ``azimuth`` and
    ``elevation`` around ``look_at`` (azimuth from +x towards +y, elevation up from the
    horizontal, deg). ``look_at`` defaults to the marker's home position.
    Intrinsics: ``fov_deg`` (vertical) or ``focal_px``; the principal point is the image
    centre. ``noise_px`` is the standard deviation (px) of each marker dot's image
    position, drawn anew per frame and per dot; ``brightness`` scales the image.
    ``delay_ms`` is the camera's delivery delay: a frame exposed at ``t_capture`` reaches
    the host at ``t_capture + delay_ms`` (as USB and GigE cameras deliver), or when its
    render finishes if that is later (real-time pacing); on virtual time exactly then.
    ``delivery`` (real-time pacing): ``steady``, a constant latency as a triggered camera
    has, at least ``delay_ms`` and long enough for 98 % of the camera's renders (learnt as
    a ratchet, :class:`~drivers.sim.delivery.DeliveryLine`); ``rendered``, each frame as
    soon as drawn (after ``delay_ms``), so its arrival varies with its render time.
    """

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]{1,32}$")
    source: Literal["sim"] = "sim"
    position: Vec3 | None = None
    look_at: Vec3 | None = None
    distance: float | None = Field(default=None, ge=0.3, le=20.0)
    azimuth: float | None = Field(default=None, ge=-360.0, le=360.0)
    elevation: float | None = Field(default=None, ge=-89.0, le=89.0)
    fov_deg: float | None = Field(default=None, ge=2.0, le=120.0)
    focal_px: float | None = Field(default=None, ge=10.0, le=1e5)
    resolution: tuple[
        Annotated[int, Field(ge=16, le=4096)], Annotated[int, Field(ge=16, le=4096)]
    ] = (640, 480)
    rate_hz: float = Field(default=30.0, gt=0.0, le=1000.0)
    noise_px: float = Field(default=0.0, ge=0.0, le=10.0)
    brightness: float = Field(default=1.0, gt=0.0, le=4.0)
    antialias: int = Field(default=3, ge=1, le=4)
    delay_ms: float = Field(default=0.0, ge=0.0, le=1000.0)
    delivery: Literal["steady", "rendered"] = "steady"

    @model_validator(mode="after")
    def _check(self) -> CameraConfig:
        orbit = (self.distance, self.azimuth, self.elevation)
        if self.position is not None and any(v is not None for v in orbit):
            raise ValueError("give either position or distance/azimuth/elevation, not both")
        if self.position is None and any(v is None for v in orbit):
            raise ValueError("needs position, or all of distance, azimuth and elevation")
        if self.fov_deg is not None and self.focal_px is not None:
            raise ValueError("give either fov_deg or focal_px, not both")
        if np.linalg.norm(np.subtract(self.eye(), self.target())) < 0.3:
            raise ValueError("position is closer than 0.3 m to look_at")
        cam = self.pinhole()
        wp = np.array(work_point())
        uv = cam.project(wp)
        if not cam.contains(uv):
            axis = cam.pose[:3, 2]
            to_wp = wp - cam.pose[:3, 3]
            off = math.degrees(math.acos(float(axis @ to_wp) / float(np.linalg.norm(to_wp))))
            raise ValueError(
                f"camera {self.name!r} looks away from the robot: the marker's home position "
                f"({wp[0]:.2f}, {wp[1]:.2f}, {wp[2]:.2f}) m is {off:.0f}° off its optical axis, "
                "outside its field of view"
            )
        return self

    def target(self) -> tuple[float, float, float]:
        """The point the camera looks at, m."""
        return self.look_at if self.look_at is not None else work_point()

    def eye(self) -> tuple[float, float, float]:
        """The camera's position, m."""
        if self.position is not None:
            return self.position
        assert self.distance is not None and self.azimuth is not None
        assert self.elevation is not None
        pos = orbit_position(np.array(self.target()), self.distance, self.azimuth, self.elevation)
        return (float(pos[0]), float(pos[1]), float(pos[2]))

    def focal_length_px(self) -> float:
        """The focal length (px): ``focal_px``, or from ``fov_deg`` (default 30°) over the
        image height."""
        return self.focal_px or PinholeCamera.focal_from_fov(
            self.fov_deg or DEFAULT_FOV_DEG, self.resolution[1]
        )

    def pinhole(self) -> PinholeCamera:
        """The ideal pinhole camera this entry describes."""
        w, h = self.resolution
        f = self.focal_length_px()
        pose = look_at_pose(np.array(self.eye()), np.array(self.target()))
        return PinholeCamera(w, h, f, (w - 1) / 2.0, (h - 1) / 2.0, pose)


class ObjectConfig(Section):
    """One entry of ``objects:``: a dice (a cube the gripper can grasp) or clutter (a box).

    Attributes:
        size_m: edge length (dice) or edge length / [x, y, z] extents (clutter), m.
        color: a colour name or [r, g, b] in 0..1.
        position: the object's centre, m; it must lie over the table, and not below the
            table's top (an object above the top falls onto it).
        yaw_deg: rotation about the vertical, deg.
    """

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]{1,32}$")
    kind: Literal["dice", "clutter"]
    size_m: Size3 = (0.04, 0.04, 0.04)
    color: Colour = COLOURS["green"]
    position: Vec3
    yaw_deg: float = Field(default=0.0, ge=-360.0, le=360.0)

    @model_validator(mode="after")
    def _check(self) -> ObjectConfig:
        if self.kind == "dice":
            if len(set(self.size_m)) != 1:
                raise ValueError("a dice is a cube: give size_m as one edge length")
            if self.size_m[0] > model.IRB2000.max_opening - 0.005:
                raise ValueError(
                    f"size_m: a {self.size_m[0]:.3f} m dice does not fit the gripper, which "
                    f"opens to {model.IRB2000.max_opening:.3f} m"
                )
        return self

    def bounding_radius(self) -> float:
        """Half the object's space diagonal, m."""
        return 0.5 * float(np.linalg.norm(self.size_m))


class TableConfig(Section):
    """``table:`` a rectangular table in front of the robot.

    Attributes:
        position: [x, y] of the table top's centre, m.
        size_m: [x, y] extents of the top, m.
        height_m: height of the top above the floor, m.
    """

    position: tuple[Coord, Coord] = (0.95, 0.0)
    size_m: tuple[
        Annotated[float, Field(ge=0.2, le=5.0)], Annotated[float, Field(ge=0.2, le=5.0)]
    ] = (0.9, 1.4)
    height_m: float = Field(default=0.40, ge=0.1, le=0.6)
    color: Colour = COLOURS["wood"]

    def contains_xy(self, xy: tuple[float, float], half: tuple[float, float]) -> bool:
        """Whether a footprint of half-extents ``half`` centred at ``xy`` lies on the top."""
        return all(
            abs(xy[i] - self.position[i]) + half[i] <= self.size_m[i] / 2 + 1e-9 for i in (0, 1)
        )


def _default_cameras() -> list[CameraConfig]:
    common: dict[str, Any] = {
        "look_at": (0.9, 0.0, 0.8),
        "fov_deg": DEFAULT_FOV_DEG,
        "resolution": (640, 480),
        "rate_hz": 30.0,
    }
    return [
        CameraConfig(name="left", position=(3.2, -0.96, 1.3), noise_px=0.1, **common),
        CameraConfig(name="right", position=(3.2, 0.96, 1.3), **common),
    ]


def _default_objects() -> list[ObjectConfig | PlaceConfig]:
    return [
        ObjectConfig(name="dice1", kind="dice", color=COLOURS["green"], position=(0.9, -0.3, 0.42)),
        ObjectConfig(
            name="dice2",
            kind="dice",
            color=COLOURS["yellow"],
            position=(1.05, 0.05, 0.42),
            yaw_deg=20.0,
        ),
        ObjectConfig(
            name="dice3",
            kind="dice",
            color=COLOURS["orange"],
            position=(0.85, 0.3, 0.42),
            yaw_deg=-35.0,
        ),
        # the tower's base: behind the dice as the cameras see it, so that no die hides it
        PlaceConfig(name="pad", kind="place", position=(0.75, 0.0, 0.40)),
    ]


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


@cache
def robot_capsules() -> tuple[tuple[np.ndarray, np.ndarray, float], ...]:
    """The arm at its home pose as capsules (end, end, radius in m), for placement checks."""
    f = model.joint_frames(model.IRB2000.home)
    pos = [fr[:3, 3] for fr in f]
    elbow = f[2] @ np.array([0.0, 0.0, model.IRB2000.elbow_offset, 1.0])
    tips = f[7] @ np.array([0.0, 0.0, 0.015, 1.0])
    return (
        (np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, model.IRB2000.j2_height]), 0.32),
        (pos[1], pos[2], 0.14),
        (elbow[:3], pos[4], 0.10),
        (pos[4], pos[6], 0.09),
        (pos[6], tips[:3], 0.08),
    )


def _extent(obj: ObjectConfig) -> tuple[float, float, float]:
    """Axis-aligned extents of an object after its yaw, m."""
    sx, sy, sz = obj.size_m
    c, s = abs(math.cos(math.radians(obj.yaw_deg))), abs(math.sin(math.radians(obj.yaw_deg)))
    return (sx * c + sy * s, sx * s + sy * c, sz)


def _footprint(obj: ObjectConfig) -> tuple[float, float]:
    ex, ey, _ = _extent(obj)
    return (ex / 2, ey / 2)


def _rect_circle(table: TableConfig, radius: float) -> bool:
    """Whether the table's top rectangle comes within ``radius`` of the origin."""
    cx, cy = table.position
    hx, hy = table.size_m[0] / 2, table.size_m[1] / 2
    dx = max(abs(cx) - hx, 0.0)
    dy = max(abs(cy) - hy, 0.0)
    return math.hypot(dx, dy) < radius


PAD_SATURATION_MAX: Final = 0.35
"""The most saturation (HSV, 0..1) a pad's colour may have: the dice finder looks for
strongly coloured blobs, so a pale pad is never taken for a die."""


class PlaceConfig(Section):
    """One entry of ``objects:`` of kind ``place``: a thin flat pad on the table where a task
    puts something (the base of a dice tower, say). The pad is a fixed body: rendered, and
    solid (a die put down on it rests on it), but not graspable; its pale colour keeps the
    dice finder from reporting it.

    Attributes:
        position: the centre of the pad's underside, on the table top (z: the table's
            height), m; the pad's top, where a die rests, is ``thickness_m`` higher.
        yaw_deg: the pad's orientation, and the one a die should take there, deg about
            the vertical.
        size_m: the pad's [x, y] extents before its yaw, m.
        thickness_m: the pad's thickness, m.
        color: a colour name or [r, g, b] in 0..1, pale (HSV saturation at most 0.35).
    """

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]{1,32}$")
    kind: Literal["place"]
    position: Vec3
    yaw_deg: float = Field(default=0.0, ge=-360.0, le=360.0)
    size_m: tuple[
        Annotated[float, Field(ge=0.02, le=0.5)], Annotated[float, Field(ge=0.02, le=0.5)]
    ] = (0.08, 0.08)
    thickness_m: float = Field(default=0.005, ge=0.005, le=0.02)
    color: Colour = COLOURS["white"]

    @field_validator("color")
    @classmethod
    def _pale(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        hi, lo = max(v), min(v)
        sat = 0.0 if hi <= 0.0 else (hi - lo) / hi
        if sat > PAD_SATURATION_MAX:
            raise ValueError(
                f"a pad must be pale (HSV saturation at most {PAD_SATURATION_MAX}, this one "
                f"{sat:.2f}) so that the dice finder does not take it for a die"
            )
        return v

    @property
    def top_z(self) -> float:
        """Height of the pad's top face, where a die's bottom rests, m."""
        return self.position[2] + self.thickness_m

    def box(self) -> ObjectConfig:
        """The pad as a box (its centre and extents), for the overlap checks."""
        x, y, z = self.position
        return ObjectConfig(
            name=self.name,
            kind="clutter",
            size_m=(*self.size_m, self.thickness_m),
            position=(x, y, z + self.thickness_m / 2),
            yaw_deg=self.yaw_deg,
        )


WorldObject = Annotated[ObjectConfig | PlaceConfig, Field(discriminator="kind")]


class WorldConfig(Section):
    """``world:`` the simulated world: what simulated cameras see and a simulated robot
    touches. Read wherever the cell simulates something (a simulated robot, or simulated
    cameras watching a real one); a cell that simulates nothing refuses it.

    Attributes:
        objects: dice, clutter and places; default the built-in three dice and a pad.
        table: the table they stand on.
    """

    objects: list[WorldObject] = Field(default_factory=_default_objects, max_length=64)
    table: TableConfig = TableConfig()

    @property
    def bodies(self) -> list[ObjectConfig]:
        """The objects that are simulated bodies (dice and clutter), in file order."""
        return [o for o in self.objects if isinstance(o, ObjectConfig)]

    @property
    def places(self) -> list[PlaceConfig]:
        """The places, in file order."""
        return [o for o in self.objects if isinstance(o, PlaceConfig)]

    @model_validator(mode="after")
    def _check_objects(self) -> WorldConfig:
        names = [o.name for o in self.objects]
        bodies: list[tuple[int, ObjectConfig]] = []
        for i, item in enumerate(self.objects):
            key = f"objects[{i}]"
            if names.count(item.name) > 1:
                raise ValueError(f"{key}.name: object name {item.name!r} is used twice")
            x, y, z = item.position
            if isinstance(item, PlaceConfig):
                if not self.table.contains_xy((x, y), (0.0, 0.0)):
                    raise ValueError(
                        f"{key}.position: place {item.name!r} at ({x:.3f}, {y:.3f}) m is off "
                        f"the table, whose top spans x {self._span(0)} and y {self._span(1)} m"
                    )
                if abs(z - self.table.height_m) > 0.001:
                    where = "inside" if z < self.table.height_m else "above"
                    raise ValueError(
                        f"{key}.position: place {item.name!r} at z {z:.3f} m is {where} the "
                        f"table; a pad lies on the table top, z {self.table.height_m:.3f} m"
                    )
                obj = item.box()
                if not self.table.contains_xy((x, y), _footprint(obj)):
                    raise ValueError(
                        f"{key}.position: pad {item.name!r} at ({x:.3f}, {y:.3f}) m overhangs "
                        f"the table, whose top spans x {self._span(0)} and y {self._span(1)} m"
                    )
                self._check_overlap(key, i, obj, bodies)
                bodies.append((i, obj))
                continue
            obj = item
            if not self.table.contains_xy((x, y), _footprint(obj)):
                raise ValueError(
                    f"{key}.position: {obj.name!r} at ({x:.3f}, {y:.3f}) m is off the table, "
                    f"whose top spans x {self._span(0)} and y {self._span(1)} m"
                )
            bottom = z - obj.size_m[2] / 2
            if bottom < self.table.height_m - 0.001:
                raise ValueError(
                    f"{key}.position: {obj.name!r} reaches {bottom:.3f} m, inside the table "
                    f"(top at {self.table.height_m:.3f} m); put its centre at z ≥ "
                    f"{self.table.height_m + obj.size_m[2] / 2:.3f}"
                )
            centre = np.array(obj.position)
            for a, b, r in robot_capsules():
                if _segment_distance(centre, a, b) < r + obj.bounding_radius():
                    raise ValueError(
                        f"{key}.position: {obj.name!r} at ({x:.3f}, {y:.3f}, {z:.3f}) m is "
                        "inside the robot at its home pose"
                    )
            self._check_overlap(key, i, obj, bodies)
            bodies.append((i, obj))
        # the robot's pedestal must stand clear of the table
        if self.table.contains_xy((0.0, 0.0), (0.0, 0.0)) or _rect_circle(self.table, 0.32):
            raise ValueError(
                "table.position: the table overlaps the robot's base (radius 0.32 m at the origin)"
            )
        return self

    @staticmethod
    def _check_overlap(
        key: str, i: int, obj: ObjectConfig, others: list[tuple[int, ObjectConfig]]
    ) -> None:
        centre = np.array(obj.position)
        for j, other in others:
            gap = np.abs(centre - np.array(other.position))
            if np.all(gap < (np.array(_extent(obj)) + np.array(_extent(other))) / 2):
                raise ValueError(
                    f"{key}.position: {obj.name!r} overlaps {other.name!r} (objects[{j}])"
                )

    def _span(self, i: int) -> str:
        c, s = self.table.position[i], self.table.size_m[i]
        return f"{c - s / 2:.2f}..{c + s / 2:.2f}"


WORLD_KEYS: Final = ("objects", "table")


def lift_world(data: Any) -> Any:
    """Map today's top-level ``objects:`` and ``table:`` of a scene or cell file into
    ``world:``, so files written before the ``world`` section load unchanged.

    Raises:
        ValueError: both forms are given (``objects: ...`` names the key).
    """
    if not isinstance(data, dict) or not any(k in data for k in WORLD_KEYS):
        return data
    top = [k for k in WORLD_KEYS if k in data]
    if "world" in data:
        raise ValueError(
            f"{top[0]}: give the simulated world either as world: or as top-level "
            f"{' and '.join(top)}:, not both"
        )
    out = {k: v for k, v in data.items() if k not in WORLD_KEYS}
    out["world"] = {k: data[k] for k in top}
    return out


class SceneConfig(Section):
    """A whole scene, the simulator's input: robot, cameras and world; every part has a
    default. ``objects``, ``places`` and ``table`` read through to the world."""

    robot: RobotConfig = RobotConfig()
    cameras: list[CameraConfig] = Field(
        default_factory=_default_cameras, min_length=1, max_length=16
    )
    world: WorldConfig = WorldConfig()

    @model_validator(mode="before")
    @classmethod
    def _top_level_world(cls, data: Any) -> Any:
        return lift_world(data)

    @field_validator("cameras")
    @classmethod
    def _unique_cameras(cls, v: list[CameraConfig]) -> list[CameraConfig]:
        unique_names([c.name for c in v], "camera")
        return v

    @property
    def objects(self) -> list[ObjectConfig]:
        """The simulated bodies (dice and clutter)."""
        return self.world.bodies

    @property
    def places(self) -> list[PlaceConfig]:
        """The world's places (pads on the table)."""
        return self.world.places

    @property
    def table(self) -> TableConfig:
        """The table."""
        return self.world.table


def parse_scene(data: dict[str, Any] | None, *, source: str = "scene") -> SceneConfig:
    """Validate a scene given as a mapping (``None`` or ``{}``: the default scene).

    Keys that only a full cell configuration has (``control``, ``api``, ...) are skipped;
    top-level ``objects`` and ``table`` are the world's. Raises ``ConfigError`` naming
    the key and the reason.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: a scene must be a mapping of keys, got {type(data).__name__}",
            key="",
            reason="not a mapping",
        )
    data = {k: v for k, v in data.items() if k not in CELL_ONLY_KEYS}
    # keys are reported as the file wrote them: objects[0] for a top-level objects: list
    top_level = "world" not in data and any(k in data for k in WORLD_KEYS)
    try:
        return SceneConfig.model_validate(data)
    except ValidationError as exc:
        raise config_error(exc, SceneConfig, rename={"world.": ""} if top_level else None) from None


def load_scene(path: str | Path | None) -> SceneConfig:
    """Read and validate a YAML scene file; ``None`` gives the built-in default scene."""
    if path is None:
        return SceneConfig()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(
            f"scene file {str(p)!r} cannot be read: {exc.strerror}", key="", reason="unreadable"
        ) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(
            f"scene file {str(p)!r} is not valid YAML{where}", key="", reason="bad YAML"
        ) from None
    return parse_scene(data, source=str(p))
