"""The step interpreter: a sequence of steps (calibrate, jog, teach, move, wait, grip) run as
one motion job.

Steps arrive as plain dicts, ``{"step": "jog", "delta_deg": [...]}`` (the API has already
validated their shape). :func:`check_steps` refuses an unknown kind before the job starts;
:class:`StepInterpreter` runs them in order on a :class:`StepCell`, the motion primitives
of the coordinator that assume the job already holds the motion lock. The first failing
step fails the job.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from cell.core.errors import ConfigError
from cell.runtime.calibration import CalibrationResult
from cell.runtime.results import GripResult, JointsResult
from cell.runtime.servo_loop import ServoResult

STEP_KINDS = ("calibrate", "jog", "teach", "move", "wait", "grip")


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
    ) -> ServoResult:
        """One servo move to a taught target, an affine goal, or a relative one."""
        ...

    async def wait_now(self, seconds: float) -> WaitResult:
        """Wait on the cell clock (s)."""
        ...

    async def grip_now(self, closed: bool) -> GripResult:
        """Close or open the gripper; a close on nothing raises ``GraspFailed``."""
        ...


def check_steps(steps: list[dict[str, Any]]) -> None:
    """Refuse an empty sequence or an unknown step kind, before any motion.

    Raises:
        ConfigError: naming the step (1-based) and the known kinds.
    """
    if not steps:
        raise ConfigError("a job needs at least one step")
    for i, step in enumerate(steps):
        kind = step.get("step")
        if kind not in STEP_KINDS:
            raise ConfigError(
                f"step {i + 1}: unknown step {kind!r}; known: {', '.join(STEP_KINDS)}"
            )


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

    async def run(self, steps: list[dict[str, Any]]) -> StepsResult:
        """Run every step; the first one that raises ends the sequence with its error."""
        results: list[StepResult] = []
        for i, step in enumerate(steps):
            if self.on_step is not None:
                self.on_step(i + 1, len(steps), step["step"])
            results.append(await self.step(step))
        return StepsResult(results)

    async def step(self, step: dict[str, Any]) -> StepResult:
        """Run one step."""
        cell = self.cell
        kind = step["step"]
        if kind == "calibrate":
            return await cell.calibrate_now({})
        if kind == "jog":
            return await cell.jog_now(step.get("joints_deg"), step.get("delta_deg"))
        if kind == "teach":
            return await cell.teach_now(str(step["name"]))
        if kind == "move":
            return await cell.move_now(
                target=step.get("target"),
                affine=step.get("affine"),
                relative=step.get("relative"),
                duration_s=float(step.get("duration_s", 3.0)),
                profile=str(step.get("profile", "min_jerk")),
                progress={},
            )
        if kind == "wait":
            return await cell.wait_now(float(step["seconds"]))
        if kind == "grip":
            return await cell.grip_now(bool(step["closed"]))
        raise ConfigError(f"unknown step {kind!r}; known: {', '.join(STEP_KINDS)}")
