"""Request and response models of the REST API (pydantic), with the examples OpenAPI shows.

Units as everywhere in the API: joints in degrees, affine poses in the thesis's algebra
coordinates (translations in px, rotation in rad, dilation and shears as log-scale numbers),
times in seconds. Request models are strict (no "1" for 1, no unknown keys), so the OpenAPI
document says exactly what is accepted.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag

# --- shared value types ---------------------------------------------------------------------

JointDeg = Annotated[float, Field(ge=-720.0, le=720.0, allow_inf_nan=False)]
JointsDeg = Annotated[
    list[JointDeg],
    Field(min_length=6, max_length=6, description="J1..J6 in degrees"),
]
DeltaDeg = Annotated[float, Field(ge=-360.0, le=360.0, allow_inf_nan=False)]
DeltasDeg = Annotated[
    list[DeltaDeg],
    Field(min_length=6, max_length=6, description="J1..J6 increments in degrees"),
]
AffineCoord = Annotated[float, Field(ge=-5000.0, le=5000.0, allow_inf_nan=False)]
AffineVector = Annotated[
    list[AffineCoord],
    Field(
        min_length=6,
        max_length=48,
        description="6 algebra coordinates per calibrated camera, in the calibration's camera "
        "order: x, y translation (px), rotation (rad), dilation, shear, shear at 45° "
        "(log-scale); the last four must lie within ±3",
    ),
]
TargetName = Annotated[
    str,
    Field(
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$",
        description="1 to 64 letters, digits, '_', '.' or '-', starting with a letter or digit",
        examples=["above_dice1"],
    ),
]
Profile = Literal["min_jerk", "ramp"]
Duration = Annotated[
    float,
    Field(gt=0.0, le=120.0, allow_inf_nan=False, description="trajectory duration (s)"),
]
JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
CellStateName = Literal[
    "idle",
    "calibrating",
    "moving",
    "running_task",
    "jogging",
    "teaching",
    "gripping",
    "halted",
    "fault",
    "link_lost",
    "estop",
    "motors_off",
    "recovery_needed",
]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class _Response(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --- errors ---------------------------------------------------------------------------------


class ErrorDetail(_Response):
    """What went wrong."""

    code: str = Field(description="stable machine-readable code (see the README's table)")
    message: str = Field(description="one sentence for an operator")
    details: dict[str, Any] = Field(description="facts: names, values, limits")


class ErrorBody(_Response):
    """The body of every error response."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "error": {
                        "code": "BUSY",
                        "message": "another motion job is running; wait for it or cancel it",
                        "details": {},
                    }
                }
            ]
        },
    )

    error: ErrorDetail


# --- health and status ----------------------------------------------------------------------


