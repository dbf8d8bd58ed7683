"""``cell bench runtime``: real-time pacing on wall time, and servo precision on virtual time.

Figures are printed, never asserted. Environment knobs:
``CELL_BENCH_SECONDS`` (default 60) sets the length of each real-time run;
``CELL_BENCH_RESOLUTIONS`` (default ``640x480,320x240``) the camera
resolutions of the real-time runs (each other than the default's is calibrated first);
``CELL_BENCH_DELAY_MS`` (default 0) gives the real-time runs' simulated cameras a
delivery delay (``delay_ms``): a frame arrives at exposure + that delay at the soonest;
``CELL_BENCH_DELIVERY`` (``steady``, the scene's default, or ``rendered``) their
``delivery``: with ``steady`` a frame drawn in time arrives at a constant latency, as a
triggered GigE camera's does (at least ``delay_ms``, and long enough for 98 % of the
renders), with ``rendered`` as soon as it is drawn, so its arrival varies with the render.
"""

from __future__ import annotations

import asyncio
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cell.config import parse_config
from cell.core.errors import CellError
from cell.runtime.clock import WallClock
from cell.runtime.coordinator import CellRuntime, build_runtime
from drivers.sim.config import load_scene
from tools.bench import BenchSettingError, env_number

# Joint offsets (deg) from home that move the tool 150 mm and 15.1°.
TEACH_DELTA_DEG = (5.0, -3.0, 4.0, 10.0, 8.0, 8.0)
# The real-time runs' slow move: a small offset, so the servo runs for the whole run.
REALTIME_DELTA_DEG = (1.0, -0.5, 0.5, 1.0, 1.0, 1.0)
# Where exposure-to-command latency goes: camera (exposure to host), tracker, loop.
_LATENCY_PARTS = ("frame_delivery", "tracking", "measurement_wait", "arrival_to_command")
# The tick's own work, as the loop times it: reading the cameras (and the joints, for the
# delay compensation), the control law, sending the command.
_TICK_STAGES = ("measure", "control", "command")
# The latency targets (issue #16) apply to frame arrival at the host -> command.
LATENCY_TARGET_P50_MS = 5.0
LATENCY_TARGET_P99_MS = 15.0


def tool_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Position (mm) and orientation (deg) difference of two 4×4 tool poses."""
    dp = 1000.0 * float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    r = a[:3, :3].T @ b[:3, :3]
    return dp, math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0))))


def _single_camera(angle_deg: float) -> list[dict[str, Any]]:
    """One camera ``angle_deg`` off the marker's normal at home (thesis §4.2.2), 2.54 m away.

    At home the marker faces +x from (0.9, 0, 0.79); the camera sits level with it, turned
    about the vertical by the angle, and looks at its centre.
    """
    return [
        {
            "name": "cam",
            "distance": 2.54,
            "azimuth": angle_deg,
            "elevation": 0.0,
            "look_at": [0.9, 0.0, 0.79],
            "fov_deg": 30,
            "noise_px": 0.1,
        }
    ]


async def precision_run(db: Path, cameras: list[dict[str, Any]] | None) -> dict[str, Any]:
    """Calibrate at home, teach a pose 150 mm / 15° away, go home, servo back.

    Returns the condition number, the final marker residual (px), the tool error against
    the taught pose from the simulator's truth (mm, deg), or the error that stopped it.
    """
    raw: dict[str, Any] = {"store": {"path": str(db)}}
    if cameras is not None:
        raw["cameras"] = cameras
    cell = build_runtime(parse_config(raw))
    rt, truth = cell.runtime, cell.truth
    assert truth is not None  # the simulated cell
    await rt.start()
    out: dict[str, Any] = {}
    try:
        cal = await rt.wait_job(rt.start_calibration().id)
        if cal.state != "succeeded":
            out["error"] = cal.error
            return out
        out["condition_number"] = (cal.result or {}).get("condition_number")
        out["warnings"] = [w["code"] for w in (cal.result or {}).get("warnings", [])]
        await rt.jog(delta_deg=list(TEACH_DELTA_DEG))
        taught = truth()["tool_pose"]
        await rt.teach("bench")
        await rt.jog(delta_deg=[-x for x in TEACH_DELTA_DEG])
        job = await rt.wait_job(rt.start_move(target="bench", duration_s=3.0).id)
        if job.state != "succeeded":
            out["error"] = job.error
            return out
        dp, da = tool_error(truth()["tool_pose"], taught)
        out.update(residual_px=(job.result or {})["residual_px"], tool_mm=dp, tool_deg=da)
        return out
    finally:
        await rt.close()


def stereo_cameras(width: int, height: int) -> list[dict[str, Any]]:
    """The default scene's two cameras, at another resolution (same field of view)."""
    out = []
    for cam in load_scene(None).cameras:
        raw = cam.model_dump(exclude_none=True)
        raw["resolution"] = [width, height]
        out.append(raw)
    return out


