"""Statistics of a fixed-rate loop: period percentiles, lateness, overruns, stage times,
and the two latencies of a frame to the command that used it.

Which latency counts: the targets (median ≤ 5 ms, p99 ≤ 15 ms) apply to a frame's arrival
at the host → the command (stage ``arrival_to_command``): what the controller adds. The
time from the frame's exposure (``exposure_to_command``) also holds the camera's own
delivery delay (readout and transfer; for a simulated camera its render and ``delay_ms``)
and is reported beside it.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# The latency stages the report gives p50 and p99 of: the one the targets apply to first.
LATENCY_STAGES = ("arrival_to_command", "exposure_to_command")


class _Ring:
    """The last ``size`` floats, in a preallocated array.

    ``GET /status`` reads the statistics up to 100 times a second from another thread; a
    deque would have to be copied into an array element by element each time, holding the
    GIL for a millisecond that the control loop then waits for.
    """

    def __init__(self, size: int) -> None:
        self._buf = np.empty(size, dtype=np.float64)
        self._n = 0  # values ever written

    def append(self, x: float) -> None:
        self._buf[self._n % self._buf.size] = x
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, self._buf.size)

    def values(self) -> np.ndarray:
        """The stored values, oldest first (a copy)."""
        n, size = self._n, self._buf.size
        if n <= size:
            return self._buf[:n].copy()
        i = n % size
        return np.concatenate((self._buf[i:], self._buf[:i]))


@dataclass
class LoopStats:
    """Rolling statistics over the last ``window`` ticks of a loop of period ``period_s``.

    All times are seconds on the loop's clock; the report gives milliseconds. The loop
    thread writes, any thread may read.
    """

    period_s: float
    window: int = 5000
    ticks: int = 0
    overruns: int = 0
    _last_start: float | None = field(default=None, init=False)
    _periods: _Ring = field(init=False)
    _lateness: _Ring = field(init=False)
    _stages: dict[str, _Ring] = field(default_factory=dict, init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False)

    def __post_init__(self) -> None:
        self._periods = _Ring(self.window)
        self._lateness = _Ring(self.window)

    def tick(self, start: float, deadline: float) -> None:
        """Record a tick that began at ``start`` for the deadline ``deadline``."""
        with self._lock:
            self.ticks += 1
            if self._last_start is not None:
                self._periods.append(start - self._last_start)
            self._last_start = start
            self._lateness.append(max(0.0, start - deadline))

    def stage(self, name: str, seconds: float) -> None:
        """Record time spent in one stage of the current tick."""
        with self._lock:
            d = self._stages.get(name)
            if d is None:
                d = self._stages[name] = _Ring(self.window)
            d.append(seconds)

    def samples(self, stage: str) -> np.ndarray:
        """The recorded times of one stage (s), oldest first."""
        with self._lock:
            d = self._stages.get(stage)
            return np.empty(0) if d is None else d.values()

    def overrun(self) -> None:
        """Count a tick whose work did not finish within its period."""
        with self._lock:
            self.overruns += 1

    def restart(self) -> None:
        """Forget the previous tick's start, e.g. between two moves."""
        with self._lock:
            self._last_start = None

    def report(self) -> dict[str, Any]:
        """Period p50/p99/max, period error p99, lateness, stage medians, and p50/p99 of
        each latency (``arrival_to_command_p50_ms``, ...), in ms."""
        with self._lock:
            periods = self._periods.values()
            late = self._lateness.values()
            stages = {k: v.values() for k, v in self._stages.items() if len(v)}
            out: dict[str, Any] = {
                "rate_hz": 1.0 / self.period_s,
                "ticks": self.ticks,
                "overruns": self.overruns,
            }
        if periods.size:
            p = periods * 1e3
            err = np.abs(p - self.period_s * 1e3)
            p50, p99 = np.percentile(p, [50, 99])
            out.update(
                period_p50_ms=float(p50),
                period_p99_ms=float(p99),
                period_max_ms=float(p.max()),
                period_error_p99_ms=float(np.percentile(err, 99)),
            )
        if late.size:
            l50, l99 = np.percentile(late * 1e3, [50, 99])
            out.update(lateness_p50_ms=float(l50), lateness_p99_ms=float(l99))
        for name in LATENCY_STAGES:
            if name in stages:
                l50, l99 = np.percentile(stages[name] * 1e3, [50, 99])
                out[f"{name}_p50_ms"], out[f"{name}_p99_ms"] = float(l50), float(l99)
        out["stages_p50_ms"] = {k: float(np.median(v) * 1e3) for k, v in stages.items()}
        return out
