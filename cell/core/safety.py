"""The safety supervisor: joint limits, speed and acceleration limits, watchdogs, halt latch.

Pure: the runtime feeds it numbers every tick and acts on what it returns. Nothing here
talks to a robot. Joint values are in rad, speeds in rad/s, accelerations in rad/s², times
in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cell.core.errors import LimitViolation
from cell.core.keepout import KeepOutBox, check_keep_out, check_keep_out_path
from cell.core.types import FloatArray

JOINT_NAMES = ("J1", "J2", "J3", "J4", "J5", "J6")


@dataclass(frozen=True)
class SafetyLimits:
    """Limits the supervisor enforces.

    Attributes:
        lower, upper: joint limits (rad) as the robot's controller has them.
        margin: kept clear of those limits (rad); commands inside the margin are refused.
        max_speed: per-joint speed limit (rad/s).
        max_accel: per-joint acceleration limit (rad/s²).
        keep_out: joint-space boxes no command may enter (``safety.keep_out``), nor a
            point-to-point move cross (:mod:`cell.core.keepout`).
    """

    lower: FloatArray
    upper: FloatArray
    margin: float
    max_speed: FloatArray
    max_accel: FloatArray
    keep_out: tuple[KeepOutBox, ...] = ()
    # the boxes' bounds stacked (B×6), for the per-tick test of all boxes in one pass
    _ko_lower: FloatArray = field(init=False, repr=False, compare=False)
    _ko_upper: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        stack = [b.lower for b in self.keep_out], [b.upper for b in self.keep_out]
        lo, hi = (np.array(x, dtype=np.float64).reshape(-1, 6) for x in stack)
        object.__setattr__(self, "_ko_lower", lo)
        object.__setattr__(self, "_ko_upper", hi)

    def near_keep_out(self, q0: FloatArray, q1: FloatArray) -> bool:
        """Whether the joint-space box spanned by ``q0`` and ``q1`` (rad) overlaps any
        keep-out box: False clears the segment between them of every box at once."""
        lo, hi = np.minimum(q0, q1), np.maximum(q0, q1)
        return bool(((hi >= self._ko_lower) & (lo <= self._ko_upper)).all(axis=1).any())

    @property
    def safe_lower(self) -> FloatArray:
        """Lowest joint values a command may reach (rad)."""
        return self.lower + self.margin

    @property
    def safe_upper(self) -> FloatArray:
        """Highest joint values a command may reach (rad)."""
        return self.upper - self.margin


def check_joint_target(limits: SafetyLimits, q: FloatArray, what: str = "the target") -> None:
    """Refuse, before any motion, a joint target outside the limits less the margin, or
    inside a keep-out box.

    Raises:
        LimitViolation: naming the first offending joint, its value and its range in degrees.
        KeepOut: (a ``LimitViolation``) naming the keep-out box the target is in.
    """
    q = np.asarray(q, dtype=np.float64)
    _check_limits(limits, q, what)
    if limits.keep_out:
        check_keep_out(limits.keep_out, q, what)


def _check_limits(limits: SafetyLimits, q: FloatArray, what: str) -> None:
    """The joint limits less the margin (rad); raises ``LimitViolation``."""
    if q.shape != (6,) or not np.isfinite(q).all():
        raise LimitViolation(f"{what} must be 6 finite joint values", joints=q.tolist())
    lo, hi = limits.safe_lower, limits.safe_upper
    if ((q >= lo) & (q <= hi)).all():
        return  # the usual case, checked in one pass (this runs every control tick)
    for i in range(6):
        if not lo[i] <= q[i] <= hi[i]:
            raise LimitViolation(
                f"{what} puts {JOINT_NAMES[i]} at {math.degrees(q[i]):.1f}°, outside its "
                f"allowed range {math.degrees(lo[i]):.1f}° to {math.degrees(hi[i]):.1f}° "
                f"(joint limits less a {math.degrees(limits.margin):.1f}° margin)",
                joint=JOINT_NAMES[i],
                value_deg=math.degrees(q[i]),
                lower_deg=math.degrees(lo[i]),
                upper_deg=math.degrees(hi[i]),
            )


@dataclass
class CommandCheck:
    """What the supervisor made of one streamed set-point.

    Attributes:
        q: the set-point to send (rad), after speed and acceleration limiting.
        velocity: the joint velocity it implies (rad/s).
        limited: speed or acceleration limiting changed the command this tick.
    """

    q: FloatArray
    velocity: FloatArray
    limited: bool


def limit_command(
    limits: SafetyLimits,
    q_now: FloatArray,
    q_cmd: FloatArray,
    v_prev: FloatArray,
    h: float,
    speed_scale: float = 1.0,
) -> CommandCheck:
    """Speed- and acceleration-limit one streamed set-point, and refuse one beyond the limits.

    Args:
        q_now: the last commanded joint position (rad).
        q_cmd: the controller's next set-point (rad).
        v_prev: the joint velocity of the previous tick (rad/s).
        h: the control period (s).
        speed_scale: the speed override's fraction s (:mod:`cell.core.override`): the speed
            limit is ``max_speed · s``, reached at no more than ``max_accel`` (a joint
            faster than it when the override drops slows down at the acceleration limit
            rather than in one step); values above 1 count as 1, so the configured
            speed and acceleration limits always hold.

    Raises:
        LimitViolation: when the limited set-point would leave the joint limits less the
            margin; the caller holds the robot and raises a fault.
        KeepOut: when the step from ``q_now`` to the limited set-point ends in, or
            crosses, a keep-out box.
    """
    v = (np.asarray(q_cmd, dtype=np.float64) - q_now) / h
    dv_max = limits.max_accel * h
    # np.minimum/np.maximum: the same clamp as np.clip at a fraction of its call overhead
    # (this runs every control tick).
    if speed_scale < 1.0:
        # The override's speed first, then the acceleration bound, then the configured
        # speed: both configured limits hold on every tick (|v_prev| ≤ max_speed).
        vs = limits.max_speed * speed_scale
        v_lim = np.minimum(np.maximum(v, -vs), vs)
        v_lim = np.minimum(np.maximum(v_lim, v_prev - dv_max), v_prev + dv_max)
    else:
        v_lim = np.minimum(np.maximum(v, v_prev - dv_max), v_prev + dv_max)
    v_lim = np.minimum(np.maximum(v_lim, -limits.max_speed), limits.max_speed)
    limited = bool((np.abs(v_lim - v) > 1e-12).any())
    q = q_now + v_lim * h
    what = "the controller's next set-point"
    _check_limits(limits, q, what)
    if limits.keep_out and limits.near_keep_out(q_now, q):
        # the step itself, not only where it ends: a thin box between two ticks counts;
        # box by box only when the step's bounding box overlaps one (rarely: one pass)
        check_keep_out_path(limits.keep_out, q_now, q, what)
    return CommandCheck(q=q, velocity=v_lim, limited=limited)


@dataclass
class DivergenceWatchdog:
    """Aborts a move whose error norm keeps growing, or grows past a factor of its start.

    Attributes:
        grow_ticks: consecutive ticks of growth that count as divergence.
        factor: the error norm may not exceed this multiple of its value at the start.
        floor: norms below this (in the error's units) never count as divergence, so
            noise around convergence does not trip the watchdog.
    """

    grow_ticks: int = 50
    factor: float = 3.0
    floor: float = 1.0
    _start: float | None = field(default=None, init=False)
    _last: float = field(default=math.inf, init=False)
    _growing: int = field(default=0, init=False)

    def reset(self) -> None:
        """Forget the current move; the next ``update`` sets the reference norm."""
        self._start, self._last, self._growing = None, math.inf, 0

    def update(self, error_norm: float) -> str | None:
        """Feed one tick's error norm; returns the reason when the move diverges."""
        if not math.isfinite(error_norm):
            return "the control error is not finite"
        if self._start is None:
            self._start = max(error_norm, self.floor)
        self._growing = self._growing + 1 if error_norm > self._last else 0
        self._last = error_norm
        if error_norm > self.factor * self._start:
            return (
                f"the control error grew to {error_norm:.3g}, more than {self.factor:g} times "
                f"its starting value {self._start:.3g}"
            )
        if self._growing >= self.grow_ticks and error_norm > self.floor:
            return f"the control error grew for {self._growing} ticks in a row"
        return None


@dataclass
class OverrunWatchdog:
    """Faults when the control loop misses its deadline too many ticks in a row.

    Attributes:
        max_consecutive: overrunning ticks in a row that raise a fault.
    """

    max_consecutive: int = 5
    consecutive: int = field(default=0, init=False)
    total: int = field(default=0, init=False)

    def update(self, overran: bool) -> str | None:
        """Feed one tick; returns the reason when the loop cannot keep its rate."""
        if overran:
            self.consecutive += 1
            self.total += 1
        else:
            self.consecutive = 0
        if self.consecutive >= self.max_consecutive:
            return f"the control loop overran its period {self.consecutive} ticks in a row"
        return None


@dataclass
class HaltLatch:
    """Once set, stays set until ``reset``: the robot holds and no motion starts."""

    reason: str | None = None

    @property
    def is_set(self) -> bool:
        """True while halted."""
        return self.reason is not None

    def set(self, reason: str) -> None:
        """Latch a halt; the first reason is kept."""
        if self.reason is None:
            self.reason = reason

    def reset(self) -> None:
        """Clear the halt."""
        self.reason = None


def stale_cameras(ages_s: dict[str, float | None], stale_s: float) -> list[str]:
    """Cameras whose latest detection is missing (None) or older than ``stale_s`` seconds."""
    return [name for name, age in ages_s.items() if age is None or age > stale_s]
