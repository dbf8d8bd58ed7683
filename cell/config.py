"""The cell's configuration: one YAML file (DESIGN.md), validated with pydantic.

Every key has a default, and the defaults are the built-in simulated cell, so ``cell serve``
with no file just works. Angles in the file are in degrees, times in ms or s as the key
says, positions in metres. Unknown keys are refused with their name.

Environment overrides (applied after the file):

=====================  ==============================
variable               key
=====================  ==============================
CELL_API_TOKEN         api.token
CELL_API_HOST          api.host
CELL_API_PORT          api.port
CELL_STORE_PATH        store.path
CELL_CONTROL_RATE_HZ   control.rate_hz
CELL_TELEMETRY         telemetry.rerun.mode (off, save, spawn, connect)
=====================  ==============================
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cell.core.errors import ConfigError
from drivers.sim.scene import SceneConfig, parse_scene


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class GainsConfig(_Section):
    """``control.gains``: PID gains on the affine error, and the diagonal gain matrix G."""

    p: float = Field(4.0, gt=0, description="proportional gain P (1/s)")
    i: float = Field(0.0, ge=0, description="integral gain I (1/s²)")
    d: float = Field(0.0, ge=0, description="derivative gain D (dimensionless)")
    g: list[float] | None = Field(
        None, description="diagonal of G, 6 per camera (or 6, repeated); default all 1"
    )

    @field_validator("g")
    @classmethod
    def _g(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and (not v or len(v) % 6 or any(not x > 0 for x in v)):
            raise ValueError("give 6 (or 6 per camera) positive gain-matrix entries")
        return v


class ControlConfig(_Section):
    """``control``: the fixed-rate servo loop."""

    rate_hz: float = Field(50.0, ge=10, le=250)
    gains: GainsConfig = GainsConfig()
    stale_ms: float = Field(150.0, gt=0, le=5000)
    error: Literal["vector", "group"] = "vector"
    lookahead_s: float = Field(0.0, ge=0, le=1.0)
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
    settle_gain: float = Field(
        0.3, gt=0, le=1, description="gain factor after the trajectory ends (noise averaging)"
    )
    timeout_s: float = Field(30.0, gt=0, description="a move not arrived by then fails")
    broyden: bool = Field(False, description="refine the Jacobian online while moving")
    degrade: bool = Field(False, description="carry on with the remaining cameras when one is lost")
    realtime_priority: bool = Field(
        True,
        description="wall time only: run the loop in its own thread, at SCHED_FIFO if allowed",
    )
    align_capture: bool = Field(
        True,
        description="wall time: trigger cameras that take a trigger so that each frame is "
        "tracked just before a control tick",
    )


class CalibrationConfig(_Section):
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
    max_condition: float = Field(
        1e4, gt=1, description="a weighted Jacobian worse than this is refused"
    )
    accuracy_px: float = Field(
        0.05,
        gt=0,
        le=5,
        description="tracker accuracy (px): floor of the noise σ that weights the Jacobian",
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


class SafetyConfig(_Section):
    """``safety``: limits and watchdogs."""

    joint_margin_deg: float = Field(2.0, ge=0, le=20)
    max_accel_deg_s2: float = Field(300.0, gt=0)
    divergence_factor: float = Field(3.0, gt=1)
    divergence_ticks: int = Field(100, ge=2)
    overrun_ticks: int = Field(10, ge=1)


class TrackerSection(_Section):
    """``tracker``: options handed to the marker tracker and its per-camera filter."""

    alpha: float = Field(1.0, gt=0, le=1, description="exponential averaging factor")
    max_jump_px: float = Field(25.0, gt=0, description="outlier threshold between frames")
    max_affine_px: float = Field(3.0, gt=0, description="affine-consistency bound")


class ApiConfig(_Section):
    """``api``: where the REST API listens."""

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    token: str | None = Field(None, min_length=16)
    token_file: str = "var/api-token"
    max_body_bytes: int = Field(65536, ge=1024)
    cors_origins: list[str] = Field(default_factory=list)


class RerunConfig(_Section):
    """``telemetry.rerun``: where live telemetry goes.

    Accepts DESIGN.md's short forms: ``off``, ``spawn``, ``{save: PATH}``,
    ``{connect: URL}``, or the explicit ``{mode, save, url, image_every}``.
    """

    mode: Literal["off", "save", "spawn", "connect"] = "off"
    save: str | None = None
    url: str | None = None
    image_every: int = Field(10, ge=1, le=1000, description="log every n-th camera frame")

    @model_validator(mode="before")
    @classmethod
    def _short_forms(cls, v: Any) -> Any:
        if isinstance(v, str):
            return {"mode": v}
        if isinstance(v, dict):
            v = dict(v)
            if "connect" in v:
                v["url"] = v.pop("connect")
                v.setdefault("mode", "connect")
            if v.get("save") and "mode" not in v:
                v["mode"] = "save"
            if v.get("mode") == "save" and not v.get("save"):
                v["save"] = "runs/cell.rrd"
        return v


class TelemetryConfig(_Section):
    """``telemetry``."""

    rerun: RerunConfig = RerunConfig()


class StoreConfig(_Section):
    """``store``: the SQLite database."""

    path: str = "var/cell.db"


class CellConfig(_Section):
    """The whole file.

    ``robot``, ``cameras``, ``objects`` and ``table`` describe the cell; for the simulated
    cell they are the scene of :mod:`drivers.sim.scene` (omitted: the built-in cell), and
    ``robot`` also takes ``time`` (``virtual``, the default, or ``wall``) and ``seed``.
    """

    robot: dict[str, Any] = Field(default_factory=dict)
    cameras: list[dict[str, Any]] | None = Field(
        None, description="camera list; omitted means the built-in cell's two cameras"
    )
    objects: list[dict[str, Any]] | None = Field(
        None, description="sim only: dice and clutter; omitted means the built-in three dice"
    )
    table: dict[str, Any] | None = None
    control: ControlConfig = ControlConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    safety: SafetyConfig = SafetyConfig()
    tracker: TrackerSection = TrackerSection()
    api: ApiConfig = ApiConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    store: StoreConfig = StoreConfig()

    @model_validator(mode="after")
    def _check_cell(self) -> CellConfig:
        time_mode = self.robot.get("time", "virtual")
        if time_mode not in ("virtual", "wall"):
            raise ValueError("robot.time must be 'virtual' or 'wall'")
        seed = self.robot.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ValueError("robot.seed must be a whole number ≥ 0")
        # Validate the scene now, so a bad file fails at load with the key named.
        self.scene()
        return self

    @property
    def time_mode(self) -> Literal["virtual", "wall"]:
        """``virtual`` (the simulated cell steps in lockstep) or ``wall``."""
        return "wall" if self.robot.get("time") == "wall" else "virtual"

    @property
    def seed(self) -> int:
        """Seed of the simulation's random draws (camera noise)."""
        return int(self.robot.get("seed", 0))

    @property
    def driver(self) -> str:
        """Which robot driver owns the robot (``sim`` only, so far)."""
        return str(self.robot.get("driver", "sim"))

    def scene(self) -> SceneConfig:
        """The simulated cell's validated scene.

        Raises:
            ConfigError: naming the key and the reason.
        """
        robot = {k: v for k, v in self.robot.items() if k not in ("time", "seed")}
        data: dict[str, Any] = {"robot": robot}
        for key in ("cameras", "objects", "table"):
            val = getattr(self, key)
            if val is not None:
                data[key] = val
        return parse_scene(data, source="config")


