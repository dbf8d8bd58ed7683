"""A small publish/subscribe bus for cell events (state changes, job progress, faults).

Publishing never blocks: each subscriber has a bounded queue, and a subscriber that falls
behind loses its oldest events (counted in ``dropped``) rather than slowing the loop.
"""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class CellEvent:
    """One event.

    Attributes:
        id: increasing event number.
        type: ``state``, ``job``, ``fault`` or ``info``.
        t: Unix time (s).
        data: JSON-serialisable payload.
    """

    id: int
    type: str
    t: float
    data: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        """The event as plain JSON data."""
        return {"id": self.id, "type": self.type, "t": self.t, **self.data}


@dataclass
class _Subscriber:
    queue: asyncio.Queue[CellEvent]
    dropped: int = 0


@dataclass
class EventBus:
    """Fan-out of events to any number of async subscribers, plus a short backlog."""

    backlog: int = 200
    queue_size: int = 500
    listener: Callable[[CellEvent], None] | None = None
    _ids: itertools.count[int] = field(default_factory=lambda: itertools.count(1))
    _subs: list[_Subscriber] = field(default_factory=list)
    _recent: list[CellEvent] = field(default_factory=list)
    _loop: asyncio.AbstractEventLoop | None = None
    _taps: list[Callable[[CellEvent], None]] = field(default_factory=list)

    def tap(self, fn: Callable[[CellEvent], None]) -> Callable[[], None]:
        """Call ``fn(event)`` inside every :meth:`publish`, in the publisher's thread, before
        the event reaches any subscriber; returns the function that removes the tap.

        For what must see the cell exactly as it stands when the event happens (the API's
        truth snapshots); ``fn`` must be quick and must not raise.
        """
        self._taps.append(fn)
        return lambda: self._taps.remove(fn)

    def publish(self, type_: str, **data: Any) -> CellEvent:
        """Send an event to every subscriber without waiting; safe from any thread."""
        ev = CellEvent(next(self._ids), type_, time.time(), data)
        self._recent.append(ev)
        del self._recent[: -self.backlog]
        if self.listener is not None:
            self.listener(ev)
        for fn in list(self._taps):
            fn(ev)
        loop = self._loop
        if loop is not None and _running_loop() is not loop:
            loop.call_soon_threadsafe(self._deliver, ev)
        else:
            self._deliver(ev)
        return ev

    def _deliver(self, ev: CellEvent) -> None:
        for sub in self._subs:
            if sub.queue.full():
                sub.queue.get_nowait()
                sub.dropped += 1
            sub.queue.put_nowait(ev)

    def recent(self) -> list[CellEvent]:
        """The last events, oldest first."""
        return list(self._recent)

    async def subscribe(self) -> AsyncIterator[CellEvent]:
        """Events from now on, until the consumer stops iterating."""
        self._loop = asyncio.get_running_loop()
        sub = _Subscriber(asyncio.Queue(self.queue_size))
        self._subs.append(sub)
        try:
            while True:
                yield await sub.queue.get()
        finally:
            self._subs.remove(sub)


def _running_loop() -> asyncio.AbstractEventLoop | None:
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None
