"""A camera's delivery delay: the simulated camera's ``delay_ms`` on virtual time, the
real-time delivery line, and the virtual clock's one-shot delivery."""

from __future__ import annotations

import asyncio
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
from drivers.sim.delivery import STEADY_QUANTILE, DeliveryLine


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


class _FakeTime:
    """A clock that moves only when slept on: the line's waits, exactly."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += max(0.0, s)


class _FakeSensor:
    """Exposures every ``period`` s, each drawn in ``render`` s by a worker of its own."""

    def __init__(self, clock: _FakeTime, period: float, render: float | list[float]) -> None:
        self.clock, self.period = clock, period
        self.renders = render if isinstance(render, list) else [render]
        self.due = 0.0
        self.n = 0
        self.drawn_at: float | None = None
        self.exposed: list[float] = []

    def begin(self) -> None:
        self.clock.sleep(self.due - self.clock.now())
        self.exposed.append(self.clock.now())
        self.drawn_at = self.clock.now() + self.renders[self.n % len(self.renders)]
        self.due += self.period

    def next_due(self) -> float:
        return self.due

    def ready(self, timeout: float) -> bool:
        assert self.drawn_at is not None
        if self.drawn_at <= self.clock.now() + timeout:
            self.clock.sleep(self.drawn_at - self.clock.now())
            return True
        self.clock.sleep(timeout)
        return False

    def end(self) -> Frame:
        assert self.drawn_at is not None
        self.clock.sleep(self.drawn_at - self.clock.now())
        self.drawn_at = None
        frame = Frame("cam", self.n, self.exposed[-1], np.zeros((2, 2, 3), np.uint8))
        self.n += 1
        return frame


@pytest.mark.parametrize(
    ("period", "render", "delay"),
    [(0.01, 0.004, 0.035), (1 / 30, 0.027, 0.045), (1 / 30, 0.02, 0.3), (0.05, 0.01, 0.0)],
)
def test_the_delivery_line_hands_each_frame_out_at_its_arrival_while_the_next_ones_render(
    period: float, render: float, delay: float
) -> None:
    """Real-time pacing with several frames in flight (the delay beyond the frame period)
    and a render of a good part of a period: each frame goes out exactly at exposure +
    delay, also while the next frame is being drawn (a line that finished each render
    before handing out the frame ahead made 640×480 frames with a 45 ms delay 12 ms
    late), and exposures keep their spacing (a line that waited out each delay would space
    them by the delay)."""
    clock = _FakeTime()
    line = DeliveryLine(delay, clock.now, clock.sleep)
    sensor = _FakeSensor(clock, period, render)
    frames = []
    for _ in range(12):
        f = line.pull(sensor, lambda: sensor.due)
        frames.append((f, clock.now()))
    for f, handed in frames:
        assert f.t_arrival == pytest.approx(f.t_capture + max(delay, render))
        assert handed == pytest.approx(f.t_arrival)
    assert [f.seq for f, _ in frames] == list(range(12))
    assert np.diff(sensor.exposed) == pytest.approx(np.full(len(sensor.exposed) - 1, period))


def _lags(renders: list[float], steady: bool, frames: int, window: int = 20) -> np.ndarray:
    """Exposure to arrival (s) of ``frames`` frames through a line at 30 Hz whose renders
    take ``renders`` in turn."""
    clock = _FakeTime()
    line = DeliveryLine(0.0, clock.now, clock.sleep, steady=steady, window=window)
    sensor = _FakeSensor(clock, 1 / 30, renders)
    out = []
    for _ in range(frames):
        f = line.pull(sensor, sensor.next_due)
        assert f.t_arrival is not None
        out.append(f.t_arrival - f.t_capture)
    return np.array(out)


def test_a_steady_line_delivers_at_a_constant_latency_and_a_late_render_when_drawn() -> None:
    """Renders of 18–24 ms and one of 40 ms in 20: once it has seen a window of them, a
    steady line hands every frame out at one latency, the 98th percentile of that window,
    and the slow one when it is drawn; a line without ``steady`` hands each out as drawn."""
    renders = [0.018, 0.020, 0.022, 0.024, 0.019, 0.021, 0.023, 0.018, 0.020, 0.022] * 2
    renders[13] = 0.040
    drawn = np.array(renders * 4)
    assert _lags(renders, False, 80) == pytest.approx(drawn)
    lag = _lags(renders, True, 80)[20:]
    latency = float(np.quantile(renders, STEADY_QUANTILE))
    slow = drawn[20:] > latency
    assert lag[~slow] == pytest.approx(np.full((~slow).sum(), latency))
    assert lag[slow] == pytest.approx(drawn[20:][slow])
    assert slow.sum() == 3


def test_a_steady_latency_rises_with_slower_renders_and_falls_only_after_ten_windows() -> None:
    """Renders that slow from 20 to 30 ms raise the latency within a window; renders that
    speed up again lower it only after ten windows drawn 3 ms sooner throughout."""
    fast, slow = [0.020, 0.021, 0.019, 0.020], [0.030, 0.031, 0.029, 0.030]
    lag = _lags(fast * 10 + slow * 10 + fast * 70, True, 360)
    assert lag[25:40] == pytest.approx(np.full(15, np.quantile(fast * 5, STEADY_QUANTILE)))
    assert lag[60:80] == pytest.approx(np.full(20, np.quantile(slow * 5, STEADY_QUANTILE)))
    assert lag[80:279] == pytest.approx(np.full(199, np.quantile(slow * 5, STEADY_QUANTILE)))
    assert lag[-40:] == pytest.approx(np.full(40, np.quantile(fast * 5, STEADY_QUANTILE)))


def test_a_steady_latency_learnt_on_slow_first_frames_holds_no_frame_beyond_twice_the_median() -> (
    None
):
    """A first window of 100 ms renders (a loaded machine at start), then 20 ms ones: once
    the recent renders' median is 20 ms no frame is held past 40 ms, and after ten quick
    windows the latency is theirs."""
    lag = _lags([0.100] * 20 + [0.020] * 240, True, 260)
    assert lag[20:30] == pytest.approx(np.full(10, 0.100))
    assert lag[31:219] == pytest.approx(np.full(188, 0.040))
    assert lag[-20:] == pytest.approx(np.full(20, 0.020))


def test_a_delay_that_makes_every_frame_stale_is_refused_naming_the_keys() -> None:
    cams = _cameras({c.name: 0.0 for c in load_scene(None).cameras})
    cams[1]["delay_ms"] = 120.0
    with pytest.raises(ConfigError, match=r"cameras\[1\]\.delay_ms.*control\.stale_ms"):
        parse_config({"cameras": cams})
    assert parse_config({"cameras": cams, "control": {"stale_ms": 200}}).cameras[1].delay_ms == 120
