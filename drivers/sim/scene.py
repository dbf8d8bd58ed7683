"""The scene format of the simulated cell: pydantic models, YAML loading, clear errors.

A scene file holds the keys ``robot``, ``cameras``, ``objects`` and ``table``, each
optional: what a file leaves out comes from the built-in default scene (thesis §2.4 and
Fig. 2.4: three dice on a table, two cameras about 2.5 m from the tool and 45° apart).
The keys a full cell configuration adds (``control``, ``api``, ``telemetry``, ``store``)
are skipped by :func:`load_scene`, so one file serves both.

Units: metres, degrees, pixels, hertz. Positions in the world frame (z up, robot base at
the origin, robot facing +x).

Every problem becomes a ``cell.core.errors.ConfigError`` whose message starts with the
offending key, e.g. ``cameras[1].fov_deg: ...``.
"""

from __future__ import annotations

import math
import re
from functools import cache
from pathlib import Path
from typing import Annotated, Any, Final, Literal, get_args, get_origin

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from cell.core.errors import ConfigError
from drivers.sim import model
from drivers.sim.optics import PinholeCamera, look_at_pose, orbit_position

CELL_ONLY_KEYS: Final = frozenset({"control", "api", "telemetry", "store"})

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


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RobotConfig(_Model):
    """``robot:`` the simulated arm's motion model.

    Attributes:
        driver: always ``sim`` in a scene.
        motion: ``dynamic`` (joint servo with speed and acceleration limits and a
            first-order lag) or ``instant`` (the thesis's virtual robot: joints jump to the
            set-point).
        time_constant_s: the lag's time constant, s (dynamic only).
        max_accel_deg_s2: per-joint acceleration limits, deg/s²; default from the table.
    """

    driver: Literal["sim"] = "sim"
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


class CameraConfig(_Model):
    """One entry of ``cameras:``.

    Pose: either ``position`` and ``look_at``, or ``distance``, ``azimuth`` and
    ``elevation`` around ``look_at`` (azimuth from +x towards +y, elevation up from the
    horizontal, deg). ``look_at`` defaults to the marker's home position.
    Intrinsics: ``fov_deg`` (vertical) or ``focal_px``; the principal point is the image
    centre. ``noise_px`` is the standard deviation (px) of each marker dot's image
    position, drawn anew per frame and per dot; ``brightness`` scales the image.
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

    def pinhole(self) -> PinholeCamera:
        """The ideal pinhole camera this entry describes."""
        w, h = self.resolution
        f = self.focal_px or PinholeCamera.focal_from_fov(self.fov_deg or 30.0, h)
        pose = look_at_pose(np.array(self.eye()), np.array(self.target()))
        return PinholeCamera(w, h, f, (w - 1) / 2.0, (h - 1) / 2.0, pose)


class ObjectConfig(_Model):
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


class TableConfig(_Model):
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
        "fov_deg": 30.0,
        "resolution": (640, 480),
        "rate_hz": 30.0,
    }
    return [
        CameraConfig(name="left", position=(3.2, -0.96, 1.3), noise_px=0.1, **common),
        CameraConfig(name="right", position=(3.2, 0.96, 1.3), **common),
    ]


def _default_objects() -> list[ObjectConfig]:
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


class SceneConfig(_Model):
    """A whole scene: robot, cameras, objects and table; every part has a default."""

    robot: RobotConfig = RobotConfig()
    cameras: list[CameraConfig] = Field(
        default_factory=_default_cameras, min_length=1, max_length=16
    )
    objects: list[ObjectConfig] = Field(default_factory=_default_objects, max_length=64)
    table: TableConfig = TableConfig()

    @field_validator("cameras")
    @classmethod
    def _unique_cameras(cls, v: list[CameraConfig]) -> list[CameraConfig]:
        names = [c.name for c in v]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"camera names must be unique; repeated: {', '.join(sorted(dup))}")
        return v

    @model_validator(mode="after")
    def _check_objects(self) -> SceneConfig:
        names = [o.name for o in self.objects]
        for i, obj in enumerate(self.objects):
            key = f"objects[{i}]"
            if names.count(obj.name) > 1:
                raise ValueError(f"{key}.name: object name {obj.name!r} is used twice")
            half = _footprint(obj)
            x, y, z = obj.position
            if not self.table.contains_xy((x, y), half):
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
            for j in range(i):
                other = self.objects[j]
                gap = np.abs(centre - np.array(other.position))
                if np.all(gap < (np.array(_extent(obj)) + np.array(_extent(other))) / 2):
                    raise ValueError(
                        f"{key}.position: {obj.name!r} overlaps {other.name!r} (objects[{j}])"
                    )
        # the robot's pedestal must stand clear of the table
        if self.table.contains_xy((0.0, 0.0), (0.0, 0.0)) or _rect_circle(self.table, 0.32):
            raise ValueError(
                "table.position: the table overlaps the robot's base (radius 0.32 m at the origin)"
            )
        return self

    def _span(self, i: int) -> str:
        c, s = self.table.position[i], self.table.size_m[i]
        return f"{c - s / 2:.2f}..{c + s / 2:.2f}"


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


# --- errors ---------------------------------------------------------------------------


def _key(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + part
    return out


def _model_at(loc: tuple[int | str, ...], root: type[BaseModel]) -> type[BaseModel] | None:
    """The pydantic model that holds the last key of ``loc``, if the path leads to one."""
    current: Any = root
    for part in loc[:-1]:
        if isinstance(part, str):
            if not (isinstance(current, type) and issubclass(current, BaseModel)):
                return None
            field = current.model_fields.get(part)
            if field is None:
                return None
            current = field.annotation
        while get_origin(current) is not None and not (
            isinstance(current, type) and issubclass(current, BaseModel)
        ):
            args = [a for a in get_args(current) if a is not type(None)]
            if not args:
                return None
            current = args[0]
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


_KEYED: Final = re.compile(r"^([A-Za-z_][\w.\[\]]*): (.*)$", re.DOTALL)


def config_error(
    exc: ValidationError, root: type[BaseModel] = BaseModel, prefix: str = ""
) -> ConfigError:
    """A ``ConfigError`` for a pydantic ``ValidationError``: the first problem, key first.

    ``root`` is the model that was validated (it lets unknown keys list the known ones);
    ``prefix`` is prepended to every key (``"scene."``, say, when embedded).
    """
    problems = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        key = prefix + _key(loc)
        if err["type"] == "extra_forbidden":
            holder = _model_at(loc, root)
            known = f"; known keys: {', '.join(holder.model_fields)}" if holder else ""
            reason = f"unknown key{known}"
        else:
            reason = str(err["msg"]).removeprefix("Value error, ")
            # a cross-field check names its own key at the start of its message
            inner = _KEYED.match(reason)
            if inner:
                key = f"{key}.{inner[1]}" if key else prefix + inner[1]
                reason = inner[2]
        problems.append((key, reason))
    key, reason = problems[0]
    head = f"{key}: {reason}" if key else reason
    more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
    return ConfigError(
        head + more,
        key=key,
        reason=reason,
        problems=[{"key": k, "reason": r} for k, r in problems],
    )


def parse_scene(data: dict[str, Any] | None, *, source: str = "scene") -> SceneConfig:
    """Validate a scene given as a mapping (``None`` or ``{}``: the default scene).

    Keys that only a full cell configuration has (``control``, ``api``, ...) are skipped.
    Raises ``ConfigError`` naming the key and the reason.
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
    try:
        return SceneConfig.model_validate(data)
    except ValidationError as exc:
        raise config_error(exc, SceneConfig) from None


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
