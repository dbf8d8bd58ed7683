"""``cell bench telemetry``: what live telemetry costs the control tick, on wall time.

The same slow servo runs at 100 Hz with two 30 Hz cameras, alternately with telemetry off
and with everything on: an .rrd file (rotating), a gRPC server on loopback, images at
10 Hz (every 3rd frame) JPEG-compressed with their overlays and the dice found, the robot
from its URDF, the frusta and dice from the simulator. Figures are printed, never
asserted. ``CELL_BENCH_SECONDS`` (default 10) sets the length of each run.

The cameras render at 320×240 and a measurement may be 1 s old before the move holds:
on a loaded machine the simulator's renders come late, and neither changes what telemetry
costs the tick. The overhead is the tick's added work (the stages measure, control,
command and report, which holds the telemetry call; wall ms, mean and p99) as a share of
the 10 ms period, beside the period error of both runs.
"""

from __future__ import annotations

import asyncio
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cell.config import parse_config
from cell.core.errors import CellError
from cell.runtime.coordinator import build_runtime
from tools.bench import time_calls
from tools.bench.runtime import REALTIME_DELTA_DEG, stereo_cameras

RATE_HZ = 100.0
IMAGE_EVERY = 3  # of 30 Hz cameras: images at 10 Hz
_STAGES = ("measure", "control", "command", "report")
STALE_MS = 1000.0
# The default cameras at 320×240: rendering is the simulator's cost, not the cell's.
CAMERAS = stereo_cameras(320, 240)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def telemetry_on(tmp: Path) -> dict[str, Any]:
    """``telemetry.rerun`` with every sink that runs headless, images at 10 Hz."""
    return {
        "save": str(tmp / "bench.rrd"),
        "rotate_mb": 500,
        "serve": {"port": _free_port()},
        "image_every": IMAGE_EVERY,
        "dice": True,
    }


async def servo_run(db: Path, seconds: float, rerun: Any) -> dict[str, Any]:
    """Servo on wall time at 100 Hz for ``seconds`` with ``telemetry.rerun`` = ``rerun``."""
    raw: dict[str, Any] = {
        "store": {"path": str(db)},
        "cameras": CAMERAS,
        "robot": {"time": "wall"},
        # a loaded machine renders late: a generous staleness keeps the move going
        "control": {
            "rate_hz": RATE_HZ,
            "timeout_s": 10.0,
            "realtime_priority": True,
            "stale_ms": STALE_MS,
        },
        "telemetry": {"rerun": rerun},
    }
    rt = build_runtime(parse_config(raw)).runtime
    await rt.start()
    try:
        limit = time.monotonic() + 30.0  # render workers take a few seconds to start
        while time.monotonic() < limit:
            seen = [rt.measurements.last_seen(c) for c in rt.cameras]
            now = rt.clock.now()
            if all(m is not None and now - m.t_capture < 0.1 for m in seen):
                break
            await asyncio.sleep(0.05)
        rec = await rt.wait_job(rt.start_move(target="bench-telemetry", duration_s=seconds).id)
        st = await rt.status()
        parts = [rt.stats.samples(s) for s in _STAGES]
        n = min(len(p) for p in parts)
        work = np.sum([p[-n:] for p in parts], axis=0) * 1e3 if n else np.zeros(0)
        tel = rt.telemetry
        return {
            "state": rec.state,
            "error": rec.error,
            "ticks": st.loop["ticks"],
            "work_mean_ms": float(work.mean()) if n else None,
            "work_p99_ms": float(np.percentile(work, 99)) if n else None,
            "period_error_p99_ms": st.loop.get("period_error_p99_ms"),
            "overruns": st.loop["overruns"],
            "logged": tel.logged,
            "dropped": tel.dropped,
            "problems": list(tel.problems),
        }
    finally:
        await rt.close()


async def prepare(db: Path) -> dict[str, Any]:
    """On virtual time: calibrate at home, teach a pose nearby, go home (the job's error)."""
    rt = build_runtime(parse_config({"store": {"path": str(db)}, "cameras": CAMERAS})).runtime
    await rt.start()
    try:
        rec = await rt.wait_job(rt.start_calibration().id)
        if rec.state != "succeeded":
            return {"error": rec.error}
        # a slow move to a pose taught nearby keeps the loop servoing for the whole run
        await rt.jog(delta_deg=list(REALTIME_DELTA_DEG))
        await rt.teach("bench-telemetry")
        await rt.jog(delta_deg=[-x for x in REALTIME_DELTA_DEG])
        return {}
    finally:
        await rt.close()