async def calibrate_run(db: Path, cameras: list[dict[str, Any]] | None) -> dict[str, Any]:
    """Calibrate at home on virtual time into ``db``; the job's error, if any."""
    raw: dict[str, Any] = {"store": {"path": str(db)}}
    if cameras is not None:
        raw["cameras"] = cameras
    rt = CellRuntime.from_config(parse_config(raw))
    await rt.start()
    try:
        rec = await rt.wait_job(rt.start_calibration().id)
        return {} if rec.state == "succeeded" else {"error": rec.error}
    finally:
        await rt.close()


async def realtime_run(
    db: Path, rate_hz: float, seconds: float, cameras: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """Servo on wall time for ``seconds`` at ``rate_hz`` with two cameras at 30 Hz.

    The loop runs in its SCHED_FIFO thread where the OS allows it (``loop_thread`` says
    what it got), and the cameras are triggered to the ticks. ``cameras`` replaces the
    default scene's cameras (it must match the calibration in ``db``).
    """
    raw: dict[str, Any] = {
        "store": {"path": str(db)},
        "robot": {"time": "wall"},
        "control": {"rate_hz": rate_hz, "timeout_s": 10.0, "realtime_priority": True},
    }
    if cameras is not None:
        raw["cameras"] = cameras
    rt = CellRuntime.from_config(parse_config(raw))
    await rt.start()
    try:
        # Render workers take a few seconds to start: wait for a fresh detection from
        # every camera before the move (bounded).
        limit = time.monotonic() + 30.0
        while time.monotonic() < limit:
            seen = [rt.measurements.last_seen(c) for c in rt.cameras]
            now = rt.clock.now()
            if all(m is not None and now - m.t_capture < 0.1 for m in seen):
                break
            await asyncio.sleep(0.05)
        # A slow move to a pose taught nearby keeps the loop servoing for the whole run.
        # (A target must be one the marker can reach: the same image shift in both
        # cameras is not, in general, a rigid motion.)
        await rt.jog(delta_deg=list(REALTIME_DELTA_DEG))
        await rt.teach("bench-realtime")
        await rt.jog(delta_deg=[-x for x in REALTIME_DELTA_DEG])
        job = rt.start_move(target="bench-realtime", duration_s=seconds)
        rec = await rt.wait_job(job.id)
        st = await rt.status()
        loop = st.loop
        dropped = sum(c.dropped_frames for c in st.cameras.values())
        frames = sum(c.frames for c in st.cameras.values())
        leads = rt.capture_leads()  # the tick-aligned exposures' leads, as they ended
        lat = rt.stats.samples("arrival_to_command")  # the latency that counts
        exp = rt.stats.samples("exposure_to_command")  # reported beside it

        def ms(stage: str, q: float) -> float | None:
            x = rt.stats.samples(stage)
            return float(np.percentile(x, q)) * 1e3 if x.size else None

        return {
            "loop_thread": st.loop["thread"],
            "camera_threads": st.loop.get("camera_threads"),
            "residual_px": (rec.result or {}).get("residual_px"),
            **{f"{k}_p{q}_ms": ms(k, q) for k in _LATENCY_PARTS + _TICK_STAGES for q in (50, 99)},
            "state": rec.state,
            "error": rec.error,
            "ticks": loop["ticks"],
            "period_error_p99_ms": loop.get("period_error_p99_ms"),
            "period_p50_ms": loop.get("period_p50_ms"),
            "period_max_ms": loop.get("period_max_ms"),
            "overruns": loop["overruns"],
            "latency_p50_ms": float(np.percentile(lat, 50)) * 1e3 if lat.size else None,
            "latency_p99_ms": float(np.percentile(lat, 99)) * 1e3 if lat.size else None,
            "exposure_to_command_p50_ms": float(np.percentile(exp, 50)) * 1e3 if exp.size else None,
            "exposure_to_command_p99_ms": float(np.percentile(exp, 99)) * 1e3 if exp.size else None,
            "frames": frames,
            "dropped_frames": dropped,
            "capture_lead_ms": {k: v * 1e3 for k, v in leads.items()},
        }
    finally:
        await rt.close()


def _resolutions(raw: str) -> list[tuple[int, int]]:
    """``CELL_BENCH_RESOLUTIONS``' comma-separated WxH sizes; raises ``BenchSettingError``
    naming the knob for anything else."""
    out = []
    for part in (p.strip().lower() for p in raw.split(",") if p.strip()):
        w, _, h = part.partition("x")
        if not (w.isdigit() and h.isdigit() and 16 <= int(w) <= 4096 and 16 <= int(h) <= 4096):
            raise BenchSettingError(
                f"CELL_BENCH_RESOLUTIONS={raw!r}: {part!r} is not a size such as 640x480"
            )
        out.append((int(w), int(h)))
    return out


def _fmt(x: Any, unit: str = "", digits: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{digits}g}{unit}"


def bare_sleep_loop(rate_hz: float, seconds: float) -> dict[str, float]:
    """The baseline of the real-time runs: a bare ``time.sleep`` loop on absolute deadlines
    of the cell's wall clock, at ``rate_hz`` for ``seconds``, doing nothing else.

    Returns its period p50/p99/max and period error p99 (ms), as the loop statistics
    report them for the servo loop.
    """
    clock = WallClock()
    h = 1.0 / rate_hz
    n = max(2, int(seconds * rate_hz))
    starts = np.empty(n)
    deadline = clock.now()
    for i in range(n):
        deadline += h
        delay = deadline - clock.now()
        if delay > 0.0:
            time.sleep(delay)
        starts[i] = clock.now()
    p = np.diff(starts) * 1e3
    err = np.abs(p - h * 1e3)
    return {
        "period_p50_ms": float(np.percentile(p, 50)),
        "period_p99_ms": float(np.percentile(p, 99)),
        "period_max_ms": float(p.max()),
        "period_error_p99_ms": float(np.percentile(err, 99)),
    }


def bench_runtime(quick: bool = False) -> dict[str, Any]:
    """Print the issue #6 figures: real-time pacing at 100 and 250 Hz, servo precision.

    Each real-time run is printed beside a bare ``time.sleep`` loop at its rate on the same
    clock (:func:`bare_sleep_loop`). ``quick``: 5 s runs (unless ``CELL_BENCH_SECONDS``
    says otherwise), 640×480 only, no single-camera precision runs.
    """
    # every knob read before the first run, so that a typo stops the bench at once
    seconds = env_number("CELL_BENCH_SECONDS", 5.0 if quick else 60.0)
    delay_ms = env_number("CELL_BENCH_DELAY_MS", 0.0)
    delivery = os.environ.get("CELL_BENCH_DELIVERY", "").strip()
    if delivery not in ("", "steady", "rendered"):
        raise BenchSettingError(f"CELL_BENCH_DELIVERY={delivery!r}: give steady or rendered")
    default_res = "640x480" if quick else "640x480,320x240"
    sizes = _resolutions(os.environ.get("CELL_BENCH_RESOLUTIONS", default_res))
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        stereo_db = Path(tmp) / "stereo.db"
        t0 = time.perf_counter()
        stereo = asyncio.run(precision_run(stereo_db, None))
        figures["stereo"] = stereo
        print("servo precision, virtual time, stereo 45° apart at ~2.5 m, target 150 mm / 15°")
        print(
            f"  condition number {_fmt(stereo.get('condition_number'))}, residual "
            f"{_fmt(stereo.get('residual_px'), ' px')} (target < 0.2), tool error "
            f"{_fmt(stereo.get('tool_mm'), ' mm')} (< 1), "
            f"{_fmt(stereo.get('tool_deg'), '°')} (< 0.2); "
            f"{time.perf_counter() - t0:.1f} s wall"
        )
        if "error" in stereo:
            print(f"  stopped: {stereo['error']}")
        for az in () if quick else (22.5, 11.0):
            res = asyncio.run(precision_run(Path(tmp) / f"mono{az}.db", _single_camera(az)))
            figures[f"mono_{az}"] = res
            line = (
                f"  single camera {az}° off the marker normal: condition "
                f"{_fmt(res.get('condition_number'))}"
            )
            if "error" in res:
                err = res["error"] or {}
                line += f", refused/aborted: {err.get('code')}: {err.get('message')}"
            else:
                line += (
                    f", residual {_fmt(res['residual_px'], ' px')}, tool "
                    f"{_fmt(res['tool_mm'], ' mm')}, {_fmt(res['tool_deg'], '°')}"
                )
            if res.get("warnings"):
                line += f", warnings {res['warnings']}"
            print(line)
        if "error" in stereo:
            return figures
        for rate in (100.0, 250.0):
            bare = bare_sleep_loop(rate, min(seconds, 10.0))
            figures[f"baseline_sleep_loop_{int(rate)}"] = bare
            print(
                f"baseline: bare time.sleep loop, {rate:g} Hz, wall clock, "
                f"{min(seconds, 10.0):g} s: period error p99 "
                f"{bare['period_error_p99_ms']:.3f} ms, period p50 {bare['period_p50_ms']:.3f} ms, "
                f"max {bare['period_max_ms']:.3f} ms"
            )
        print(f"simulated cameras' delivery: {delivery or 'steady'} (CELL_BENCH_DELIVERY)")
        for w, h in sizes:
            db, cams = stereo_db, None
            if (w, h) != (640, 480):
                db, cams = Path(tmp) / f"stereo{w}x{h}.db", stereo_cameras(w, h)
                cal = asyncio.run(calibrate_run(db, cams))
                if "error" in cal:
                    print(f"  {w}×{h}: calibration failed: {cal['error']}")
                    continue
            # the same cameras, calibrated without these: delivery is not geometry
            if delay_ms > 0:
                cams = [{**c, "delay_ms": delay_ms} for c in (cams or stereo_cameras(w, h))]
                print(f"  {w}×{h}: the cameras deliver each frame {delay_ms:g} ms after exposure")
            if delivery:
                cams = [{**c, "delivery": delivery} for c in (cams or stereo_cameras(w, h))]
            for rate in (100.0, 250.0):
                key = f"realtime_{int(rate)}" + ("" if cams is None else f"_{w}x{h}")
                try:
                    res = asyncio.run(realtime_run(db, rate, seconds, cams))
                except CellError as exc:  # a starved machine: record it, keep the rest
                    figures[key] = {"error": {"code": exc.code, "message": exc.message}}
                    print(f"real-time pacing, {rate:g} Hz, {w}×{h}: {exc.code}: {exc.message}")
                    continue
                figures[key] = res
                _print_realtime(rate, w, h, seconds, res)
                base = figures[f"baseline_sleep_loop_{int(rate)}"]["period_error_p99_ms"]
                if res.get("period_error_p99_ms") is not None and base > 0.0:
                    res["period_error_p99_ratio_to_sleep_loop"] = res["period_error_p99_ms"] / base
                    print(
                        f"  period error p99 {res['period_error_p99_ratio_to_sleep_loop']:.2f}× "
                        f"the bare sleep loop's ({base:.3f} ms)"
                    )
    return figures


def _print_realtime(rate: float, w: int, h: int, seconds: float, res: dict[str, Any]) -> None:
    print(
        f"real-time pacing, wall time, {rate:g} Hz control, 2 cameras {w}×{h} at 30 Hz, "
        f"{seconds:g} s: period error p99 {_fmt(res['period_error_p99_ms'], ' ms')} "
        f"(target ≤ 1), period p50 {_fmt(res['period_p50_ms'], ' ms')}, max "
        f"{_fmt(res['period_max_ms'], ' ms')}, overruns {res['overruns']}, "
        f"arrival-to-command p50 {_fmt(res['latency_p50_ms'], ' ms')} "
        f"(≤ {LATENCY_TARGET_P50_MS:g}), p99 {_fmt(res['latency_p99_ms'], ' ms')} "
        f"(≤ {LATENCY_TARGET_P99_MS:g}); exposure-to-command p50/p99 "
        f"{_fmt(res['exposure_to_command_p50_ms'])}/"
        f"{_fmt(res['exposure_to_command_p99_ms'], ' ms')}; frames {res['frames']}, "
        f"dropped {res['dropped_frames']}, job {res['state']}"
        + (f" ({res['error']['code']}: {res['error']['message']})" if res.get("error") else "")
    )
    parts = ", ".join(
        f"{k.replace('_', ' ')} {_fmt(res[f'{k}_p50_ms'])}/{_fmt(res[f'{k}_p99_ms'], ' ms')}"
        for k in _LATENCY_PARTS
    )
    leads = ", ".join(f"{k} {v:.2f} ms" for k, v in res.get("capture_lead_ms", {}).items())
    stages = ", ".join(
        f"{k} {_fmt(res.get(f'{k}_p50_ms'))}/{_fmt(res.get(f'{k}_p99_ms'), ' ms')}"
        for k in _TICK_STAGES
    )
    print(
        f"  latency p50/p99 by part: {parts}; loop thread: {res['loop_thread']}; "
        f"camera threads: {res.get('camera_threads')}; "
        f"exposure lead before a tick: {leads or 'none (cameras free-running)'}; "
        f"final residual {_fmt(res['residual_px'], ' px')}"
    )
    print(f"  the tick's work p50/p99: {stages}")
