"""The speed override: the pendant's percentage, as a time scaling of every motion (pure).

An override of ``p`` % runs a motion's reference trajectory at the fraction s = p/100 of
its speed: the trajectory's own time τ advances at the rate dτ/dt = s(t) ≤ 1 instead of 1,
so the path is the same and only its timing stretches (the reference's speed scales by s,
its acceleration by s² at a steady s). The loop advances τ every tick and the controllers
sample their references at τ; the loop's speed clamp scales by s too.

A change of the override applies to the running motion at once, with s ramped linearly
towards the new fraction at the slope 1/``RAMP_S``: a change of any size completes within
``RAMP_S`` (200 ms), and dτ/dt is continuous, so the reference's velocity has no step.

::

    SpeedOverride   the operator's setting, shared by the API and the loop's threads
    TimeScale       one motion's τ(t) and s(t), advanced by the loop (no I/O, no clock)
"""

from __future__ import annotations

import math
from typing import Final

from cell.core.errors import RequestInvalid

__all__ = ["MAX_PERCENT", "MIN_PERCENT", "RAMP_S", "SpeedOverride", "TimeScale"]

MIN_PERCENT: Final = 1
MAX_PERCENT: Final = 100
# The longest a change of the override takes to reach its new rate (s): the slope of the
# ramp is 1/RAMP_S per second, so 100 % → 1 % takes 0.198 s and 100 % → 30 % 0.14 s.
RAMP_S: Final = 0.2


def _checked_percent(percent: int) -> int:
    """The percentage, refused outside 1..100 (a fraction above 1 would exceed the limits)."""
    if isinstance(percent, bool) or not isinstance(percent, int):
        raise RequestInvalid(
            f"the speed override must be a whole percentage, got {percent!r}", percent=percent
        )
    if not MIN_PERCENT <= percent <= MAX_PERCENT:
        raise RequestInvalid(
            f"the speed override must be between {MIN_PERCENT} and {MAX_PERCENT} %, got "
            f"{percent} %",
            percent=percent,
        )
    return percent


class SpeedOverride:
    """The operator's speed override, in memory only (it starts at ``control.override_percent``).

    Written from the API's thread, read by the motion loop's once per tick: the value is
    one immutable int rebound in a single assignment (atomic in CPython), so a reader sees
    the old or the new value, never a torn one.
    """

    def __init__(self, percent: int = MAX_PERCENT) -> None:
        self._percent = _checked_percent(percent)

    @property
    def percent(self) -> int:
        """The override now (%, 1..100)."""
        return self._percent

    @property
    def fraction(self) -> float:
        """The override as the rate s of the trajectories' time (0.01..1)."""
        return self._percent / 100.0

    def set(self, percent: int) -> int:
        """Set the override (%, 1..100); returns it. Running motions ramp to it.

        Raises:
            RequestInvalid: outside 1..100 or not a whole number.
        """
        value = _checked_percent(percent)
        self._percent = value
        return value


class TimeScale:
    """One motion's trajectory time τ(t) under the override, from τ = 0 at t = 0.

    ``advance(t, target)`` moves the real time on to ``t`` (s since the motion's start),
    the rate s towards ``target`` at the slope 1/``ramp_s`` (linear, s continuous), and
    integrates τ exactly over the piecewise-linear s. At a steady rate τ is computed from
    the last point the rate changed, ``τ_a + s·(t − t_a)``, so a motion run at 100 %
    throughout has τ = t exactly (no drift from summed periods).

    Attributes:
        rate: s now (trajectory seconds per second, 0 < s ≤ 1).
        tau: τ now (s of trajectory time).
        t: the real time of the last advance (s).
        ramp_s: the time a change of the whole range 0..1 takes (s).
    """

    def __init__(self, rate: float = 1.0, ramp_s: float = RAMP_S) -> None:
        if not (0.0 < rate <= 1.0) or not (math.isfinite(ramp_s) and ramp_s > 0.0):
            raise RequestInvalid(
                f"a time scale needs a rate in (0, 1] and a positive ramp, got {rate}, {ramp_s}"
            )
        self.rate = rate
        self.ramp_s = ramp_s
        self.t = 0.0
        self.tau = 0.0
        self._anchor = (0.0, 0.0)  # (t, τ) where the rate last stopped changing

    def advance(self, t: float, target: float) -> float:
        """Move on to real time ``t`` (s) with the rate heading for ``target`` (0..1];
        returns τ at ``t`` (s). A ``t`` not after the last one changes nothing."""
        target = min(1.0, max(1e-6, target))  # never above the configured speed
        dt = t - self.t
        if not dt > 0.0:
            return self.tau
        diff = target - self.rate
        if diff != 0.0:
            need = abs(diff) * self.ramp_s  # the time the ramp still takes (s)
            t_r = min(dt, need)
            new = target if t_r >= need else self.rate + math.copysign(t_r / self.ramp_s, diff)
            self._anchor = (self.t + t_r, self.tau + 0.5 * (self.rate + new) * t_r)
            self.rate = new
        t_a, tau_a = self._anchor
        self.t = t
        self.tau = tau_a + self.rate * (t - t_a)
        return self.tau
