"""Statistics of a fixed-rate loop: period percentiles, lateness, overruns, stage times."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class LoopStats:
    """Rolling statistics over the last ``window`` ticks of a loop of period ``period_s``.

    All times are seconds on the loop's clock; the report gives milliseconds.
    """

    period_s: float
    window: int = 5000
    ticks: int = 0
    overruns: int = 0
    _last_start: float | None = field(default=None, init=False)
    _periods: collections.deque[float] = field(init=False)
    _lateness: collections.deque[float] = field(init=False)
    _stages: dict[str, collections.deque[float]] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        self._periods = collections.deque(maxlen=self.window)
        self._lateness = collections.deque(maxlen=self.window)

    def tick(self, start: float, deadline: float) -> None:
        """Record a tick that began at ``start`` for the deadline ``deadline``."""
        self.ticks += 1
        if self._last_start is not None:
            self._periods.append(start - self._last_start)
        self._last_start = start
        self._lateness.append(max(0.0, start - deadline))

    def stage(self, name: str, seconds: float) -> None:
        """Record time spent in one stage of the current tick."""
        d = self._stages.get(name)
        if d is None:
            d = self._stages[name] = collections.deque(maxlen=self.window)
        d.append(seconds)

    def samples(self, stage: str) -> np.ndarray:
        """The recorded times of one stage (s), oldest first."""
        return np.asarray(self._stages.get(stage, ()), dtype=np.float64)

    def overrun(self) -> None:
        """Count a tick whose work did not finish within its period."""
        self.overruns += 1

    def restart(self) -> None:
        """Forget the previous tick's start, e.g. between two moves."""
        self._last_start = None

    def report(self) -> dict[str, Any]:
        """Period p50/p99/max, period error p99, lateness and stage medians, in ms."""
        out: dict[str, Any] = {
            "rate_hz": 1.0 / self.period_s,
            "ticks": self.ticks,
            "overruns": self.overruns,
        }
        if self._periods:
            p = np.asarray(self._periods) * 1e3
            err = np.abs(p - self.period_s * 1e3)
            out.update(
                period_p50_ms=float(np.percentile(p, 50)),
                period_p99_ms=float(np.percentile(p, 99)),
                period_max_ms=float(p.max()),
                period_error_p99_ms=float(np.percentile(err, 99)),
            )
        if self._lateness:
            late = np.asarray(self._lateness) * 1e3
            out.update(
                lateness_p50_ms=float(np.percentile(late, 50)),
                lateness_p99_ms=float(np.percentile(late, 99)),
            )
        out["stages_p50_ms"] = {
            k: float(np.percentile(np.asarray(v) * 1e3, 50)) for k, v in self._stages.items() if v
        }
        return out