class Health(_Response):
    """Liveness and readiness: ``status`` is ``ok`` whenever the service answers (a
    liveness probe restarts nothing for a faulted cell); ``ready`` is false while the cell
    is halted or faulted, until ``POST /reset``."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"status": "ok", "ready": False, "state": "fault"}]},
    )

    status: Literal["ok"] = "ok"
    ready: bool = Field(description="the cell can take motion commands (not halted or faulted)")
    state: CellStateName = Field(description="the cell's state")


class CameraStatus(_Response):
    """One camera, as the tracker stage sees it."""

    marker_visible: bool = Field(description="the latest filtered measurement has the marker")
    age_ms: float | None = Field(description="age of the last detection (ms), null if none")
    frames: int = Field(description="frames processed")
    tracker_errors: int = Field(description="frames the tracker failed on")
    dropped_frames: int = Field(
        description="frames dropped by the one-slot mailbox or lost by the camera itself"
    )
    fault: str | None = Field(None, description="why the camera delivers no frames now, or null")
    bad_frames: int = Field(
        0, description="frames refused before tracking: wrong shape, dtype or size"
    )
    bad_frame: str | None = Field(None, description="why the last of them was refused, or null")
    tracker_error: str | None = Field(
        None, description="the tracker's last exception, until it tracks a frame again, or null"
    )


class LoopStatsOut(BaseModel):
    """Control-loop statistics over the recent ticks (ms); period figures appear after two
    ticks, lateness after one."""

    model_config = ConfigDict(extra="allow")

    rate_hz: float
    ticks: int
    overruns: int
    period_p50_ms: float | None = None
    period_p99_ms: float | None = None
    period_max_ms: float | None = None
    period_error_p99_ms: float | None = None
    lateness_p50_ms: float | None = None
    lateness_p99_ms: float | None = None
    arrival_to_command_p50_ms: float | None = Field(
        None, description="a frame's arrival at the host to the command using it: the target"
    )
    arrival_to_command_p99_ms: float | None = None
    exposure_to_command_p50_ms: float | None = Field(
        None, description="the same from the frame's exposure (camera delivery included)"
    )
    exposure_to_command_p99_ms: float | None = None
    stages_p50_ms: dict[str, float | None] = Field(default_factory=dict)
    thread: str | None = Field(
        None,
        description="where the loop runs: 'SCHED_FIFO 50' (its own thread), 'normal (why "
        "not)', or 'main event loop'",
    )
    camera_threads: str | None = Field(
        None,
        description="the cameras' capture and tracker threads on wall time: 'SCHED_FIFO 40', "
        "'normal (why not)', or 'normal'; 'none (virtual time)' where the clock captures",
    )


class CurrentJob(_Response):
    """The job running now."""

    id: str
    kind: str
    progress: dict[str, Any]


class Fault(_Response):
    """A fault the cell raised."""

    code: str
    message: str
    t: float = Field(description="Unix time (s)")


class RobotLink(_Response):
    """The link to a networked robot controller (``driver: abb``)."""

    up: bool = Field(description="both sockets are connected and the state stream is fresh")
    state_age_ms: float | None = Field(description="age of the last joint state (ms)")
    state_rate_hz: float | None = Field(description="the state stream's measured rate")
    reconnects: int = Field(description="reconnections since the driver connected")
    last_error: str | None = Field(description="why the link was last lost")


class Status(_Response):
    """Everything an operator panel shows."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "state": "idle",
                    "halted": False,
                    "halt_reason": None,
                    "time_s": 12.5,
                    "virtual_time": True,
                    "joints_deg": [0.0, 10.0, -5.0, 0.0, 85.0, 0.0],
                    "gripper_closed": False,
                    "holding": False,
                    "cameras": {
                        "left": {
                            "marker_visible": True,
                            "age_ms": 8.1,
                            "frames": 375,
                            "tracker_errors": 0,
                            "dropped_frames": 0,
                        }
                    },
                    "loop": {"rate_hz": 50.0, "ticks": 0, "overruns": 0, "stages_p50_ms": {}},
                    "job": None,
                    "calibration_id": "3f2a9c0d1b7e",
                    "faults": [],
                }
            ]
        },
    )

    state: CellStateName
    halted: bool
    halt_reason: str | None
    time_s: float | None = Field(description="the cell's clock (s): wall or virtual")
    virtual_time: bool
    joints_deg: list[float | None]
    gripper_closed: bool
    holding: bool
    cameras: dict[str, CameraStatus]
    loop: LoopStatsOut
    job: CurrentJob | None
    calibration_id: str | None
    faults: list[Fault]
    robot_link: RobotLink | None = Field(
        None, description="the robot link's health (a networked robot, e.g. ABB); null in sim"
    )
    manual: bool = Field(
        False,
        description="the robot controller is in manual mode: every motion runs at "
        "safety.manual_speed_percent, and task jobs are refused unless safety.manual_jobs",
    )
    controller_faults: list[str] = Field(
        default_factory=list,
        description="what the robot controller reports wrong now (ESTOP, MOTORS_OFF, "
        "CONTROLLER_ERROR, MOTION_IMPOSSIBLE, RAPID_STOPPED, MCI_STOPPED); empty when nothing",
    )
    override_percent: int = Field(
        100, ge=1, le=100, description="the speed override (%) every motion runs at"
    )


