"""The simulated arm's joint servo and its point-to-point trajectories. Pure numpy.

pybullet does not enforce a URDF's velocity limits, so the simulated cell drives the arm
kinematically through :class:`JointServo` at the physics rate. In ``dynamic`` mode a
set-point is followed through

1. a limiter: the reference moves towards the set-point as fast as the speed and
   acceleration limits allow, braking in time to stop on it;
2. a first-order lag with time constant ``tau`` (the joint controllers' bandwidth).

A first-order lag's output is a convex combination of past inputs, so it keeps the
limiter's speed and acceleration bounds: the joints never exceed either limit. In
``instant`` mode the joints jump to the set-point (the thesis's virtual robot, §2.4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from cell.core.types import FloatArray

# Peak speed and peak acceleration of the quintic blend s(τ) = 10τ³ − 15τ⁴ + 6τ⁵,
# per unit distance and unit duration.
QUINTIC_PEAK_SPEED = 1.875
QUINTIC_PEAK_ACCEL = 10.0 / math.sqrt(3.0)


@dataclass
class PointToPoint:
    """A quintic joint move from ``q0`` to ``q1`` (rad) starting at ``t0`` taking ``duration`` s."""

    q0: FloatArray
    q1: FloatArray
    t0: float
    duration: float

    @staticmethod
    def min_duration(dq: FloatArray, vmax: FloatArray, amax: FloatArray) -> float:
        """Shortest quintic move of ``dq`` (rad) within speed and acceleration limits, s."""
        d = np.abs(dq)
        t_v = QUINTIC_PEAK_SPEED * d / vmax
        t_a = np.sqrt(QUINTIC_PEAK_ACCEL * d / amax)
        return float(max(np.max(t_v), np.max(t_a), 0.0))

    def at(self, t: float) -> FloatArray:
        """The set-point at time ``t`` (s)."""
        if self.duration <= 0.0:
            return self.q1.copy()
        tau = min(max((t - self.t0) / self.duration, 0.0), 1.0)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        return self.q0 + s * (self.q1 - self.q0)

    def done(self, t: float) -> bool:
        return t >= self.t0 + self.duration


class JointServo:
    """Joint positions (rad) that follow a set-point within speed and acceleration limits.

    Args:
        q0: initial joint positions, rad.
        vmax, amax: per-joint speed (rad/s) and acceleration (rad/s²) limits.
        tau: lag time constant, s (0: none).
        dt: step, s.
        mode: ``dynamic`` or ``instant``.
    """

    def __init__(
        self,
        q0: FloatArray,
        vmax: FloatArray,
        amax: FloatArray,
        tau: float,
        dt: float,
        mode: Literal["dynamic", "instant"] = "dynamic",
    ) -> None:
        self.vmax = np.asarray(vmax, dtype=float)
        self.amax = np.asarray(amax, dtype=float)
        self.dt = float(dt)
        self.mode = mode
        self.alpha = 1.0 if tau <= 0.0 else 1.0 - math.exp(-self.dt / tau)
        self.reset(q0)

    def reset(self, q: FloatArray) -> None:
        """Stand still at ``q`` (rad), with the set-point there too."""
        q = np.asarray(q, dtype=float).copy()
        self.q = q.copy()
        self.dq = np.zeros_like(q)
        self.r = q.copy()
        self.dr = np.zeros_like(q)
        self.target = q.copy()

    def stopping_point(self) -> FloatArray:
        """Where the reference comes to rest braking at full deceleration from now, rad.

        In discrete steps braking from v covers v²/(2a) + |v|·dt/2.
        """
        v = np.abs(self.dr)
        return self.r + np.sign(self.dr) * (v**2 / (2.0 * self.amax) + v * self.dt / 2.0)

    def step(self) -> None:
        """Advance one step of ``dt`` towards ``target``."""
        if self.mode == "instant":
            self.q = self.target.copy()
            self.r = self.q.copy()
            self.dq[:] = 0.0
            self.dr[:] = 0.0
            return
        dt = self.dt
        e = self.target - self.r
        # The fastest speed from which braking by amax·dt per step still stops on the
        # set-point (a_dt²·n(n+1)/2 = |e|, v = n·a·dt), or the speed landing on it now.
        adt = self.amax * dt
        n = np.sqrt(0.25 + 2.0 * np.abs(e) / (adt * dt)) - 0.5
        v_des = np.sign(e) * np.minimum(np.minimum(self.vmax, n * adt), np.abs(e) / dt)
        dv = np.clip(v_des - self.dr, -adt, adt)
        self.dr = np.clip(self.dr + dv, -self.vmax, self.vmax)
        self.r = self.r + self.dr * dt
        q_new = self.q + self.alpha * (self.r - self.q)
        self.dq = (q_new - self.q) / dt
        self.q = q_new

    @property
    def settled(self) -> bool:
        """The reference rests on the set-point and the joints have caught up (1 µrad)."""
        return bool(
            np.all(np.abs(self.dr) < 1e-9)
            and np.all(np.abs(self.r - self.target) < 1e-9)
            and np.all(np.abs(self.q - self.target) < 1e-6)
        )
