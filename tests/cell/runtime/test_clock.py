"""Wall clocks: absolute deadlines, never returning early, on either kind of loop; the
virtual clock's work due together."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import pytest

from cell.runtime.clock import DedicatedWallClock, VirtualClock, WallClock

pytestmark = pytest.mark.serial  # the wall clock's deadlines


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


class _World:
    """A world that only keeps time (what a VirtualClock needs of one)."""

    time = 0.0

    def advance_to(self, t: float) -> None:
        self.time = t


def test_virtual_work_due_together_is_prepared_before_any_of_it_runs() -> None:
    world = _World()
    clock = VirtualClock(world)
    log: list[tuple[str, float]] = []

    def note(what: str) -> Callable[[float], None]:
        return lambda t: log.append((what, t))

    clock.add_periodic(0.1, note("a"), prepare=note("prep a"))
    clock.add_periodic(0.1, note("b"), prepare=note("prep b"))
    clock.add_periodic(0.25, note("c"), prepare=note("prep c"))  # due with them at 0 and 0.5

    asyncio.run(clock.sleep_until(0.5 + 1e-9))
    at = {t: [w for w, u in log if u == t] for t in sorted({u for _, u in log})}
    # each moment: every prepare first, then the callbacks in the order they were added
    assert at[0.0] == ["prep a", "prep b", "prep c", "a", "b", "c"]
    assert at[0.1] == ["prep a", "prep b", "a", "b"]
    assert at[0.25] == ["c"]  # alone: nothing to draw beside it, no prepare
    assert [w for w, _ in log].count("a") == 6  # 0, 0.1, ..., 0.5: every frame once
    assert world.time == pytest.approx(0.5 + 1e-9)