class CellState(_Response):
    """The cell's state after /stop or /reset."""

    state: CellStateName
    halted: bool
    halt_reason: str | None


def _whole_number(v: Any) -> Any:
    """A JSON number with no fraction (``100.0``, an integer to JSON Schema) as an int; any
    other value is left to the strict integer check (``30.5`` and ``"30"`` are refused)."""
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return v


class OverrideRequest(_Request):
    """The speed override to set, as the pendant's: every motion's speed, in percent."""

    model_config = ConfigDict(
        extra="forbid", strict=True, json_schema_extra={"examples": [{"percent": 30}]}
    )

    percent: Annotated[int, BeforeValidator(_whole_number)] = Field(
        ge=1, le=100, description="1..100 % of the programmed speed"
    )


class Override(_Response):
    """The speed override in force."""

    percent: int = Field(ge=1, le=100, description="1..100 % of the programmed speed")


class StopRequest(_Request):
    """Why the operator stops the cell (optional)."""

    reason: str = Field("stop requested over the API", min_length=1, max_length=200)


class RecoverRequest(_Request):
    """The operator's word at the end of a part recovery."""

    release: bool = Field(
        description="true: open the gripper now (the part is put down, or may drop where "
        "it is); false: keep it closed (the part stays held, and a job that grasps refuses "
        "until the gripper is opened)"
    )


class Recovered(_Response):
    """The cell after ``POST /recover``."""

    state: CellStateName
    holding: bool = Field(description="the gripper holds a part, as the store records it")
    gripper_closed: bool | None = Field(description="the gripper as the driver reports it")


# --- jobs -----------------------------------------------------------------------------------


class JobAccepted(_Response):
    """A job was started; poll ``href`` for its state."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"job_id": "5c1e0a9b2f43", "href": "/jobs/5c1e0a9b2f43"}]},
    )

    job_id: str
    href: str


class Job(_Response):
    """A job record."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "id": "5c1e0a9b2f43",
                    "kind": "move",
                    "state": "succeeded",
                    "created_at": 1767225600.0,
                    "updated_at": 1767225604.2,
                    "request": {"target": "above_dice1", "duration_s": 3.0, "profile": "min_jerk"},
                    "result": {
                        "residual_px": 0.08,
                        "ticks": 212,
                        "duration_s": 4.2,
                        "cameras": ["left", "right"],
                    },
                    "error": None,
                    "href": "/jobs/5c1e0a9b2f43",
                }
            ]
        },
    )

    id: str
    kind: str = Field(description="calibrate, move, steps, or a task name")
    state: JobState
    created_at: float = Field(description="Unix time (s)")
    updated_at: float = Field(description="Unix time (s)")
    request: dict[str, Any]
    result: dict[str, Any] | None
    error: ErrorDetail | None
    href: str


class JobList(_Response):
    """Jobs, newest first."""

    jobs: list[Job]


# --- calibration ----------------------------------------------------------------------------


class DiagnosticWarning(_Response):
    """A named finding about the calibration (e.g. a camera nearly parallel to the marker)."""

    code: str
    message: str
    details: dict[str, Any]


class StereoAngle(BaseModel):
    """The angle between two cameras' views of the marker."""

    model_config = ConfigDict(extra="allow")

    cameras: list[int]
    angle_deg: float | None


class Diagnostics(BaseModel):
    """How well the Jacobian determines the joints (see cell.core.jacobian)."""

    model_config = ConfigDict(extra="allow")

    singular_values: list[float]
    condition_number: float | None = Field(description="of W·J; null when rank-deficient")
    rank: int
    joint_snr: list[float | None] = Field(description="calibration signal-to-noise per joint")
    joint_resolution_rad: list[float | None] = Field(
        description="per joint, σ of that joint as read from one frame (null: unobservable)"
    )
    mode_snr_per_rad: list[float | None]
    tilt_sensitivity: list[float | None]
    stereo_angle_deg: list[StereoAngle]
    weak_modes: list[str]
    warnings: list[DiagnosticWarning]


