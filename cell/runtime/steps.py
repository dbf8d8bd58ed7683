"""The step interpreter: a sequence of typed steps (calibrate, jog, teach, move, wait, grip,
release) run as one motion job.

A step is a pydantic model, one per kind, told apart by its ``step`` field (a discriminated
union, :data:`Step`; unknown keys refused). :func:`parse_steps` turns plain data (a job's
JSON, a sequence file's resolved steps) into steps before the job starts, and an error
names the step (1-based index and kind) and the field. :class:`StepInterpreter` runs them
in order on a :class:`StepCell`, the motion primitives of the coordinator that assume the
job already holds the motion lock. The first failing step fails the job.

A ``move`` step may pass through ``via`` points on the way (thesis Fig. 4.15): taught
targets or affine poses, each with an optional share of the move's duration.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from cell.core.errors import ConfigError, NotCalibrated, TargetUnknown
from cell.runtime.calibration import CalibrationResult
from cell.runtime.results import GripResult, JointsResult
from cell.runtime.servo_loop import ServoResult

STEP_KINDS = ("calibrate", "jog", "teach", "move", "wait", "grip", "release")

TARGET_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
TargetName = Annotated[str, Field(pattern=TARGET_NAME)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Six = Annotated[list[Finite], Field(min_length=6, max_length=6)]
AffinePose = Annotated[list[Finite], Field(min_length=6, max_length=96)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _exactly_one(model: BaseModel, names: tuple[str, ...]) -> None:
    given = [n for n in names if getattr(model, n) is not None]
    if len(given) != 1:
        raise ValueError(f"give exactly one of {', '.join(names)} (got {len(given)})")


class Via(_Strict):
    """A pose a move passes through: a taught target or an affine pose (6 per camera),
    with the share of the move's duration spent reaching it (None: an equal split)."""

    target: TargetName | None = None
    affine: AffinePose | None = None
    share: float | None = Field(None, gt=0.0, lt=1.0)

    @model_validator(mode="after")
    def _one_pose(self) -> Via:
        _exactly_one(self, ("target", "affine"))
        return self


class CalibrateStep(_Strict):
    """Make the test movements from where the robot stands."""

    step: Literal["calibrate"]


class JogStep(_Strict):
    """Point-to-point to absolute joints, or by increments (deg)."""

    step: Literal["jog"]
    joints_deg: Six | None = None
    delta_deg: Six | None = None

    @model_validator(mode="after")
    def _one_target(self) -> JogStep:
        _exactly_one(self, ("joints_deg", "delta_deg"))
        return self


class TeachStep(_Strict):
    """Teach the target ``name`` from the images of the robot standing still."""

    step: Literal["teach"]
    name: TargetName


class MoveStep(_Strict):
    """One servo move to a taught target, an affine pose, or by an affine increment,
    through ``via`` points, over ``duration_s`` (s) in all."""

    step: Literal["move"]
    target: TargetName | None = None
    affine: AffinePose | None = None
    relative: AffinePose | None = None
    via: list[Via] = Field(default_factory=list, max_length=16)
    duration_s: float = Field(3.0, gt=0.0, le=120.0, allow_inf_nan=False)
    profile: Literal["min_jerk", "ramp"] = "min_jerk"

    @model_validator(mode="after")
    def _one_goal(self) -> MoveStep:
        _exactly_one(self, ("target", "affine", "relative"))
        return self


class WaitStep(_Strict):
    """Wait on the cell clock (s), the robot holding."""

    step: Literal["wait"]
    seconds: float = Field(ge=0.0, le=3600.0, allow_inf_nan=False)


class GripStep(_Strict):
    """Close (default) or open the gripper; a close on nothing fails the job."""

    step: Literal["grip"]
    closed: bool = True


class ReleaseStep(_Strict):
    """Open the gripper."""

    step: Literal["release"]


Step = Annotated[
    CalibrateStep | JogStep | TeachStep | MoveStep | WaitStep | GripStep | ReleaseStep,
    Field(discriminator="step"),
]
_STEP: TypeAdapter[Step] = TypeAdapter(Step)
STEP_MODELS = (CalibrateStep, JogStep, TeachStep, MoveStep, WaitStep, GripStep, ReleaseStep)


def _field(loc: Sequence[int | str]) -> str:
    # pydantic's location starts with the model's tag; the field follows it
    parts = [str(p) for p in loc]
    if parts and parts[0] in STEP_KINDS:
        parts = parts[1:]
    return ".".join(parts) or "(the step)"


