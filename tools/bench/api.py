"""``cell bench api``: GET /status latency under load while a move runs, and what that load
does to the control loop's timing.

On the simulated cell on wall time (real-time pacing, 100 Hz loop): calibrate, then run two
equal servo moves. During the first nothing else talks to the API; during the second a
separate process (so that it does not share the server's GIL) sends GET /status at a fixed
100 requests/s. Printed: /status p50/p99 latency under load, and the loop's p99 period error
for each move. Everything stays on 127.0.0.1 and every loop is bounded.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

RATE_HZ = 100.0
MOVE_S = 15.0
CONTROL_HZ = 100.0
# The two taught poses the moves go between: home and this offset (deg per joint).
OFFSET_DEG = [2.0, -1.0, 1.0, 2.0, 2.0, 2.0]


def _load(url: str, token: str, rate_hz: float, limit_s: float) -> dict[str, Any]:
    """GET /status at ``rate_hz`` on absolute deadlines until SIGTERM (or ``limit_s``);
    latencies in ms.

    Open loop: each request starts on its deadline whether or not the previous ones have
    answered (up to 32 in flight), so a slow answer shows up as latency, not as a lower
    request rate.
    """
    return asyncio.run(_load_async(url, token, rate_hz, limit_s))


async def _load_async(url: str, token: str, rate_hz: float, limit_s: float) -> dict[str, Any]:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    lat: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=32, max_keepalive_connections=32)
    async with httpx.AsyncClient(
        base_url=url, headers={"Authorization": f"Bearer {token}"}, limits=limits
    ) as c:
        await asyncio.gather(*(c.get("/health") for _ in range(4)))  # open connections first
        print("ready", flush=True)

        async def one() -> None:
            nonlocal errors
            s = time.perf_counter()
            try:
                ok = (await c.get("/status", timeout=5.0)).status_code == 200
            except httpx.HTTPError:
                ok = False
            lat.append((time.perf_counter() - s) * 1e3)
            errors += not ok

        pending: set[asyncio.Task[None]] = set()
        t0 = time.perf_counter()
        i = 0
        while not stop.is_set() and time.perf_counter() - t0 < limit_s:
            due = t0 + i / rate_hz
            i += 1
            delay = due - time.perf_counter()
            if delay > 0:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), delay)
                if stop.is_set():
                    break
            if len(pending) < 32:
                task = asyncio.create_task(one())
                pending.add(task)
                task.add_done_callback(pending.discard)
            else:
                errors += 1  # 32 requests unanswered: count the one not sent as failed
        elapsed = time.perf_counter() - t0
        if pending:
            await asyncio.wait(pending, timeout=10.0)
    return {"latency_ms": lat, "errors": errors, "rate_hz": len(lat) / elapsed}


def _wait(c: httpx.Client, href: str, limit_s: float) -> dict[str, Any]:
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        job: dict[str, Any] = c.get(href).json()
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.25)
    raise RuntimeError(f"{href} did not finish within {limit_s:g} s")


def bench_api(quick: bool = False) -> dict[str, Any]:
    """/status p50/p99 under 100 req/s during a move; loop p99 period error with and without.

    The move without load is the loaded move's baseline (their p99 ratio is printed).
    ``quick``: 5 s moves instead of 15 s.
    """
    move_s = 5.0 if quick else MOVE_S
    from api.app import create_app
    from api.auth import ApiToken
    from api.server import ServerThread
    from cell.config import parse_config
    from cell.runtime.loopstats import LoopStats

    token = secrets.token_urlsafe(24)
    with tempfile.TemporaryDirectory(prefix="cell-bench-api-") as tmp:
        from tools.bench.runtime import stereo_cameras

        base = {
            "store": {"path": str(Path(tmp) / "cell.db")},
            "api": {"token_file": str(Path(tmp) / "api-token")},
            # 320×240: on a 2-core machine two 640×480 render workers at 30 Hz saturate the
            # CPU and the cameras fall behind (see `cell bench runtime`).
            "cameras": stereo_cameras(320, 240),
        }
        # Calibrate on virtual time (quick, deterministic); the store keeps the Jacobian.
        t = time.perf_counter()
        app = create_app(parse_config(base), token=ApiToken(token, "generated"))
        with (
            ServerThread(app) as srv,
            httpx.Client(
                base_url=srv.url, headers={"Authorization": f"Bearer {token}"}, timeout=60
            ) as c,
        ):
            resp = c.post("/calibrate")
            resp.raise_for_status()
            cal = _wait(c, resp.json()["href"], 300)
            if cal["state"] != "succeeded":
                raise RuntimeError(f"calibration {cal['state']}: {cal['error']}")
        print(f"calibrated on virtual time in {time.perf_counter() - t:.1f} s")
        config = parse_config(
            {
                **base,
                "robot": {"time": "wall"},
                "control": {"rate_hz": CONTROL_HZ, "realtime_priority": True},
            }
        )
        app = create_app(config, token=ApiToken(token, "generated"))
        with (
            ServerThread(app) as srv,
            httpx.Client(
                base_url=srv.url, headers={"Authorization": f"Bearer {token}"}, timeout=60
            ) as c,
        ):
            runtime = app.state.runtime
            # Render workers take a few seconds to start: wait for fresh frames (bounded).
            limit = time.monotonic() + 30.0
            while time.monotonic() < limit:
                cams = c.get("/status").json()["cameras"]
                if all(v["marker_visible"] and (v["age_ms"] or 1e9) < 100 for v in cams.values()):
                    break
                time.sleep(0.1)
            # Two reachable targets (an equal image shift in both cameras is, in general,
            # not a rigid motion): home, and a pose a few degrees away.
            c.post("/teach", json={"name": "bench-home"}).raise_for_status()
            c.post("/jog", json={"delta_deg": OFFSET_DEG}).raise_for_status()
            c.post("/teach", json={"name": "bench-away"}).raise_for_status()

            def move(target: str, load: bool) -> tuple[dict[str, Any], dict[str, Any] | None]:
                if c.get("/status").json()["state"] != "idle":
                    c.post("/reset").raise_for_status()  # a failed move left a fault
                runtime.stats = LoopStats(1.0 / CONTROL_HZ)  # one move's ticks only
                proc = None
                try:
                    if load:
                        proc = subprocess.Popen(
                            [sys.executable, "-m", "tools.bench.api", srv.url, str(RATE_HZ), "120"],
                            stdout=subprocess.PIPE,
                            text=True,
                            env={**os.environ, "CELL_BENCH_TOKEN": token},
                        )
                        assert proc.stdout is not None
                        if proc.stdout.readline().strip() != "ready":
                            raise RuntimeError("the load generator did not start")
                    body = {"target": target, "duration_s": move_s}
                    r = c.post("/move", json=body)
                    r.raise_for_status()
                    job = _wait(c, r.json()["href"], 120)
                    stats: dict[str, Any] = runtime.stats.report()
                    loaded = None
                    if proc is not None:
                        proc.send_signal(signal.SIGTERM)
                        out, _ = proc.communicate(timeout=30)
                        loaded = json.loads(out.strip().splitlines()[-1])
                finally:
                    if proc is not None and proc.poll() is None:
                        proc.kill()
                        proc.wait(10)
                err = job.get("error") or {}
                cams = c.get("/status").json()["cameras"]
                frames = ", ".join(
                    f"{n} {v['frames']} frames/{v['dropped_frames']} dropped"
                    for n, v in cams.items()
                )
                print(
                    f"move to {target} ({'with' if load else 'without'} load): {job['state']}"
                    + (f" ({err.get('code')}: {err.get('message')})" if err else "")
                    + f"; cameras so far: {frames}"
                )
                return stats, loaded

            quiet, _ = move("bench-home", load=False)
            busy, loaded = move("bench-away", load=True)
    assert loaded is not None
    lat = np.asarray(loaded["latency_ms"])
    figures = {
        "status_p50_ms": float(np.percentile(lat, 50)),
        "status_p99_ms": float(np.percentile(lat, 99)),
        "status_max_ms": float(lat.max()),
        "status_requests": int(lat.size),
        "status_errors": int(loaded["errors"]),
        "load_rate_hz": float(loaded["rate_hz"]),
        "loop_p99_period_error_ms_quiet": float(quiet.get("period_error_p99_ms", math.nan)),
        "loop_p99_period_error_ms_loaded": float(busy.get("period_error_p99_ms", math.nan)),
        "loop_ticks_quiet": int(quiet["ticks"]),
        "loop_ticks_loaded": int(busy["ticks"]),
        "loop_overruns_quiet": int(quiet["overruns"]),
        "loop_overruns_loaded": int(busy["overruns"]),
    }
    worse = figures["loop_p99_period_error_ms_loaded"] - figures["loop_p99_period_error_ms_quiet"]
    figures["loop_p99_worsening_ms"] = worse
    print(
        f"GET /status under {figures['load_rate_hz']:.0f} req/s during a move: "
        f"p50 {figures['status_p50_ms']:.2f} ms, p99 {figures['status_p99_ms']:.2f} ms, "
        f"max {figures['status_max_ms']:.1f} ms ({figures['status_requests']} requests, "
        f"{figures['status_errors']} errors)   (target p99 < 20 ms)"
    )
    print(
        f"control loop at {CONTROL_HZ:g} Hz, p99 period error: "
        f"{figures['loop_p99_period_error_ms_quiet']:.3f} ms without load "
        f"({figures['loop_ticks_quiet']} ticks, {figures['loop_overruns_quiet']} overruns), "
        f"{figures['loop_p99_period_error_ms_loaded']:.3f} ms with it "
        f"({figures['loop_ticks_loaded']} ticks, {figures['loop_overruns_loaded']} overruns)"
    )
    print(f"loop p99 worsening under load: {worse:+.3f} ms   (target < 0.5 ms)")
    quiet_p99 = figures["loop_p99_period_error_ms_quiet"]
    if quiet_p99 > 0.0:
        figures["loop_p99_ratio_loaded_to_quiet"] = (
            figures["loop_p99_period_error_ms_loaded"] / quiet_p99
        )
        print(
            f"  baseline: the move without load; p99 with load "
            f"{figures['loop_p99_ratio_loaded_to_quiet']:.2f}× it"
        )
    return figures


def _main(argv: list[str]) -> int:
    """The load generator's process: ``python -m tools.bench.api URL RATE_HZ LIMIT_S``."""
    url, rate, seconds = argv[0], float(argv[1]), float(argv[2])
    print(json.dumps(_load(url, os.environ["CELL_BENCH_TOKEN"], rate, seconds)))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