class Calibration(_Response):
    """The active calibration."""

    id: str
    created_at: float = Field(description="Unix time (s)")
    cameras: list[str] = Field(description="cameras in the order their rows are stacked in J")
    joints_deg: list[float] = Field(description="the joint pose of the test movements")
    jacobian: list[list[float]] = Field(description="J, 6k rows × 6 joints (per rad)")
    sigma: list[float] = Field(description="noise σ of each of the 6k affine modes")
    singular_values: list[float] = Field(description="of the weighted Jacobian W·J")
    condition_number: float | None = Field(description="of W·J; null when rank-deficient")
    rank: int
    weak_modes: list[str] = Field(description="affine modes the cameras observe weakly")
    warnings: list[DiagnosticWarning]
    diagnostics: Diagnostics


# --- jog, teach, targets, grip --------------------------------------------------------------


class JogAbsolute(_Request):
    """Move to absolute joint angles."""

    joints_deg: JointsDeg


class JogDelta(_Request):
    """Move by joint increments from where the robot is."""

    delta_deg: DeltasDeg


JogRequest = JogAbsolute | JogDelta


class Joints(_Response):
    """Where the robot is after a jog."""

    joints_deg: list[float]


class TeachRequest(_Request):
    """Teach-by-showing: the marker image now, per camera, becomes a named target.

    With ``object: "dice"`` the gripper stands at a grasp pose at one die: the die nearest
    the gripper (its image from before the fingers hid it) is stored with the marker's
    image, the relation between the two, which a job applies to any die found.
    """

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [{"name": "above_dice1"}, {"name": "grasp", "object": "dice"}]
        },
    )

    name: TargetName
    object: Literal["dice"] | None = Field(
        None, description='"dice": taught at a grasp pose at a die (teach-by-showing, §3.2)'
    )


class Target(_Response):
    """A taught target: the marker's affine pose per camera, relative to the reference."""

    name: str
    created_at: float = Field(description="Unix time (s)")
    calibration: str | None = Field(description="the calibration it is relative to")
    cameras: list[str]
    affine: list[float] = Field(description="6 algebra coordinates per camera")
    points: list[list[list[float]]] = Field(description="per camera, 4×2 marker points (px)")
    joints_deg: list[float] = Field(description="joints when taught (for the record only)")
    object: dict[str, Any] | None = Field(
        None,
        description="for a target taught at a die: the die's image per camera (top-face "
        "centre, corners, vertical edge, px); null for a pose",
    )


class TargetList(_Response):
    """Taught targets, by name."""

    targets: list[Target]


class Deleted(_Response):
    """What was deleted."""

    deleted: str


class GripRequest(_Request):
    """Close or open the gripper."""

    closed: bool


class GripResult(_Response):
    """The gripper after the command."""

    closed: bool
    holding: bool | None
    reason: str


# --- moves ----------------------------------------------------------------------------------


_SHARE_DESCRIPTION = (
    "fraction of duration_s for the segment that ends here; the segments without a share "
    "split what the others leave equally (the shares must add up to less than 1)"
)
Share = Annotated[
    float | None, Field(gt=0.0, lt=1.0, allow_inf_nan=False, description=_SHARE_DESCRIPTION)
]


class ViaTarget(_Request):
    """Pass through a taught target on the way."""

    target: TargetName
    share: Share = None


class ViaAffine(_Request):
    """Pass through an affine pose (6 per camera, against the reference image)."""

    affine: AffineVector
    share: Share = None


ViaPoint = ViaTarget | ViaAffine


class _MoveOptions(_Request):
    duration_s: Duration = 3.0
    profile: Profile = Field("min_jerk", description="trajectory profile in affine space")
    via: list[ViaPoint] = Field(
        default_factory=list,
        max_length=16,
        description="poses the trajectory passes through, in order (thesis Fig. 4.15: above "
        "the die, then straight down); the reference rests at each with min_jerk",
    )