_ENV: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("CELL_API_TOKEN", ("api", "token")),
    ("CELL_API_HOST", ("api", "host")),
    ("CELL_API_PORT", ("api", "port")),
    ("CELL_STORE_PATH", ("store", "path")),
    ("CELL_CONTROL_RATE_HZ", ("control", "rate_hz")),
    ("CELL_TELEMETRY", ("telemetry", "rerun", "mode")),
)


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
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {where} is not valid YAML: {exc}") from exc
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {where} must hold a mapping of sections")
        raw = loaded
    env = os.environ if env is None else env
    for var, keys in _ENV:
        if env.get(var):
            node = raw
            for k in keys[:-1]:
                child = node.get(k)
                if not isinstance(child, dict):
                    child = {}
                    node[k] = child
                node = child
            node[keys[-1]] = env[var]
    return parse_config(raw, where)


def parse_config(raw: Mapping[str, Any], where: str = "the configuration") -> CellConfig:
    """Validate an already-parsed config mapping.

    Raises:
        ConfigError: naming the key and the reason for the first problem.
    """
    try:
        return CellConfig.model_validate(dict(raw))
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc.message}", **exc.details) from None
    except ValidationError as exc:
        first = exc.errors()[0]
        key = ".".join(str(p) for p in first["loc"]) or "(top level)"
        msg = first["msg"]
        if first["type"] == "extra_forbidden":
            msg = "unknown key"
        raise ConfigError(
            f"{where}: {key}: {msg}",
            key=key,
            problems=[
                {"key": ".".join(str(p) for p in e["loc"]), "reason": e["msg"]}
                for e in exc.errors()
            ],
        ) from exc
