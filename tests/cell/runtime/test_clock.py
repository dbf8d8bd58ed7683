"""Wall clocks: absolute deadlines, never returning early, on either kind of loop."""

from __future__ import annotations

import asyncio
import time

import pytest

from cell.runtime.clock import DedicatedWallClock, WallClock


@pytest.mark.parametrize("cls", [WallClock, DedicatedWallClock])
def test_a_wall_clock_never_wakes_before_its_deadline(cls: type[WallClock]) -> None:
    clock = cls(origin=time.monotonic() - 100.0)  # reads 100 s now

    async def ticks() -> list[float]:
        assert clock.now() == pytest.approx(100.0, abs=0.5)
        late = []
        deadline = clock.now()
        for period in (0.0005, 0.003, 0.01, 0.0005):
            deadline += period
            await clock.sleep_until(deadline)
            late.append(clock.now() - deadline)
        await clock.sleep_until(deadline - 1.0)  # a past deadline returns
        return late

    assert all(x >= 0.0 for x in asyncio.run(ticks()))
