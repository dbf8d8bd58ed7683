"""``cell bench safety``: how soon the cell's stop reaches the robot, under load.

On the simulated cell on wall time (the API server in a thread, the cameras rendering), in
parts that share one cell (:data:`PARTS`; a part takes the :class:`SafetyCell` and
``quick`` and returns its figures, so that later parts, such as fault injection, are one
function more):

- ``stop``: ``POST /stop`` latency, from the request's arrival at the server (a timestamp
  taken by an ASGI middleware outside every other, before the token is checked) to the
  driver's ``stop`` being called (the robot object's ``stop`` wrapped here, in the
  benchmark only), p50/p99/max over >= 20 stops, each followed by ``/reset``, under
  (a) no load, (b) 100 req/s of ``GET /status`` from another client, (c) a flood of wrong
  tokens from another client (locked out after ``api.auth_max_failures``), and (d) that
  flood with the stops sent from the flooding, locked-out address itself.

The load generators run in processes of their own (they do not share the server's GIL),
open loop on absolute deadlines, from their own loopback addresses (127.0.0.x). Printed,
never asserted; the control period is printed beside the figures for scale.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import random
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from starlette.types import ASGIApp, Receive, Scope, Send

STOPS = 40  # per condition (quick: 20)
STATUS_RATE_HZ = 100.0
FLOOD_RATE_HZ = 400.0
STOP_CLIENT = "127.0.0.1"
LOAD_CLIENT = "127.0.0.2"
FLOOD_CLIENT = "127.0.0.3"


class ArrivalStamp:
    """ASGI middleware (outermost): the ``perf_counter`` time (s) at which each request
    to ``path`` arrives, before authentication or the body is read."""

    def __init__(self, app: ASGIApp, path: str, stamps: list[float]) -> None:
        self.app = app
        self.path = path
        self.stamps = stamps

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["path"] == self.path:
            self.stamps.append(time.perf_counter())
        await self.app(scope, receive, send)


@dataclass
class SafetyCell:
    """The running server, a client for it, and the two timestamp logs (perf_counter s)."""

    url: str
    token: str
    client: httpx.Client
    rate_hz: float  # the control loop's rate, for scale
    stops: int | None = None  # per condition (None: the part's own count)
    arrivals: list[float] = field(default_factory=list)  # POST /stop reached the server
    driver_stops: list[float] = field(default_factory=list)  # the driver's stop was called


def _client(address: str, base_url: str, token: str) -> httpx.Client:
    return httpx.Client(
        base_url=base_url,
        headers={"Authorization": f"Bearer {token}"},
        transport=httpx.HTTPTransport(local_address=address),
        timeout=30.0,
    )


@contextlib.contextmanager
def _load(cell: SafetyCell, address: str, token: str, rate_hz: float) -> Iterator[dict[str, Any]]:
    """A load generator process sending ``GET /status`` with ``token`` from ``address`` at
    ``rate_hz``; the dict it yields holds its report (rate, status codes) once it ends."""
    report: dict[str, Any] = {}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.bench.safety", cell.url, address, str(rate_hz), "300"],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "CELL_BENCH_TOKEN": token},
    )
    try:
        assert proc.stdout is not None
        if proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the load generator did not start")
        time.sleep(1.0)  # at its rate (and, for a flood, past the lockout) before stopping
        yield report
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        report.update(json.loads(out.strip().splitlines()[-1]))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def _stops(cell: SafetyCell, client: httpx.Client, n: int) -> dict[str, Any]:
    """``n`` stops, each followed by a reset: arrival -> driver stop, and the round trip (ms)."""
    latency, round_trip = [], []
    for i in range(n):
        cell.arrivals.clear()
        cell.driver_stops.clear()
        t = time.perf_counter()
        resp = client.post("/stop", json={"reason": f"bench stop {i}"})
        round_trip.append((time.perf_counter() - t) * 1e3)
        resp.raise_for_status()
        if len(cell.arrivals) != 1 or not cell.driver_stops:
            raise RuntimeError(
                f"stop {i}: {len(cell.arrivals)} arrivals, {len(cell.driver_stops)} driver stops"
            )
        latency.append((cell.driver_stops[0] - cell.arrivals[0]) * 1e3)
        client.post("/reset").raise_for_status()
        time.sleep(random.uniform(0.02, 0.06))  # not in step with the load's period
    lat, rt = np.asarray(latency), np.asarray(round_trip)
    return {
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()),
        "round_trip_p50_ms": float(np.percentile(rt, 50)),
        "round_trip_p99_ms": float(np.percentile(rt, 99)),
        "round_trip_max_ms": float(rt.max()),
        "stops": n,
    }


def part_stop(cell: SafetyCell, quick: bool) -> dict[str, Any]:
    """/stop arrival -> driver stop, p50/p99 (ms), with no load, under 100 req/s of
    /status, under a wrong-token flood from another client, and from the flooding client."""
    n = cell.stops or (20 if quick else STOPS)
    period_ms = 1e3 / cell.rate_hz
    wrong = f"{cell.token}-wrong"
    figures: dict[str, Any] = {}
    print(
        f"POST /stop, request arrival at the server -> the driver's stop called, {n} stops "
        f"each (one control period: {period_ms:g} ms at {cell.rate_hz:g} Hz):"
    )
    with (
        _client(STOP_CLIENT, cell.url, cell.token) as stopper,
        _client(FLOOD_CLIENT, cell.url, cell.token) as flooded,
    ):
        runs: list[tuple[str, str, Callable[[], Any], httpx.Client]] = [
            ("idle", "no load", contextlib.nullcontext, stopper),
            (
                "status_load",
                f"{STATUS_RATE_HZ:g} req/s GET /status from {LOAD_CLIENT}",
                lambda: _load(cell, LOAD_CLIENT, cell.token, STATUS_RATE_HZ),
                stopper,
            ),
            (
                "bad_token_flood",
                f"{FLOOD_RATE_HZ:g} req/s wrong tokens from {FLOOD_CLIENT} (locked out)",
                lambda: _load(cell, FLOOD_CLIENT, wrong, FLOOD_RATE_HZ),
                stopper,
            ),
            (
                "bad_token_flood_same_client",
                f"that flood, the stops from {FLOOD_CLIENT} itself",
                lambda: _load(cell, FLOOD_CLIENT, wrong, FLOOD_RATE_HZ),
                flooded,
            ),
        ]
        for key, label, load, client in runs:
            with load() as report:
                got = _stops(cell, client, n)
            figures[key] = got
            line = (
                f"  {label}: p50 {got['p50_ms']:.3f} ms, p99 {got['p99_ms']:.3f} ms, "
                f"max {got['max_ms']:.3f} ms; round trip p50 {got['round_trip_p50_ms']:.2f} "
                f"ms, p99 {got['round_trip_p99_ms']:.2f} ms"
            )
            if report:
                got["load"] = report
                codes = ", ".join(f"{c}: {k}" for c, k in sorted(report["codes"].items()))
                line += f" (load due at {report['rate_hz']:.0f} req/s; outcomes {codes})"
            print(line)
    return figures


#: The parts of the benchmark, in order: (name, function). Each part's figures are kept
#: under its name.
PARTS: list[tuple[str, Callable[[SafetyCell, bool], dict[str, Any]]]] = [
    ("stop", part_stop),
]


def bench_safety(quick: bool = False, stops: int | None = None) -> dict[str, Any]:
    """Every part of :data:`PARTS` on one simulated wall-time cell; their figures by part.

    ``quick``: 20 stops per condition instead of 40; ``stops`` sets the count (a test's
    short run).
    """
    from api.app import create_app
    from api.auth import ApiToken
    from api.server import ServerThread
    from cell.config import parse_config
    from tools.bench.runtime import stereo_cameras

    token = secrets.token_urlsafe(32)
    with tempfile.TemporaryDirectory(prefix="cell-bench-safety-") as tmp:
        config = parse_config(
            {
                "store": {"path": str(Path(tmp) / "cell.db")},
                "api": {"token_file": str(Path(tmp) / "api-token")},
                "robot": {"time": "wall"},
                # 320×240: two 640×480 render workers saturate a 2-core machine
                "cameras": stereo_cameras(320, 240),
            }
        )
        app = create_app(config, token=ApiToken(token, "generated"))
        arrivals: list[float] = []
        app.add_middleware(ArrivalStamp, path="/stop", stamps=arrivals)  # outermost
        with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=30.0) as c:
            cell = SafetyCell(
                srv.url, token, c, config.control.rate_hz, stops=stops, arrivals=arrivals
            )
            _time_driver_stop(app.state.runtime, cell.driver_stops)
            _warm_up(cell)
            figures: dict[str, Any] = {"control_rate_hz": config.control.rate_hz}
            for name, part in PARTS:
                figures[name] = part(cell, quick)
    return figures


def _warm_up(cell: SafetyCell) -> None:
    """Wait (bounded) until both cameras deliver fresh frames, as in service, then send a
    few stops that are not counted (the first request through each code path is slow)."""
    auth = {"Authorization": f"Bearer {cell.token}"}
    limit = time.monotonic() + 30.0
    while time.monotonic() < limit:
        cams = cell.client.get("/status", headers=auth).json()["cameras"]
        if all(v["marker_visible"] and (v["age_ms"] or 1e9) < 200 for v in cams.values()):
            break
        time.sleep(0.1)
    for _ in range(3):
        cell.client.post("/stop", headers=auth).raise_for_status()
        cell.client.post("/reset", headers=auth).raise_for_status()


def _time_driver_stop(runtime: Any, stamps: list[float]) -> None:
    """Wrap the runtime's robot's ``stop`` so that each call is timestamped (perf_counter
    s) as it is handed to the driver: the benchmark's instrument, not the product's."""
    robot = runtime.robot
    inner = robot.stop

    async def stop() -> None:
        stamps.append(time.perf_counter())
        await inner()

    setattr(robot, "stop", stop)  # noqa: B010 - an instance attribute over the method


# --- the load generator's process ----------------------------------------------------------


def _generate(url: str, address: str, token: str, rate_hz: float, limit_s: float) -> dict[str, Any]:
    """GET /status at ``rate_hz`` from ``address`` on absolute deadlines until SIGTERM (or
    ``limit_s``), up to 64 in flight: the rate of requests that fell due, and their
    outcomes (status codes answered; ``not sent`` while 64 were unanswered)."""
    return asyncio.run(_generate_async(url, address, token, rate_hz, limit_s))


async def _generate_async(
    url: str, address: str, token: str, rate_hz: float, limit_s: float
) -> dict[str, Any]:
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    codes: dict[str, int] = {}
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    transport = httpx.AsyncHTTPTransport(local_address=address, limits=limits)
    async with httpx.AsyncClient(
        base_url=url, headers={"Authorization": f"Bearer {token}"}, transport=transport
    ) as c:
        await asyncio.gather(*(c.get("/health") for _ in range(4)))  # connections first
        print("ready", flush=True)

        async def one() -> None:
            try:
                key = str((await c.get("/status", timeout=5.0)).status_code)
            except httpx.HTTPError:
                key = "error"
            codes[key] = codes.get(key, 0) + 1

        pending: set[asyncio.Task[None]] = set()
        t0 = time.perf_counter()
        i = 0
        while not stop.is_set() and time.perf_counter() - t0 < limit_s:
            delay = t0 + i / rate_hz - time.perf_counter()
            i += 1
            if delay > 0:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), delay)
                if stop.is_set():
                    break
            if len(pending) < 64:
                task = asyncio.create_task(one())
                pending.add(task)
                task.add_done_callback(pending.discard)
            else:
                codes["not sent"] = codes.get("not sent", 0) + 1
        elapsed = time.perf_counter() - t0
        if pending:
            await asyncio.wait(pending, timeout=10.0)
    return {"rate_hz": sum(codes.values()) / elapsed, "codes": codes}


def _main(argv: list[str]) -> int:
    """``python -m tools.bench.safety URL ADDRESS RATE_HZ LIMIT_S`` (token in
    ``CELL_BENCH_TOKEN``): the load generator."""
    url, address, rate, seconds = argv[0], argv[1], float(argv[2]), float(argv[3])
    print(json.dumps(_generate(url, address, os.environ["CELL_BENCH_TOKEN"], rate, seconds)))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
