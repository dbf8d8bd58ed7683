"""One clock interface, two implementations: wall time and virtual time.

The runtime schedules everything through ``Clock.now`` and ``Clock.sleep_until``. On wall
time those are the monotonic clock and ``asyncio.sleep`` against absolute deadlines (so the
period does not drift). On virtual time, ``sleep_until`` advances the simulated cell to the
deadline, capturing every camera frame that falls due on the way, so the same runtime code
runs a 20-second servo in a few seconds of CPU, deterministically.
"""

from __future__ import annotations

import abc
import asyncio
import heapq
import time
from collections.abc import Callable
from typing import Protocol


class Clock(abc.ABC):
    """Seconds on the cell's time base."""

    virtual: bool = False

    @abc.abstractmethod
    def now(self) -> float:
        """The current time (s)."""

    @abc.abstractmethod
    async def sleep_until(self, t: float) -> None:
        """Return at time ``t`` (s), or at once if it has passed."""

    async def sleep(self, dt: float) -> None:
        """Sleep for ``dt`` seconds of this clock."""
        await self.sleep_until(self.now() + dt)


class WallClock(Clock):
    """The monotonic wall clock; deadlines are absolute, so periods never accumulate drift.

    Args:
        origin: ``time.monotonic()`` value that reads as 0 (e.g. the simulated cell's
            real-time origin, so frame timestamps and the loop share one time base).
    """

    def __init__(self, origin: float = 0.0) -> None:
        self.origin = origin

    def now(self) -> float:
        return time.monotonic() - self.origin

    async def sleep_until(self, t: float) -> None:
        target = t + self.origin
        delay = target - time.monotonic()
        if delay > 0.002:
            # asyncio's timer wakes up late by up to a millisecond; sleep short, then spin.
            await asyncio.sleep(delay - 0.0015)
        while time.monotonic() < target:
            await asyncio.sleep(0)


class DedicatedWallClock(WallClock):
    """The wall clock for a loop that owns its thread (the control loop's ``LoopThread``).

    The wait is one blocking ``time.sleep`` (a high-resolution timer, precise at SCHED_FIFO)
    rather than ``WallClock``'s asyncio sleep, which wakes on whole milliseconds, followed
    by a spin that would burn 15 % of a core at 100 Hz and 37 % at 250 Hz. Nothing else
    runs on that loop; it still runs its callbacks (a cancellation from the caller) once
    per wait.
    """

    async def sleep_until(self, t: float) -> None:
        delay = t + self.origin - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        await asyncio.sleep(0)


class SimulatedWorld(Protocol):
    """What virtual time needs of the simulated cell."""

    @property
    def time(self) -> float: ...

    def advance_to(self, t: float) -> None: ...


class VirtualClock(Clock):
    """Virtual time: the simulated cell's clock, advanced only by ``sleep_until``.

    ``add_periodic(period, callback)`` registers work (a camera capture) that runs at each
    multiple of ``period``, ``call_at(t, callback)`` work that runs once at ``t`` (a delayed
    frame's delivery); ``sleep_until`` steps the world to each due time, runs the
    callbacks, and then steps it to the deadline. Periodic work due at one moment (the
    cameras of one rate) runs together: first each one's ``prepare`` (a camera that renders
    in a process of its own starts its frame), then each callback in order, so that those
    frames render side by side.
    """

    virtual = True

    def __init__(self, world: SimulatedWorld) -> None:
        self._world = world
        # (due, order, period or None for once, callback)
        self._due: list[tuple[float, int, float | None, Callable[[float], None]]] = []
        self._prepare: dict[int, Callable[[float], None]] = {}  # order -> its prepare
        self._count = 0

    def now(self) -> float:
        return self._world.time

    def add_periodic(
        self,
        period: float,
        callback: Callable[[float], None],
        prepare: Callable[[float], None] | None = None,
    ) -> None:
        """Run ``callback(t)`` at every ``t`` that is a multiple of ``period`` (s) from now;
        where other periodic work is due at the same ``t``, ``prepare(t)`` runs before any
        of their callbacks."""
        self._count += 1
        if prepare is not None:
            self._prepare[self._count] = prepare
        heapq.heappush(self._due, (self.now(), self._count, period, callback))

    def call_at(self, t: float, callback: Callable[[float], None]) -> None:
        """Run ``callback(t)`` once, when the clock reaches ``t`` (s); at the next sleep if
        the world has moved past it meanwhile (a driver's own point-to-point move)."""
        self._count += 1
        heapq.heappush(self._due, (t, self._count, None, callback))

    async def sleep_until(self, t: float) -> None:
        while self._due and self._due[0][0] <= t:
            due, n, period, cb = heapq.heappop(self._due)
            if period is None:
                if due > self._world.time:
                    self._world.advance_to(due)
                cb(due)
                continue
            if due + period <= self._world.time:
                # The world moved on without us (a driver's own point-to-point move):
                # skip the missed captures rather than render a burst of stale frames.
                skipped = max(1, int((self._world.time - due) / period))
                heapq.heappush(self._due, (due + skipped * period, n, period, cb))
                continue
            batch = [(n, period, cb)]
            while self._due and self._due[0][0] == due:
                _, n2, period2, cb2 = self._due[0]
                if period2 is None or due + period2 <= self._world.time:
                    break  # a one-off, or one to skip: the next pass takes it
                heapq.heappop(self._due)
                batch.append((n2, period2, cb2))
            if due > self._world.time:
                self._world.advance_to(due)
            if len(batch) > 1:
                for n2, _, _ in batch:
                    prepare = self._prepare.get(n2)
                    if prepare is not None:
                        prepare(due)
            for n2, period2, cb2 in batch:
                cb2(due)
                heapq.heappush(self._due, (due + period2, n2, period2, cb2))
            # Yield after each moment's frames, so that a long sleep (a wait step) does not
            # freeze the API: a /status or a /stop is served between frames.
            await asyncio.sleep(0)
        if t > self._world.time:
            self._world.advance_to(t)
        # Let other tasks (the API, job bookkeeping) run between ticks.
        await asyncio.sleep(0)