def parse_step(raw: Mapping[str, Any] | BaseModel, index: int) -> Step:
    """One step from plain data; ``index`` is its 1-based place in the sequence.

    Raises:
        ConfigError: naming the step (index and kind) and the field, in one sentence, with
            ``step``, ``kind`` and ``field`` in its details.
    """
    if isinstance(raw, STEP_MODELS):
        return raw
    data = raw.model_dump(exclude_none=True) if isinstance(raw, BaseModel) else dict(raw)
    kind = data.get("step")
    if kind not in STEP_KINDS:
        raise ConfigError(
            f"step {index}: unknown step {kind!r}; known: {', '.join(STEP_KINDS)}",
            step=index,
            kind=kind,
            field="step",
        )
    try:
        return _STEP.validate_python(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = _field(err["loc"])
        reason = str(err["msg"]).removeprefix("Value error, ")
        raise ConfigError(
            f"step {index} ({kind}): field {where!r}: {reason}",
            step=index,
            kind=kind,
            field=where,
            problems=[{"field": _field(e["loc"]), "reason": e["msg"]} for e in exc.errors()],
        ) from None


def parse_steps(raw: Sequence[Mapping[str, Any] | BaseModel]) -> list[Step]:
    """Every step of a sequence, typed; refuses an empty one (see :func:`parse_step`)."""
    if not raw:
        raise ConfigError("a job needs at least one step")
    return [parse_step(st, i + 1) for i, st in enumerate(raw)]


def check_steps(steps: Sequence[Mapping[str, Any] | BaseModel]) -> None:
    """Refuse an empty sequence or a malformed step, before any motion.

    Raises:
        ConfigError: naming the step (1-based) and the field.
    """
    parse_steps(steps)


def check_ready(steps: Sequence[Step], *, known: Callable[[str], bool], calibrated: bool) -> None:
    """Refuse, before any motion, a sequence that would fail for want of a target or a
    calibration: a move (or via point) to a target neither taught yet (``known``) nor by an
    earlier teach step, or a teach or move before any calibrate step on an uncalibrated
    cell.

    Raises:
        NotCalibrated, TargetUnknown: naming the step (1-based index and kind).
    """
    taught: set[str] = set()
    for i, st in enumerate(steps, start=1):
        if isinstance(st, CalibrateStep):
            calibrated = True
        elif isinstance(st, TeachStep | MoveStep) and not calibrated:
            raise NotCalibrated(
                f"step {i} ({st.step}) needs a calibration, and the cell is not calibrated "
                "and no calibrate step comes before it",
                step=i,
                kind=st.step,
            )
        if isinstance(st, TeachStep):
            taught.add(st.name)
        elif isinstance(st, MoveStep):
            names = [("target", st.target)] + [
                (f"via.{j}.target", v.target) for j, v in enumerate(st.via)
            ]
            for where, name in names:
                if name is not None and name not in taught and not known(name):
                    raise TargetUnknown(
                        f"step {i} (move): field {where!r}: there is no taught target "
                        f"named {name!r}, and no earlier step teaches it",
                        step=i,
                        kind="move",
                        field=where,
                        name=name,
                    )


@dataclass(frozen=True)
class TeachResult:
    """A taught target's name."""

    name: str


@dataclass(frozen=True)
class WaitResult:
    """How long the step waited on the cell clock (s)."""

    waited_s: float


StepResult = CalibrationResult | JointsResult | TeachResult | ServoResult | WaitResult | GripResult


@dataclass(frozen=True)
class StepsResult:
    """Each step's result, in order."""

    steps: list[StepResult]


class StepCell(Protocol):
    """The motion primitives a step runs; the job holds the motion lock around them."""

    async def calibrate_now(self, progress: dict[str, Any]) -> CalibrationResult:
        """Make the test movements from where the robot stands."""
        ...

    async def jog_now(
        self, joints_deg: list[float] | None, delta_deg: list[float] | None
    ) -> JointsResult:
        """Point-to-point to absolute joints or by increments (deg); refused beyond limits."""
        ...

    async def teach_now(self, name: str) -> TeachResult:
        """Teach ``name`` from the images of the robot standing still."""
        ...

    async def move_now(
        self,
        *,
        target: str | None,
        affine: list[float] | None,
        relative: list[float] | None,
        duration_s: float,
        profile: str,
        progress: dict[str, Any],
        via: Sequence[Via] = (),
    ) -> ServoResult:
        """One servo move to a taught target, an affine goal, or a relative one."""
        ...

    async def wait_now(self, seconds: float) -> WaitResult:
        """Wait on the cell clock (s)."""
        ...

    async def grip_now(self, closed: bool) -> GripResult:
        """Close or open the gripper; a close on nothing raises ``GraspFailed``."""
        ...


class StepInterpreter:
    """Runs checked steps one after another on ``cell``.

    Args:
        cell: the coordinator's motion primitives.
        on_step: called before each step with (1-based index, count, kind), for progress
            and events.
    """

    def __init__(
        self, cell: StepCell, on_step: Callable[[int, int, str], None] | None = None
    ) -> None:
        self.cell = cell
        self.on_step = on_step

    async def run(self, steps: Sequence[Step]) -> StepsResult:
        """Run every step; the first one that raises ends the sequence with its error."""
        results: list[StepResult] = []
        for i, step in enumerate(steps):
            if self.on_step is not None:
                self.on_step(i + 1, len(steps), step.step)
            results.append(await self.step(step))
        return StepsResult(results)

    async def step(self, step: Step) -> StepResult:
        """Run one step."""
        cell = self.cell
        if isinstance(step, CalibrateStep):
            return await cell.calibrate_now({})
        if isinstance(step, JogStep):
            return await cell.jog_now(step.joints_deg, step.delta_deg)
        if isinstance(step, TeachStep):
            return await cell.teach_now(step.name)
        if isinstance(step, MoveStep):
            return await cell.move_now(
                target=step.target,
                affine=step.affine,
                relative=step.relative,
                via=step.via,
                duration_s=step.duration_s,
                profile=step.profile,
                progress={},
            )
        if isinstance(step, WaitStep):
            return await cell.wait_now(step.seconds)
        if isinstance(step, GripStep):
            return await cell.grip_now(step.closed)
        return await cell.grip_now(False)
