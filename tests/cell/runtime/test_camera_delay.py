"""A camera's delivery delay: the simulated camera's ``delay_ms`` on virtual time, the
real-time delivery line, and the virtual clock's one-shot delivery."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.config import parse_config
from cell.core.errors import ConfigError
from cell.core.types import Frame
from cell.runtime.clock import VirtualClock
from cell.runtime.coordinator import CellRuntime
from drivers.sim.config import load_scene
from drivers.sim.delivery import DeliveryLine


def _cameras(delays_ms: dict[str, float]) -> list[dict[str, Any]]:
    out = []
    for cam in load_scene(None).cameras:
        raw = cam.model_dump(exclude_none=True)
        raw.update(resolution=[320, 240], delay_ms=delays_ms[cam.name])
        out.append(raw)
    return out


def test_delay_ms_delays_delivery_on_virtual_time(tmp_path: Path) -> None:
    names = [c.name for c in load_scene(None).cameras]
    delays = {names[0]: 100.0, names[1]: 0.0}
    cfg = parse_config({"store": {"path": str(tmp_path / "c.db")}, "cameras": _cameras(delays)})

    async def main() -> dict[str, Any]:
        rt = CellRuntime.from_config(cfg)
        await rt.start()
        try:
            assert isinstance(rt.clock, VirtualClock)
            await rt.clock.sleep_until(0.6)
            now = rt.clock.now()
            return {
                n: (rt.measurements.since(n, -1), rt.measurements.last_seen(n), now) for n in names
            }
        finally:
            await rt.close()

    seen = asyncio.run(main())
    for name, delay in delays.items():
        history, last, now = seen[name]
        # Exposed at 30 Hz from t = 0, each frame reaches the host delay_ms later.
        lag = np.array([m.t_received - m.t_capture for m in history])
        assert np.allclose(lag, delay / 1e3, atol=1e-9)
        assert all(m.t_done == pytest.approx(m.t_received) for m in history)
        assert last is not None and last.points is not None
        assert now - delay / 1e3 - 1 / 30 - 1e-9 <= last.t_capture <= now - delay / 1e3 + 1e-9
        # frames keep the camera's rate: none lost in flight
        delivered = [m.seq for m in history]
        assert delivered == list(range(len(delivered)))
        assert len(delivered) == int((0.6 - delay / 1e3) * 30) + 1


def test_a_frame_due_later_is_delivered_once_at_its_time() -> None:
    class World:
        time = 0.0

        def advance_to(self, t: float) -> None:
            self.time = t

    world = World()
    clock = VirtualClock(world)
    got: list[tuple[float, float]] = []
    clock.call_at(0.25, lambda t: got.append((t, world.time)))

    async def main() -> None:
        await clock.sleep_until(0.2)
        assert got == []
        await clock.sleep_until(1.0)
        await clock.sleep_until(2.0)

    asyncio.run(main())
    assert got == [(0.25, 0.25)]


def test_the_delivery_line_keeps_exposing_while_frames_are_in_flight() -> None:
    """Real-time pacing: 100 Hz exposures, 35 ms delivery, so 3 to 4 frames in flight."""
    t0 = time.monotonic()

    def now() -> float:
        return time.monotonic() - t0

    line = DeliveryLine(0.035, now)
    n = [0]
    due = [0.0]

    def expose() -> Frame:
        wait = due[0] - now()
        if wait > 0:
            time.sleep(wait)
        frame = Frame("cam", n[0], now(), np.zeros((2, 2, 3), np.uint8))
        n[0] += 1
        due[0] += 0.01
        return frame

    frames = []
    for _ in range(6):
        f = line.pull(expose, lambda: due[0])
        frames.append((f, now()))
    for f, handed in frames:
        assert f.t_arrival == pytest.approx(f.t_capture + 0.035)
        assert handed >= f.t_arrival - 1e-6
    assert [f.seq for f, _ in frames] == list(range(6))
    # exposures kept their 10 ms spacing (a line that waited out each delay would space
    # them 35 ms apart); 50 % slack for a busy machine
    spacing = np.diff([f.t_capture for f, _ in frames])
    assert float(np.median(spacing)) < 0.02


def test_a_delay_that_makes_every_frame_stale_is_refused_naming_the_keys() -> None:
    cams = _cameras({c.name: 0.0 for c in load_scene(None).cameras})
    cams[1]["delay_ms"] = 120.0
    with pytest.raises(ConfigError, match=r"cameras\[1\]\.delay_ms.*control\.stale_ms"):
        parse_config({"cameras": cams})
    assert parse_config({"cameras": cams, "control": {"stale_ms": 200}}).cameras[1].delay_ms == 120