def _producer_us() -> float:
    """µs per ``Telemetry.tick`` call (the control thread's whole share), k = 2."""
    from cell.runtime.telemetry import Telemetry, TelemetrySettings

    tel = Telemetry(TelemetrySettings(sinks=("save",), save="unused.rrd", queue_size=10**7))
    a, q = np.zeros(12), np.zeros(6)
    return time_calls(lambda: tel.tick(1, 0.0, ["left", "right"], a, a, q, 0.1, 10.0, 0.1)) * 1e6


def _mean(runs: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in runs if r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def bench_telemetry(quick: bool = False) -> dict[str, Any]:
    """Print the tick's overhead with telemetry on against off (target ≤ 5 % at 100 Hz).

    The runs with telemetry off are the baseline. ``quick``: 3 s runs (unless
    ``CELL_BENCH_SECONDS`` says otherwise).
    """
    seconds = float(os.environ.get("CELL_BENCH_SECONDS", "3" if quick else "10"))
    figures: dict[str, Any] = {"producer_us": _producer_us()}
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "cell.db"
        cal = asyncio.run(prepare(db))
        if "error" in cal:
            print(f"calibration failed: {cal['error']}")
            return figures
        runs: dict[str, list[dict[str, Any]]] = {"off": [], "on": []}
        for i in range(4):  # interleaved, so drift in the machine's load hits both alike
            which = "off" if i % 2 == 0 else "on"
            rerun = "off" if which == "off" else telemetry_on(Path(tmp))
            try:
                runs[which].append(asyncio.run(servo_run(db, seconds, rerun)))
            except CellError as exc:  # a starved machine: say so, and go on
                print(f"  run {i + 1} (telemetry {which}) stopped: {exc.code}: {exc.message}")
        rrds = sorted(Path(tmp).glob("bench*.rrd"))
        figures["rrd_mb"] = sum(f.stat().st_size for f in rrds) / 1e6
    figures["runs"] = runs
    period_ms = 1e3 / RATE_HZ
    off, on = _mean(runs["off"], "work_mean_ms"), _mean(runs["on"], "work_mean_ms")
    off99, on99 = _mean(runs["off"], "work_p99_ms"), _mean(runs["on"], "work_p99_ms")
    if off is not None and on is not None:
        figures["overhead_pct"] = 100.0 * (on - off) / period_ms
    if off99 is not None and on99 is not None:
        figures["overhead_p99_pct"] = 100.0 * (on99 - off99) / period_ms
    print(
        f"control tick at {RATE_HZ:g} Hz, 2 cameras at 30 Hz, images logged at 10 Hz, "
        f"{seconds:g} s per run, 2 runs each, interleaved"
    )
    for which in ("off", "on"):
        r = runs[which]
        print(
            f"  telemetry {which:3s}: tick work mean {_fmt(_mean(r, 'work_mean_ms'))} ms, "
            f"p99 {_fmt(_mean(r, 'work_p99_ms'))} ms; period error p99 "
            f"{_fmt(_mean(r, 'period_error_p99_ms'))} ms; overruns "
            f"{sum(x['overruns'] for x in r)}; jobs {[x['state'] for x in r]}; records "
            f"logged {sum(x['logged'] for x in r)}, dropped {sum(x['dropped'] for x in r)}"
        )
    print(
        f"  overhead on the tick: mean {_fmt(figures.get('overhead_pct'))} % of the period "
        f"(target ≤ 5 %), p99 {_fmt(figures.get('overhead_p99_pct'))} %; producer calls "
        f"{figures['producer_us']:.1f} µs a tick; .rrd {figures.get('rrd_mb', 0):.1f} MB"
    )
    for which in ("off", "on"):
        for x in runs[which]:
            if x.get("error"):
                err = x["error"]
                print(f"  a telemetry-{which} job stopped: {err.get('code')}: {err.get('message')}")
    problems = {p for x in runs["on"] for p in x["problems"]}
    if problems:
        print(f"  sinks not opened: {sorted(problems)}")
    return figures


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3g}"
