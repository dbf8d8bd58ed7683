"""``pick_place``: one die, found anywhere the cameras see, to the taught place."""

from __future__ import annotations

from pydantic import Field

from cell.runtime.coordinator import CellRuntime
from tasks.library._stack import StackParams, StackResult, check, stack
from tasks.registry import ProgressFn, TaskSpec


class PickPlaceParams(StackParams):
    """The taught grasp (at a die) and place, which die (the cell's label, e.g.
    ``die-1``; default the first it labels), and the segment times (s)."""

    die: str | None = Field(None, pattern=r"^die-[0-9]{1,4}$", description="the die to take")


async def run(runtime: CellRuntime, params: PickPlaceParams, progress: ProgressFn) -> StackResult:
    """Take one die (the first the cell labels) and put it on the place."""
    return await stack(runtime, params, progress, 1, first=params.die)


SPEC = TaskSpec(
    name="pick_place",
    summary="Pick one die found by vision and put it on the taught place.",
    params=PickPlaceParams,
    run=run,
    check=check,
)
