"""The cell's configuration: one YAML file (DESIGN.md), validated with pydantic.

Every key has a default, and the defaults are the built-in simulated cell, so ``cell serve``
with no file just works. Angles in the file are in degrees, times in ms or s as the key
says, positions in metres. Unknown keys are refused with their name.

The cell's parts are discriminated unions, and each driver owns the model of its own keys:
``robot.driver`` picks the robot's model (``sim``: :class:`drivers.sim.config.RobotConfig`;
``abb``: :class:`drivers.abb.config.AbbRobotConfig` over simple_message, ``abb-egm``:
:class:`drivers.abb.egm_config.EgmRobotConfig`; a real robot's ``source: sim`` cameras
render a simulated world that mirrors the real arm),
each ``cameras[].source`` a camera's (``sim``: :class:`drivers.sim.config.CameraConfig`),
and ``world`` (:class:`drivers.sim.config.WorldConfig`) is the simulated world, read
wherever the cell simulates something. ``opencv`` and ``replay`` cameras
(:mod:`drivers.camera.config`) are real and recorded ones. Kinds that later issues add
are refused with one sentence naming the key. Loading a config
imports only these config models: no pybullet, no driver.

Environment overrides (applied after the file), read with pydantic-settings:

=====================  ==============================
variable               key
=====================  ==============================
CELL_API_TOKEN         api.token
CELL_API_HOST          api.host
CELL_API_PORT          api.port
CELL_STORE_PATH        store.path
CELL_CONTROL_RATE_HZ   control.rate_hz
CELL_TELEMETRY         telemetry.rerun.mode (off, on, save, spawn, connect, serve)
=====================  ==============================
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Final, Literal, Union

import yaml
from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, EnvSettingsSource, SettingsConfigDict
from pydantic_settings.sources.utils import parse_env_vars

from cell.core.control import BroydenConfig, ErrorMode, Gain, GainDiagonal, LookaheadS
from cell.core.credentials import GENERATE_HINT, token_problem
from cell.core.errors import ConfigError
from cell.core.keepout import KeepOutBox, boxes_from_degrees
from cell.core.schema import Section, config_error, unique_names
from cell.vision.filter import FilterConfig
from cell.vision.marker import TrackerConfig
from drivers.abb.config import AbbRobotConfig
from drivers.abb.egm_config import EgmRobotConfig
from drivers.camera.config import OpenCVCameraConfig, ReplayCameraConfig
from drivers.sim.config import CameraConfig as SimCameraConfig
from drivers.sim.config import RobotConfig as SimRobotConfig
from drivers.sim.config import SceneConfig, WorldConfig, lift_world

# --- the kinds of robot and camera this build has -----------------------------------------

#: ``robot.driver`` -> the model of that driver's keys (its own ``drivers/<kind>/config.py``).
ROBOT_DRIVERS: Final[dict[str, type[BaseModel]]] = {
    "sim": SimRobotConfig,
    "abb": AbbRobotConfig,
    "abb-egm": EgmRobotConfig,
}
#: ``cameras[].source`` -> the model of that source's keys.
CAMERA_SOURCES: Final[dict[str, type[BaseModel]]] = {
    "sim": SimCameraConfig,
    "opencv": OpenCVCameraConfig,
    "replay": ReplayCameraConfig,
}
#: Kinds that later issues add; a file naming one is refused with one sentence.
PLANNED_DRIVERS: Final[dict[str, str]] = {}
PLANNED_SOURCES: Final[dict[str, str]] = {}


def _tagged(models: Mapping[str, type[BaseModel]], tag: str) -> Any:
    """The discriminated union of ``models`` on ``tag`` (the model itself while only one
    kind is built: pydantic needs two members for a union)."""
    members = tuple(models.values())
    if len(members) == 1:
        return members[0]
    return Annotated[Union[members], Field(discriminator=tag)]  # noqa: UP007


if TYPE_CHECKING:
    RobotSection = SimRobotConfig | AbbRobotConfig | EgmRobotConfig
    CameraSection = SimCameraConfig | OpenCVCameraConfig | ReplayCameraConfig
else:
    RobotSection = _tagged(ROBOT_DRIVERS, "driver")
    CameraSection = _tagged(CAMERA_SOURCES, "source")


def _kind(
    section: str, tag: str, value: Any, built: Mapping[str, Any], planned: Mapping[str, str]
) -> None:
    """Refuse a ``driver`` / ``source`` this build lacks, in one sentence naming the key."""
    if not isinstance(value, str):
        raise ValueError(f"{section}.{tag}: must be a name, got {value!r}")
    if value in built:
        return
    noun = "driver" if tag == "driver" else "camera source"
    if value in planned:
        raise ValueError(
            f"{section}.{tag}: the {value!r} {noun} is not part of this build yet "
            f"({planned[value]} adds it)"
        )
    known = ", ".join(built)
    later = f" (later: {', '.join(planned)})" if planned else ""
    raise ValueError(f"{section}.{tag}: unknown {noun} {value!r}; this build has {known}{later}")


class GainsConfig(Section):
    """``control.gains``: PID gains on the affine error, and the diagonal gain matrix G.

    Each is the controller's own setting (:mod:`cell.core.control`); the file also refuses
    a P of 0 (the loop would never move) and G entries that are not positive.
    """

    p: Annotated[Gain, Field(gt=0)] = Field(4.0, description="proportional gain P (1/s)")
    i: Gain = Field(0.0, description="integral gain I (1/s²)")
    d: Gain = Field(0.0, description="derivative gain D (dimensionless)")
    g: GainDiagonal | None = Field(
        None, description="diagonal of G, 6 per camera (or 6, repeated); default all 1"
    )

    @field_validator("g")
    @classmethod
    def _g(cls, v: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if v is not None and any(not x > 0 for x in v):
            raise ValueError("give 6 (or 6 per camera) positive gain-matrix entries")
        return v


class ControlConfig(Section):
    """``control``: the fixed-rate servo loop."""

    rate_hz: float = Field(50.0, ge=10, le=250)
    gains: GainsConfig = GainsConfig()
    stale_ms: float = Field(150.0, gt=0, le=5000)
    error: ErrorMode = "vector"
    lookahead_s: LookaheadS = 0.0
    max_joint_speed_deg_s: float = Field(
        30.0, gt=0, le=450, description="velocity clamp on every joint while servoing"
    )
    converge_px: float | None = Field(
        None,
        gt=0,
        description="optional bound (px) on the dots' displacement averaged over settle_s; "
        "by default arrival is decided from the noise measured during calibration",
    )
    settle_s: float = Field(
        3.0,
        ge=0,
        description="still frames of the last settle_s are averaged to settle on the goal; "
        "precision improves as 1/sqrt(settle_s)",
    )
    settle_sd_deg: float | None = Field(
        0.12,
        gt=0,
        description="settle on past settle_s until the averaged frames read every joint to "
        "this standard deviation (deg, from the calibration's J and noise): cameras that "
        "see the tool poorly settle longer; null: settle_s only",
    )
    settle_max_s: float = Field(
        15.0, gt=0, description="the longest settle_sd_deg extends a settle (s)"
    )
    settle_gain: float = Field(
        0.3, gt=0, le=1, description="gain factor after the trajectory ends (noise averaging)"
    )
    timeout_s: float = Field(30.0, gt=0, description="a move not arrived by then fails")
    override_percent: int = Field(
        100,
        ge=1,
        le=100,
        description="the speed override (%) at start; PUT /override changes it in memory: "
        "every motion's trajectory time and speed clamp scale by it",
    )
    broyden: BroydenConfig = Field(
        BroydenConfig(), description="online Jacobian refinement; true: on, with the defaults"
    )
    degrade: bool = Field(False, description="carry on with the remaining cameras when one is lost")
    delay_compensation: bool = Field(
        True,
        description="act on each camera's pose moved forward by J·Δq, the joint motion since "
        "its frame's exposure (cell.core.delay); no effect while the robot stands still",
    )
    joint_moves: Literal["driver", "stream"] = Field(
        "driver",
        description="point-to-point moves (jogs, calibration test movements, a task's "
        "alignment): 'driver' hands each whole move to the robot's own interpolator, the "
        "loop supervising it; 'stream' streams a min-jerk path through the loop, the "
        "following error supervised (streaming drivers only)",
    )
    realtime_priority: bool = Field(
        True,
        description="wall time only: run the loop in its own thread, at SCHED_FIFO if allowed",
    )
    align_capture: bool = Field(
        True,
        description="wall time: trigger cameras that take a trigger so that each frame is "
        "tracked just before a control tick",
    )


class CalibrationConfig(Section):
    """``calibration``: the test movements that estimate the Jacobian."""

    step_deg: float | list[float] = Field(3.0, description="test-movement step per joint")
    mode: Literal["central", "forward"] = "central"
    frames: int = Field(5, ge=1, le=100, description="still frames averaged per measurement")
    teach_frames: int = Field(
        150,
        ge=1,
        le=1000,
        description="still frames averaged when a target is taught: its precision, like "
        "the settle's, improves as 1/sqrt(frames)",
    )
    teach_noise_px: float | None = Field(
        0.1,
        gt=0,
        le=5,
        description="the dot noise (px) that teach_frames is sized for: a camera that "
        "calibrated noisier teaches teach_frames·(σ/teach_noise_px)² frames (at most 10 s "
        "of frames), so its taught target is as precise; null: always teach_frames",
    )
    max_condition: float = Field(
        1e4, gt=1, description="a weighted Jacobian worse than this is refused"
    )
    accuracy_px: float = Field(
        0.05,
        gt=0,
        le=5,
        description="tracker accuracy (px): floor of the noise σ that weights the Jacobian",
    )
    camera_moved_px: float | None = Field(
        2.0,
        gt=0,
        le=50,
        description="a camera whose background shifted more than this (px) since "
        "calibration raises CAMERA_MOVED at start and before each job; null: no check",
    )

    @field_validator("step_deg")
    @classmethod
    def _steps(cls, v: float | list[float]) -> float | list[float]:
        steps = v if isinstance(v, list) else [v]
        if isinstance(v, list) and len(v) != 6:
            raise ValueError("give one step per joint (6 values) or a single value")
        if any(not 0.05 <= s <= 15.0 for s in steps):
            raise ValueError("test-movement steps must be between 0.05 and 15 degrees")
        return v


Bound = float | None


class KeepOutConfig(Section):
    """One ``safety.keep_out`` entry: the joint vectors with every joint inside
    [``lower_deg``, ``upper_deg``]; a null bound leaves that side of the joint unbounded."""

    name: str = Field(min_length=1, description="shown in every refusal")
    lower_deg: list[Bound] = Field(description="6 lower bounds (deg), null: unbounded below")
    upper_deg: list[Bound] = Field(description="6 upper bounds (deg), null: unbounded above")

    @model_validator(mode="after")
    def _bounds(self) -> KeepOutConfig:
        for key, vals in (("lower_deg", self.lower_deg), ("upper_deg", self.upper_deg)):
            if len(vals) != 6:
                raise ValueError(f"{key}: give 6 values (null for an unbounded joint)")
            if any(v is not None and not -720.0 <= v <= 720.0 for v in vals):
                raise ValueError(f"{key}: bounds must be finite angles within ±720°")
        for j, (lo, hi) in enumerate(zip(self.lower_deg, self.upper_deg, strict=True)):
            if lo is not None and hi is not None and lo > hi:
                raise ValueError(f"J{j + 1}: lower bound {lo}° is above upper bound {hi}°")
        if all(v is None for v in [*self.lower_deg, *self.upper_deg]):
            raise ValueError("a box unbounded on every joint would refuse every pose")
        return self


class SafetyConfig(Section):
    """``safety``: limits and watchdogs."""

    joint_margin_deg: float = Field(2.0, ge=0, le=20)
    max_accel_deg_s2: float = Field(300.0, gt=0)
    divergence_factor: float = Field(3.0, gt=1)
    divergence_ticks: int = Field(100, ge=2)
    overrun_ticks: int = Field(
        10,
        ge=1,
        description="ticks in a row that overran their period, or started later than "
        "late_tick_ms, before the loop holds the robot (fault OVERRUN)",
    )
    late_tick_ms: float | None = Field(
        None,
        gt=0,
        description="a tick that starts later than this after its deadline is late (ms); "
        "null: half the control period",
    )
    following_error: bool = Field(
        True,
        description="compare every tick's joint reading with the set-point the loop "
        "commanded, on streaming drivers (fault FOLLOWING_ERROR)",
    )
    following_latency_ms: float = Field(
        20.0,
        ge=0,
        le=1000,
        description="the driver's latency from a set-point to the reading that shows it "
        "(ms): the following bound is speed·(latency + h) + following_margin_deg per joint",
    )
    following_margin_deg: float = Field(
        1.0, gt=0, le=30, description="margin added to each joint's following bound (deg)"
    )
    joint_noise_deg: float = Field(
        0.01,
        gt=0,
        le=5,
        description="the joint readings' noise (deg, 1 sigma): a joint commanded more than "
        "3x this over stall_s that moves less than 20 % of it has stalled",
    )
    stall_s: float = Field(
        0.3, gt=0, le=10, description="the window of the stalled-joint check (s)"
    )
    manual_speed_percent: float = Field(
        25.0,
        gt=0,
        le=100,
        description="in the controller's manual mode every motion runs at this share of "
        "control.max_joint_speed_deg_s (%)",
    )
    manual_jobs: bool = Field(
        False, description="allow task jobs while the controller is in manual mode"
    )
    watch_period_ms: float = Field(
        50.0,
        gt=0,
        le=1000,
        description="wall time: how often the runtime reads the robot's link and the "
        "controller's state while no motion runs (ms); during a motion the loop reads "
        "them every tick",
    )
    keep_out: list[KeepOutConfig] = Field(
        default_factory=list,
        description="joint-space boxes no command enters and no point-to-point move "
        "crosses (refused KEEP_OUT); Cartesian zones belong in the robot controller",
    )

    @field_validator("keep_out")
    @classmethod
    def _unique_boxes(cls, v: list[KeepOutConfig]) -> list[KeepOutConfig]:
        unique_names([b.name for b in v], "safety.keep_out")
        return v

    def keep_out_boxes(self) -> tuple[KeepOutBox, ...]:
        """The keep-out boxes, in rad (:class:`cell.core.keepout.KeepOutBox`)."""
        return boxes_from_degrees([(b.name, b.lower_deg, b.upper_deg) for b in self.keep_out])

    recovery_speed_percent: float = Field(
        25.0,
        gt=0,
        le=100,
        description="in recovery_needed (a part held after a halt or a restart), jogs run "
        "at this percentage of the configured joint speed",
    )


class TrackerSection(Section):
    """``tracker``: the marker tracker (``marker``, the dot layout included) and its
    per-camera filter (``filter``).

    The flat keys of earlier files, ``tracker: {alpha, max_jump_px, max_affine_px}``, still
    load: they are the ``filter``'s.
    """

    marker: TrackerConfig = Field(
        default_factory=TrackerConfig, description="the marker and its tracker (thesis §3.7)"
    )
    filter: FilterConfig = Field(
        default_factory=FilterConfig, description="per-camera filter (thesis §3.7.7)"
    )

    @model_validator(mode="before")
    @classmethod
    def _flat_filter_keys(cls, v: Any) -> Any:
        if not isinstance(v, Mapping):
            return v
        flat = {k: v[k] for k in _FLAT_FILTER_KEYS if k in v}
        if not flat:
            return v
        out = {k: val for k, val in v.items() if k not in flat}
        nested = out.get("filter", {})
        if isinstance(nested, FilterConfig):
            nested = nested.model_dump(exclude_unset=True)
        if not isinstance(nested, Mapping):
            return v  # not a section: the filter's own validation names the problem
        both = sorted(set(flat) & set(nested))
        if both:
            raise ConfigError(
                f"tracker.{both[0]} and tracker.filter.{both[0]}: give one of them",
                key=f"tracker.{both[0]}",
            )
        out["filter"] = {**nested, **flat}
        return out


# The keys of ``tracker`` before it had sections; they belong to ``tracker.filter``.
_FLAT_FILTER_KEYS = ("alpha", "max_jump_px", "max_affine_px")


class ApiConfig(Section):
    """``api``: where the REST API listens."""

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    # Never locked out when right, so it must be unguessable (cell.core.credentials).
    token: str | None = Field(None, repr=False)
    token_file: str = "var/api-token"
    max_body_bytes: int = Field(65536, ge=1024)
    cors_origins: list[str] = Field(default_factory=list)
    # Wrong tokens a client (its IP address) may send within the window before each further
    # wrong token is refused with 429 until the oldest failure ages out. The right token is
    # always served, and a request without credentials is a 401 that does not count.
    auth_max_failures: int = Field(10, ge=1)
    auth_failure_window_s: float = Field(60.0, gt=0.0, le=86400.0)

    @field_validator("token")
    @classmethod
    def _strong_token(cls, v: str | None) -> str | None:
        problem = None if v is None else token_problem(v)
        if problem is not None:
            raise ValueError(f"the token {problem}; {GENERATE_HINT}")
        return v


class RerunServe(Section):
    """``telemetry.rerun.serve``: a gRPC server that remote Rerun viewers connect to.

    It carries camera images and has no token, so it binds to loopback unless ``host``
    names another interface (``0.0.0.0`` for all).
    """

    port: int = Field(9876, ge=0, le=65535, description="gRPC port (0: any free port)")
    host: str = Field("127.0.0.1", description="interface to bind; loopback by default")
    memory_limit: str = Field(
        "512MiB", description="data kept for late viewers, e.g. 512MiB or 10%"
    )


#: The sinks a RerunConfig can name, in the order they are opened.
RERUN_SINKS: Final = ("spawn", "connect", "serve", "save")


class RerunConfig(Section):
    """``telemetry.rerun``: where live telemetry goes, to several sinks at once.

    Sinks: ``spawn: true`` (start a local viewer), ``connect: URL`` (a running viewer,
    ``rerun+http://HOST:9876/proxy``), ``serve: {port, host}`` (a gRPC server for remote
    viewers, loopback unless ``host`` says otherwise), ``save: PATH`` (an .rrd file,
    rotated every ``rotate_mb`` MB or ``rotate_s`` s when set). ``mode`` is the one-sink
    short form (``off`` turns every sink off; ``on`` opens the sinks named). DESIGN.md's
    short forms load too: ``off``, ``spawn``, ``{save: PATH}``, ``{connect: URL}``.
    """

    mode: Literal["off", "save", "spawn", "connect", "serve", "on"] = "off"
    spawn: bool = False
    save: str | None = None
    url: str | None = Field(None, description="viewer address for connect")
    serve: RerunServe | None = None
    rotate_mb: float | None = Field(None, gt=0, description="start a new .rrd past this size")
    rotate_s: float | None = Field(None, gt=0, description="start a new .rrd after this time")
    image_every: int = Field(10, ge=1, le=1000, description="log every n-th camera frame")
    jpeg_quality: int = Field(75, ge=1, le=100, description="JPEG quality of logged images")
    dice: bool = Field(True, description="find the dice in each logged image")
    queue_size: int = Field(4000, ge=10, description="records held before new ones drop")

    @model_validator(mode="before")
    @classmethod
    def _short_forms(cls, v: Any) -> Any:
        if isinstance(v, str):
            v = {"mode": v}
        if isinstance(v, dict):
            v = dict(v)
            if "connect" in v:
                v["url"] = v.pop("connect")
            serve = v.get("serve")
            if serve is True or (isinstance(serve, int) and not isinstance(serve, bool)):
                v["serve"] = {} if serve is True else {"port": serve}
            elif serve is False:
                v["serve"] = None
            named = bool(v.get("spawn") or v.get("url") or v.get("serve") or v.get("save"))
            if "mode" not in v and named:
                v["mode"] = "on"
            mode = v.get("mode")
            if mode == "save" and not v.get("save"):
                v["save"] = "runs/cell.rrd"
            if mode == "serve" and not v.get("serve"):
                v["serve"] = {}
            if mode == "spawn":
                v["spawn"] = True
        return v

    @property
    def sinks(self) -> tuple[str, ...]:
        """The sinks to open (a subset of :data:`RERUN_SINKS`); empty when ``off``."""
        if self.mode == "off":
            return ()
        on = {
            "spawn": self.spawn,
            "connect": self.mode == "connect" or self.url is not None,
            "serve": self.serve is not None,
            "save": self.save is not None,
        }
        return tuple(s for s in RERUN_SINKS if on[s])


class TelemetryConfig(Section):
    """``telemetry``."""

    rerun: RerunConfig = RerunConfig()


class StoreConfig(Section):
    """``store``: the SQLite database."""

    path: str = "var/cell.db"
    busy_timeout_s: float = Field(
        0.5,
        gt=0,
        le=1.0,
        description="how long a write waits for another program's lock on the database "
        "before it fails STORE_UNAVAILABLE (at most 1 s: a locked store answers 503 within "
        "a second)",
    )


class TasksConfig(Section):
    """``tasks``: where the users' own sequences are (tasks/sequence.py's YAML format).

    Every ``*.yaml`` / ``*.yml`` file in each of ``dirs`` (relative paths from the working
    directory, like ``store.path``) is loaded at start-up as a task of its ``name``, listed
    by ``GET /tasks`` beside the built-in ones; a file that does not validate stops the
    server with its path, step and field.
    """

    dirs: list[str] = Field(
        default_factory=list, max_length=32, description="folders of sequence files"
    )


class CellConfig(Section):
    """The whole file.

    ``robot`` and ``cameras`` describe the cell's devices, one model per kind (see the
    module docstring); ``world`` is the simulated world, which a cell that simulates
    nothing refuses. Omitted, ``robot`` is the simulated arm, ``cameras`` the built-in
    cell's two simulated cameras and ``world`` its table with three dice. Today's
    top-level ``objects:`` and ``table:`` load as ``world``.
    """

    robot: RobotSection = Field(default_factory=SimRobotConfig)
    cameras: list[CameraSection] = Field(
        default_factory=lambda: list[CameraSection](SceneConfig().cameras),
        min_length=1,
        max_length=16,
        description="the cameras; omitted means the built-in cell's two simulated cameras",
    )
    world: WorldConfig | None = Field(
        None, description="the simulated world (objects, table); none when nothing is simulated"
    )
    control: ControlConfig = ControlConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    safety: SafetyConfig = SafetyConfig()
    tracker: TrackerSection = TrackerSection()
    api: ApiConfig = ApiConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    store: StoreConfig = StoreConfig()
    tasks: TasksConfig = TasksConfig()

    @model_validator(mode="before")
    @classmethod
    def _kinds(cls, data: Any) -> Any:
        """Kinds first (they pick the models), then the world where something is simulated."""
        if not isinstance(data, dict):
            return data
        sim_keys = [k for k in ("world", "objects", "table") if data.get(k) is not None]
        data = lift_world(data)
        robot = data.get("robot", {})
        if robot is None:
            robot = {}
        driver = robot.get("driver", "sim") if isinstance(robot, dict) else "sim"
        cameras = data.get("cameras")
        sources: list[Any] = []
        if isinstance(cameras, list):
            cameras = [
                {"source": "sim", **c} if isinstance(c, dict) and "source" not in c else c
                for c in cameras
            ]
            sources = [c.get("source") if isinstance(c, dict) else None for c in cameras]
        simulated = driver == "sim" or "sim" in sources
        if sim_keys and not simulated:
            raise ValueError(
                f"{sim_keys[0]}: only the simulator reads this, and this cell simulates "
                f"nothing (robot.driver is {driver!r} and no camera has source: sim)"
            )
        _kind("robot", "driver", driver, ROBOT_DRIVERS, PLANNED_DRIVERS)
        for i, source in enumerate(sources):
            if source is not None:
                _kind(f"cameras[{i}]", "source", source, CAMERA_SOURCES, PLANNED_SOURCES)
        out = dict(data)
        if isinstance(robot, dict):
            out["robot"] = {"driver": "sim", **robot}
        if cameras is None:
            if driver != "sim":
                raise ValueError(
                    f"cameras: a cell whose robot.driver is {driver!r} lists its cameras"
                )
            out["cameras"] = [c.model_dump() for c in SceneConfig().cameras]
        else:
            out["cameras"] = cameras
        if simulated and out.get("world") is None:
            out["world"] = {}
        return out

    @field_validator("cameras")
    @classmethod
    def _unique_cameras(cls, v: list[CameraSection]) -> list[CameraSection]:
        unique_names([c.name for c in v], "camera")
        return v

    @model_validator(mode="after")
    def _delay_within_stale(self) -> CellConfig:
        # A frame is stale from its exposure: a delivery delay plus a frame period at or
        # past control.stale_ms would make every frame stale on arrival.
        for i, c in enumerate(self.cameras):
            if isinstance(c, SimCameraConfig) and c.delay_ms > 0:
                age_ms = c.delay_ms + 1e3 / c.rate_hz
                if age_ms >= self.control.stale_ms:
                    raise ValueError(
                        f"cameras[{i}].delay_ms: {c.delay_ms:g} ms of delivery delay plus a "
                        f"frame period ({1e3 / c.rate_hz:.0f} ms) reach control.stale_ms "
                        f"({self.control.stale_ms:g} ms), which counts from exposure: every "
                        "frame would be stale; raise control.stale_ms"
                    )
        return self

    @property
    def simulates(self) -> bool:
        """Whether any part of the cell is simulated (so the world is read)."""
        return self.driver == "sim" or any(c.source == "sim" for c in self.cameras)

    @property
    def time_mode(self) -> Literal["virtual", "wall"]:
        """``virtual`` (the simulated cell steps in lockstep) or ``wall``; a real robot
        always runs on the wall clock."""
        return self.robot.time if isinstance(self.robot, SimRobotConfig) else "wall"

    @property
    def seed(self) -> int:
        """Seed of the simulation's random draws (camera noise)."""
        return self.robot.seed if isinstance(self.robot, SimRobotConfig) else 0

    @property
    def driver(self) -> str:
        """Which robot driver owns the robot (``robot.driver``)."""
        return str(self.robot.driver)

    def scene(self) -> SceneConfig:
        """The simulator's input: the simulated robot (or, watching a real robot, the arm
        model the simulated cameras render), the simulated cameras and the world.

        Raises:
            ConfigError: the cell simulates nothing.
        """
        if not self.simulates or self.world is None:
            raise ConfigError("this cell simulates nothing: it has no scene", key="world")
        robot = self.robot if isinstance(self.robot, SimRobotConfig) else SimRobotConfig()
        cameras = [c for c in self.cameras if isinstance(c, SimCameraConfig)]
        return SceneConfig(robot=robot, cameras=cameras, world=self.world)