class MoveToTarget(_MoveOptions):
    """Servo to a taught target."""

    target: TargetName


class MoveToAffine(_MoveOptions):
    """Servo to an absolute affine pose (relative to the calibration's reference image)."""

    affine: AffineVector


class MoveRelative(_MoveOptions):
    """Servo by an affine increment from where the marker is now."""

    relative: AffineVector


MoveRequest = MoveToTarget | MoveToAffine | MoveRelative


# --- job steps ------------------------------------------------------------------------------


class CalibrateStep(_Request):
    """Run the test movements."""

    step: Literal["calibrate"]


class JogAbsoluteStep(_Request):
    """Jog to absolute joint angles."""

    step: Literal["jog"]
    joints_deg: JointsDeg


class JogDeltaStep(_Request):
    """Jog by joint increments."""

    step: Literal["jog"]
    delta_deg: DeltasDeg


class TeachStep(_Request):
    """Teach the current marker image as a named target."""

    step: Literal["teach"]
    name: TargetName


class MoveTargetStep(_MoveOptions):
    """Servo to a taught target."""

    step: Literal["move"]
    target: TargetName


class MoveAffineStep(_MoveOptions):
    """Servo to an absolute affine pose."""

    step: Literal["move"]
    affine: AffineVector


class MoveRelativeStep(_MoveOptions):
    """Servo by an affine increment."""

    step: Literal["move"]
    relative: AffineVector


class WaitStep(_Request):
    """Wait, robot holding."""

    step: Literal["wait"]
    seconds: float = Field(ge=0.0, le=3600.0, allow_inf_nan=False)


class GripStep(_Request):
    """Close or open the gripper; a close that grasps nothing fails the job."""

    step: Literal["grip"]
    closed: bool


class ReleaseStep(_Request):
    """Open the gripper."""

    step: Literal["release"]


def _step_tag(v: Any) -> str | None:
    """Which step model a raw step is, so that an error names only that model's fields."""
    if isinstance(v, BaseModel):
        v = v.model_dump()
    if not isinstance(v, dict):
        return None
    kind = v.get("step")
    if kind == "jog":
        return "jog_delta" if "delta_deg" in v else "jog_absolute"
    if kind == "move":
        if "affine" in v:
            return "move_affine"
        return "move_relative" if "relative" in v else "move_target"
    return kind if kind in ("calibrate", "teach", "wait", "grip", "release") else None


Step = Annotated[
    Annotated[CalibrateStep, Tag("calibrate")]
    | Annotated[JogAbsoluteStep, Tag("jog_absolute")]
    | Annotated[JogDeltaStep, Tag("jog_delta")]
    | Annotated[TeachStep, Tag("teach")]
    | Annotated[MoveTargetStep, Tag("move_target")]
    | Annotated[MoveAffineStep, Tag("move_affine")]
    | Annotated[MoveRelativeStep, Tag("move_relative")]
    | Annotated[WaitStep, Tag("wait")]
    | Annotated[GripStep, Tag("grip")]
    | Annotated[ReleaseStep, Tag("release")],
    Discriminator(
        _step_tag,
        custom_error_type="unknown_step",
        custom_error_message="each step needs 'step': calibrate, jog, teach, move, wait, grip "
        "or release",
    ),
]


# The example of a steps job, in the schema and in the /jobs operation's examples.
STEPS_EXAMPLE: dict[str, Any] = {
    "steps": [
        {"step": "calibrate"},
        {"step": "jog", "delta_deg": [8.0, 0.0, 0.0, 0.0, 0.0, 10.0]},
        {"step": "teach", "name": "pose_a"},
        {"step": "jog", "delta_deg": [-8.0, 0.0, 0.0, 0.0, 0.0, -10.0]},
        {"step": "move", "target": "pose_a", "duration_s": 3.0},
        {"step": "wait", "seconds": 0.5},
    ]
}


