"""Server-sent events at /events: state changes, job progress, replay after a reconnect."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Callable
from typing import Any

import pytest

from api.events import STREAM_QUEUE, event_stream, format_dropped
from cell.runtime.events import EventBus
from tests.api.conftest import AUTH, Server

pytestmark = pytest.mark.serial  # event streams with timeouts on the wall clock


@pytest.fixture(scope="module")
def srv(server_factory: Callable[..., Server]) -> Server:
    return server_factory()


def parse_sse(text: str) -> list[dict[str, Any]]:
    """SSE text to a list of {id, event, data}; comments and retry lines are skipped."""
    events = []
    for block in text.split("\n\n"):
        fields: dict[str, str] = {}
        for line in block.splitlines():
            if not line or line.startswith(":"):
                continue
            key, _, value = line.partition(":")
            fields[key] = value.removeprefix(" ")
        if "data" in fields:
            events.append(
                {
                    "id": int(fields["id"]),
                    "event": fields["event"],
                    "data": json.loads(fields["data"]),
                }
            )
    return events


def _listen(
    srv: Server,
    seconds: float,
    out: list[str],
    ready: threading.Event,
    until: Callable[[list[dict[str, Any]]], bool] = lambda _: False,
) -> None:
    """Read the stream into ``out`` until it ends after ``seconds`` or, sooner, the events
    read so far satisfy ``until``."""
    with srv.client.stream("GET", "/events", params={"timeout_s": seconds}, headers=AUTH) as resp:
        assert resp.status_code == 200
        assert resp.headers["content-type"].startswith("text/event-stream")
        for chunk in resp.iter_text():
            if chunk.startswith("retry:"):
                ready.set()
            out.append(chunk)
            whole = "".join(out).rpartition("\n\n")[0]  # the events read to their end
            if until(parse_sse(whole)):
                return


def _job_over_and_idle(events: list[dict[str, Any]]) -> bool:
    """A job has ended and the cell has gone back to idle from running it."""
    return any(
        e["event"] == "job" and e["data"].get("state") == "succeeded" for e in events
    ) and any(
        e["event"] == "state"
        and (e["data"]["source"], e["data"]["target"]) == ("running_task", "idle")
        for e in events
    )


def test_state_changes_and_job_progress_arrive_as_events(srv: Server) -> None:
    chunks: list[str] = []
    ready = threading.Event()
    # the stream is read until the job below has ended and the cell is idle again (at most
    # 8 s: the server ends it then)
    t = threading.Thread(target=_listen, args=(srv, 8.0, chunks, ready, _job_over_and_idle))
    t.start()
    assert ready.wait(10)
    assert srv.post("/stop", json={"reason": "events test"}).status_code == 200
    assert srv.post("/reset").status_code == 200
    job = srv.post("/jobs", json={"steps": [{"step": "wait", "seconds": 0.2}]}).json()
    assert srv.wait_job(job["job_id"])["state"] == "succeeded"
    t.join(20)
    events = parse_sse("".join(chunks))
    ids = [e["id"] for e in events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    states = [(e["data"]["source"], e["data"]["target"]) for e in events if e["event"] == "state"]
    assert ("idle", "halted") in states and ("halted", "idle") in states
    assert ("idle", "running_task") in states and ("running_task", "idle") in states
    halted = next(e for e in events if e["event"] == "state" and e["data"]["target"] == "halted")
    assert halted["data"]["reason"] == "events test"
    mine = [
        e["data"] for e in events if e["event"] == "job" and e["data"]["job_id"] == job["job_id"]
    ]
    assert any(d.get("step") == 1 and d.get("of") == 1 for d in mine), mine
    assert mine[-1]["state"] == "succeeded"


def test_a_reconnecting_client_gets_what_it_missed(srv: Server) -> None:
    first = parse_sse(srv.get("/events", params={"since": 0, "timeout_s": 0.3}).text)
    assert first, "the backlog holds the earlier events"
    assert srv.post("/stop", json={"reason": "while away"}).status_code == 200
    assert srv.post("/reset").status_code == 200
    missed = srv.client.get(
        "/events",
        params={"timeout_s": 0.3},
        headers={**AUTH, "Last-Event-ID": str(first[-1]["id"])},
    )
    got = parse_sse(missed.text)
    assert got and all(e["id"] > first[-1]["id"] for e in got)
    assert any(e["event"] == "state" and e["data"]["reason"] == "while away" for e in got)


def test_a_stream_with_a_timeout_ends(srv: Server) -> None:
    resp = srv.get("/events", params={"timeout_s": 0.2})
    assert resp.status_code == 200
    assert resp.text.startswith("retry: 3000")


def test_a_slow_client_loses_its_oldest_events_and_is_told() -> None:
    """A client that reads nothing while the cell publishes holds at most STREAM_QUEUE
    events; the oldest go, and a comment line says how many before the next event."""
    published = STREAM_QUEUE * 4

    async def scenario() -> list[str]:
        bus = EventBus()
        stream = event_stream(bus, None, timeout_s=30.0)
        assert (await anext(stream)).startswith("retry:")  # subscribed from here on
        for i in range(published):
            bus.publish("info", n=i)
            await asyncio.sleep(0)  # the cell's loop runs on; the client reads nothing
        chunks = []
        while not chunks or f'"n":{published - 1}' not in chunks[-1]:
            chunks.append(await asyncio.wait_for(anext(stream), 5.0))
        await stream.aclose()
        return chunks

    chunks = asyncio.run(scenario())
    dropped = published - STREAM_QUEUE
    assert chunks[0] == format_dropped(dropped)
    got = parse_sse("".join(chunks))
    assert [e["data"]["n"] for e in got] == list(range(dropped, published))