class EnvOverrides(BaseSettings):
    """The environment variables that override the file, each named ``CELL_`` + field."""

    model_config = SettingsConfigDict(
        env_prefix="CELL_", env_ignore_empty=True, extra="ignore", frozen=True
    )

    api_token: str | None = Field(None, json_schema_extra={"key": "api.token"})
    api_host: str | None = Field(None, json_schema_extra={"key": "api.host"})
    api_port: int | None = Field(None, json_schema_extra={"key": "api.port"})
    store_path: str | None = Field(None, json_schema_extra={"key": "store.path"})
    control_rate_hz: float | None = Field(None, json_schema_extra={"key": "control.rate_hz"})
    telemetry: Literal["off", "save", "spawn", "connect", "serve", "on"] | None = Field(
        None, json_schema_extra={"key": "telemetry.rerun.mode"}
    )

    @staticmethod
    def variable(field: str) -> str:
        """The environment variable of a field."""
        return f"CELL_{field.upper()}"

    def keys(self) -> dict[str, tuple[str, Any]]:
        """config key -> (variable, value) for each variable that is set."""
        out: dict[str, tuple[str, Any]] = {}
        for name, info in type(self).model_fields.items():
            value = getattr(self, name)
            extra = info.json_schema_extra
            if value is not None and isinstance(extra, dict):
                out[str(extra["key"])] = (self.variable(name), value)
        return out


