"""``cell bench abb-sm``: what servoing over simple_message supports, against the emulator.

Over loopback TCP to :class:`drivers.abb.emulator.AbbControllerEmulator` (its own thread and
event loop, as a separate controller would be), through the real driver:

- a PING round trip (the request/reply cost of one message);
- one servo update as ``stream`` sends it: a two-point trajectory, each point a REQUEST
  answered before the next, so two round trips;
- the highest update rate that leaves the sender idle half the time;
- ``move_joints`` overhead: arrival is seen on the 10 Hz state stream, after the motion.

Loopback figures are a floor: a real IRC5 adds its network and the RAPID server's own
reading time (a few ms per message on the controllers we know of).
"""

from __future__ import annotations

import asyncio
import statistics
import threading
import time
from typing import Any

import numpy as np

from drivers.abb.config import AbbRobotConfig
from drivers.abb.driver import AbbRobot
from drivers.abb.emulator import AbbControllerEmulator


def _pct(xs: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(xs), p))


async def _measure(emu: AbbControllerEmulator) -> dict[str, Any]:
    cfg = AbbRobotConfig(motion_port=emu.motion_port, state_port=emu.state_port)
    robot = AbbRobot(cfg, time_origin=time.monotonic())
    await robot.connect()
    try:
        io, client = robot._io, robot._client  # the benchmark times the client's own calls
        assert io is not None and client is not None
        q0 = (await robot.state()).q
        pings = [await io.run(client.ping()) for _ in range(300)]

        async def update(k: int) -> float:
            target = q0 + np.radians([0.01 * (k % 10), 0, 0, 0, 0, 0])
            t0 = time.perf_counter()
            await client.send_trajectory([(q0, 0.0), (target, 0.05)])
            return time.perf_counter() - t0

        updates = [await io.run(update(k)) for k in range(200)]
        await robot.stop()
        overhead = []
        for k in range(5):
            goal = q0 + np.radians([1.0 if k % 2 == 0 else 0.0, 0, 0, 0, 0, 0])
            t0 = time.monotonic()
            await robot.move_joints(goal, 0.2)
            overhead.append(time.monotonic() - t0 - 0.2)
        return {
            "ping_p50_ms": _pct(pings, 50) * 1e3,
            "ping_p99_ms": _pct(pings, 99) * 1e3,
            "update_p50_ms": _pct(updates, 50) * 1e3,
            "update_p99_ms": _pct(updates, 99) * 1e3,
            "max_update_rate_hz": 0.5 / statistics.median(updates),
            "move_overhead_ms": statistics.median(overhead) * 1e3,
        }
    finally:
        await robot.close()


def bench_abb_sm() -> dict[str, Any]:
    """Run the measurements and print them."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=None)
    asyncio.run_coroutine_threadsafe(emu.start(), loop).result(10)
    try:
        out = asyncio.run(_measure(emu))
    finally:
        asyncio.run_coroutine_threadsafe(emu.close(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()
    o = out
    print(f"PING round trip          p50 {o['ping_p50_ms']:.3f} ms  p99 {o['ping_p99_ms']:.3f} ms")
    print(f"servo update, 2 points p50 {o['update_p50_ms']:.3f} ms p99 {o['update_p99_ms']:.3f} ms")
    print(f"update rate, sender half idle   {o['max_update_rate_hz']:.0f} Hz")
    print("state stream (joints read back) 10 Hz: the servo sees the arm up to 100 ms late")
    print(f"move_joints past its duration   {o['move_overhead_ms']:.0f} ms (state stream)")
    return out