class StepsJob(_Request):
    """A sequence of steps, run as one motion job."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [STEPS_EXAMPLE]},
    )

    steps: list[Step] = Field(min_length=1, max_length=32)


class TaskJob(_Request):
    """A named task from the task library."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {
                    "task": "dice_tower",
                    "params": {"grasp": "grasp", "place": "place", "count": 3},
                }
            ]
        },
    )

    task: str = Field(min_length=1, max_length=64)
    params: dict[str, Any] = Field(
        default_factory=dict, description="the task's parameters: see its schema in GET /tasks"
    )


JobRequest = TaskJob | StepsJob


class TaskInfo(_Response):
    """A task that ``POST /jobs {"task": name, "params": {...}}`` runs."""

    name: str
    summary: str
    source: str = Field(description="'builtin' (tasks/library) or the sequence file's path")
    params: dict[str, Any] = Field(description="the parameters' JSON schema")


class TaskList(_Response):
    """The built-in tasks and the users' sequences, by name."""

    tasks: list[TaskInfo]


# --- simulation -----------------------------------------------------------------------------


class SimObject(BaseModel):
    """A simulated object."""

    model_config = ConfigDict(extra="allow")

    pose: list[list[float]] = Field(description="4×4 pose in the world (m)")
    size_m: float | list[float]
    color: str | list[float]
    grasp_joints_deg: list[float] | None = Field(
        default=None,
        description="dice only: the operator's stand-in, 6 joint angles (deg) that grasp "
        "it from above, or null where unreachable",
    )
    approach_joints_deg: list[float] | None = Field(
        default=None,
        description="dice only: the grasp pose 10 cm higher (deg), where the gripper comes "
        "straight down from; null where unreachable",
    )


class SimPlace(BaseModel):
    """A place of the simulated scene: a thin flat pad on the table."""

    model_config = ConfigDict(extra="allow")

    pose: list[list[float]] = Field(description="4×4 pose of the pad's top-face centre (m)")
    size_m: list[float] = Field(description="[x, y] extents of the pad (m)")
    thickness_m: float
    color: str | list[float]
    grasp_joints_deg: list[float] | None = Field(
        description="the operator's stand-in: 6 joint angles (deg) that hold a die with its "
        "bottom resting on the pad, or null where unreachable"
    )
    approach_joints_deg: list[float] | None = Field(
        default=None, description="the place pose 10 cm higher (deg); null where unreachable"
    )
    stack: list[str] = Field(
        default_factory=list,
        description="the dice standing in a column on the pad, bottom up (the tower)",
    )
    height_m: float = Field(default=0.0, description="the stack's height above the pad (m)")


class SimGripper(BaseModel):
    """The simulated gripper."""

    model_config = ConfigDict(extra="allow")

    closed: bool
    opening_m: float
    holding: str | None = Field(description="the held object's name")


class SimCamera(BaseModel):
    """A simulated camera: its intrinsic matrix and its pose in the world."""

    model_config = ConfigDict(extra="allow")

    K: list[list[float]]
    pose: list[list[float]]


class SimTruth(BaseModel):
    """The simulator's ground truth, noise-free (only with the sim driver). Metres, and
    the world frame of DESIGN.md (z up, robot base at the origin, facing +x)."""

    model_config = ConfigDict(extra="allow")

    time: float = Field(description="the simulation's clock (s)")
    joints_deg: list[float]
    tool_pose: list[list[float]] = Field(description="4×4 pose of the TCP in the world")
    marker_world: list[list[float]] = Field(description="4×3 dot centres, tracker order")
    marker_normal: list[float]
    marker_px: dict[str, list[list[float]]] = Field(
        description="per camera, the exact 4×2 pinhole projections of the dots (px)"
    )
    marker_in_view: dict[str, bool]
    dice: dict[str, SimObject]
    clutter: dict[str, SimObject]
    places: dict[str, SimPlace] = Field(default_factory=dict)
    gripper: SimGripper
    cameras: dict[str, SimCamera]
