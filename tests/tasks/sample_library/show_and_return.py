"""A real task on real primitives: jog away, teach there, jog back, servo to what was taught.

The registry's tests run it until the built-in jobs of ``tasks.library`` exist.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from cell.core.errors import NotCalibrated
from cell.runtime.coordinator import CellRuntime
from tasks.registry import ProgressFn, TaskSpec


class ShowAndReturnParams(BaseModel):
    """Where to jog (deg), the name to teach, and how long the move back takes (s)."""

    model_config = ConfigDict(extra="forbid")

    delta_deg: Annotated[list[float], Field(min_length=6, max_length=6)]
    name: str = Field("shown", pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    duration_s: float = Field(1.0, gt=0.0, le=60.0)


class ShowAndReturnResult(BaseModel):
    """The taught target and the move's final residual (px)."""

    taught: str
    residual_px: float


def check(runtime: CellRuntime, params: ShowAndReturnParams) -> None:
    """Teaching needs a calibration."""
    if runtime.store.active_calibration() is None:
        raise NotCalibrated("show_and_return teaches a target: calibrate the cell first")


async def run(
    runtime: CellRuntime, params: ShowAndReturnParams, progress: ProgressFn
) -> ShowAndReturnResult:
    """Jog by ``delta_deg``, teach ``name``, jog back, servo to ``name``."""
    progress("jog_away", delta_deg=params.delta_deg)
    await runtime.jog_now(None, params.delta_deg)
    progress("teach", name=params.name)
    await runtime.teach_now(params.name)
    progress("jog_back")
    await runtime.jog_now(None, [-x for x in params.delta_deg])
    progress("move", target=params.name)
    res = await runtime.move_now(
        target=params.name,
        affine=None,
        relative=None,
        duration_s=params.duration_s,
        profile="min_jerk",
        progress={},
    )
    return ShowAndReturnResult(taught=params.name, residual_px=res.residual_px)


SPEC = TaskSpec(
    name="show_and_return",
    summary="Jog away, teach the pose there, jog back and servo to it.",
    params=ShowAndReturnParams,
    run=run,
    check=check,
)
