"""Server-sent events from the cell's event bus: ``id``, ``event`` and JSON ``data`` lines.

A client that reconnects with ``Last-Event-ID`` (or ``?since=``) first gets the recent events
it missed, from the bus's backlog. A comment line every 15 s keeps proxies from closing an
idle stream. A slow client loses its oldest events (the bus never blocks the cell).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import AsyncIterator

from starlette.responses import StreamingResponse

from api.errors import jsonable
from cell.runtime.events import CellEvent, EventBus

KEEPALIVE_S = 15.0


class EventStreamResponse(StreamingResponse):
    """A ``text/event-stream`` response that no cache or proxy buffers."""

    media_type = "text/event-stream"

    def __init__(self, content: AsyncIterator[str]) -> None:
        super().__init__(
            content,
            media_type=self.media_type,
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )


def format_event(ev: CellEvent) -> str:
    """One event in the SSE wire format."""
    data = json.dumps(jsonable(ev.as_dict()), separators=(",", ":"))
    return f"id: {ev.id}\nevent: {ev.type}\ndata: {data}\n\n"


async def event_stream(
    bus: EventBus, since: int | None, timeout_s: float | None
) -> AsyncIterator[str]:
    """The SSE text of ``bus``'s events from now on (after the backlog past ``since``),
    until the client leaves or ``timeout_s`` has passed."""
    loop = asyncio.get_running_loop()
    end = None if timeout_s is None else loop.time() + timeout_s
    queue: asyncio.Queue[CellEvent] = asyncio.Queue()

    async def pump() -> None:
        async for ev in bus.subscribe():
            queue.put_nowait(ev)

    task = loop.create_task(pump())
    try:
        await asyncio.sleep(0)  # let the pump subscribe before the backlog is read
        yield "retry: 3000\n\n"
        last = 0
        if since is not None:
            for ev in bus.recent():
                if ev.id > since:
                    yield format_event(ev)
                    last = ev.id
        while True:
            wait = KEEPALIVE_S if end is None else min(KEEPALIVE_S, end - loop.time())
            if wait <= 0:
                return
            try:
                ev = await asyncio.wait_for(queue.get(), wait)
            except TimeoutError:
                if end is not None and loop.time() >= end:
                    return
                yield ": keep-alive\n\n"
                continue
            if ev.id > last:
                yield format_event(ev)
                last = ev.id
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
