"""Joint conventions between the cell (the arm model's joints) and the controller.

A parallel-linkage arm such as the IRB 2000 measures J3 against the horizontal, so the
controller's J3 is the model's J2 + J3 (``coupled``). Everything is in rad, J1..J6; the
controller's messages carry 10 slots, of which the first six are the arm's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Final

import numpy as np

from cell.core.types import FloatArray

#: A smooth (smoothstep) MoveAbsJ profile's peak speed over its mean speed.
PROFILE_PEAK: Final = 1.5


def to_controller(q: FloatArray, coupled: bool) -> FloatArray:
    """The controller's joints (rad) for the model's ``q``."""
    out = np.array(q, dtype=float)
    if coupled:
        out[2] = out[2] + out[1]
    return out


def from_controller(values: Sequence[float], coupled: bool) -> FloatArray:
    """The model's joints (rad) from a message's joint slots (the first six)."""
    out = np.array(values[:6], dtype=float)
    if coupled:
        out[2] = out[2] - out[1]
    return out


def move_time(q0: FloatArray, q1: FloatArray, duration: float, vmax: FloatArray) -> float:
    """A MoveAbsJ's time (s) from ``q0`` to ``q1`` (rad): ``duration``, or longer where a
    joint would pass its speed limit ``vmax`` (rad/s) on the smooth profile.

    Raises:
        ValueError: ``duration`` is negative or not finite.
    """
    if not math.isfinite(duration) or duration < 0:
        raise ValueError(f"duration must be ≥ 0 s, got {duration!r}")
    need = PROFILE_PEAK * float(np.max(np.abs(np.asarray(q1) - np.asarray(q0)) / vmax))
    return max(float(duration), need)