class _GivenEnv(EnvSettingsSource):
    """The environment source, reading a given mapping instead of ``os.environ``."""

    def __init__(self, settings_cls: type[BaseSettings], env: Mapping[str, str]) -> None:
        self._given = dict(env)
        super().__init__(settings_cls)

    def _load_env_vars(self) -> Mapping[str, str | None]:
        return parse_env_vars(
            self._given, self.case_sensitive, self.env_ignore_empty, self.env_parse_none_str
        )


def read_env(env: Mapping[str, str] | None = None) -> EnvOverrides:
    """The environment overrides, from ``os.environ`` (or ``env``).

    Raises:
        ConfigError: a variable's value is invalid; the message names the variable.
    """
    try:
        if env is None:
            return EnvOverrides()
        return EnvOverrides.model_validate(_GivenEnv(EnvOverrides, env)())
    except ValidationError as exc:
        first = exc.errors()[0]
        var = EnvOverrides.variable(str(first["loc"][0]))
        raise ConfigError(f"{var}: {first['msg']}", key=var, reason=first["msg"]) from None


def load_config(path: str | Path | None = None, env: Mapping[str, str] | None = None) -> CellConfig:
    """Read and validate the config file (None: built-in defaults), then apply env overrides.

    Raises:
        ConfigError: naming the file, the key and the reason for the first problem.
    """
    raw: dict[str, Any] = {}
    where = "the built-in configuration"
    if path is not None:
        where = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read config file {where}: {exc.strerror}") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(
                f"config file {where} is not UTF-8 text (byte {exc.start} cannot be read)"
            ) from None
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            raise ConfigError(f"config file {where} is not valid YAML{at}") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {where} must hold a mapping of sections")
        raw = loaded
    overrides = read_env(env).keys()
    for key, (_var, value) in overrides.items():
        *parents, leaf = key.split(".")
        node = raw
        for k in parents:
            child = node.get(k)
            if not isinstance(child, dict):
                # a short form (telemetry.rerun: off) becomes its explicit mapping
                child = {"mode": child} if isinstance(child, str) else {}
                node[k] = child
            node = child
        node[leaf] = value
    try:
        return parse_config(raw, where)
    except ConfigError as exc:
        key = str(exc.details.get("key", ""))
        if key in overrides:
            raise ConfigError(
                f"{exc.message} (set by {overrides[key][0]})", **exc.details
            ) from None
        raise


def parse_config(raw: Mapping[str, Any], where: str = "the configuration") -> CellConfig:
    """Validate an already-parsed config mapping.

    Raises:
        ConfigError: naming the key and the reason for the first problem.
    """
    data = dict(raw)
    top_level = "world" not in data and any(k in data for k in ("objects", "table"))
    try:
        return CellConfig.model_validate(data)
    except ConfigError as exc:  # raised by a section's own check, key named already
        raise ConfigError(f"{where}: {exc.message}", **exc.details) from None
    except ValidationError as exc:
        raise config_error(
            exc, CellConfig, where=f"{where}: ", rename={"world.": ""} if top_level else None
        ) from None


def config_schema() -> dict[str, Any]:
    """The JSON schema of the config file (every section, every kind this build has)."""
    return CellConfig.model_json_schema()
