"""``dice_tower``: N dice (default 3) from anywhere the cameras see, stacked on the place
(thesis Fig. 4.17)."""

from __future__ import annotations

from pydantic import Field

from cell.runtime.coordinator import CellRuntime
from tasks.library._stack import StackParams, StackResult, check, stack
from tasks.registry import ProgressFn, TaskSpec


class DiceTowerParams(StackParams):
    """The taught grasp (at a die) and place, how many dice, and the segment times (s)."""

    count: int = Field(3, ge=1, le=8, description="how many dice to stack")


DiceTowerResult = StackResult


async def run(
    runtime: CellRuntime, params: DiceTowerParams, progress: ProgressFn
) -> DiceTowerResult:
    """Stack ``count`` dice on the place, each on the one below."""
    return await stack(runtime, params, progress, params.count)


SPEC = TaskSpec(
    name="dice_tower",
    summary="Stack N dice found by vision on the taught place, each on the one below.",
    params=DiceTowerParams,
    run=run,
    check=check,
)
