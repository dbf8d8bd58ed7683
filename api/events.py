"""Server-sent events from the cell's event bus: ``id``, ``event`` and JSON ``data`` lines.

A client that reconnects with ``Last-Event-ID`` (or ``?since=``) first gets the recent events
it missed, from the bus's backlog. A comment line every 15 s keeps proxies from closing an
idle stream. A slow client loses its oldest events (the bus never blocks the cell): each
stream buffers at most ``STREAM_QUEUE`` events, drops the oldest beyond that, and says so in
a comment line (``: dropped N events ...``) before the next event it sends. The gap also shows
in the ids; a client that must see everything reconnects with ``Last-Event-ID``.

FastAPI's own ``EventSourceResponse`` is not used: it bounds nothing itself (its producer
waits on the client), so the bound would still have to be this queue.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import AsyncIterator

from starlette.responses import StreamingResponse

from api.errors import jsonable
from cell.runtime.events import CellEvent, EventBus

log = logging.getLogger(__name__)

KEEPALIVE_S = 15.0
# Events buffered per stream for a client that reads slower than the cell publishes; a few
# seconds of a busy job's progress events.
STREAM_QUEUE = 256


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


def format_dropped(n: int) -> str:
    """The comment line that tells a slow client it lost ``n`` events."""
    return (
        f": dropped {n} events (this client reads too slowly); reconnect with Last-Event-ID "
        "to replay the backlog\n\n"
    )


async def event_stream(
    bus: EventBus,
    since: int | None,
    timeout_s: float | None,
) -> AsyncIterator[str]:
    """The SSE text of ``bus``'s events from now on (after the backlog past ``since``),
    until the client leaves or ``timeout_s`` (s) has passed.

    At most ``STREAM_QUEUE`` events wait for a slow client; older ones are dropped, counted,
    and reported in a comment line before the next event sent.
    """
    loop = asyncio.get_running_loop()
    end = None if timeout_s is None else loop.time() + timeout_s
    queue: asyncio.Queue[CellEvent] = asyncio.Queue(STREAM_QUEUE)
    dropped = 0  # since the last report to the client
    total_dropped = 0

    async def pump() -> None:
        nonlocal dropped, total_dropped
        async for ev in bus.subscribe():
            if queue.full():
                queue.get_nowait()
                dropped += 1
                total_dropped += 1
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
            if dropped:
                n, dropped = dropped, 0
                yield format_dropped(n)
            if ev.id > last:
                yield format_event(ev)
                last = ev.id
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        if total_dropped:
            log.warning("an event stream dropped %d events for a slow client", total_dropped)
