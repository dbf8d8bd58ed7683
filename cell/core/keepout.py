"""Joint-space keep-out boxes: poses the arm must never take, and straight paths through them.

The cell has no kinematics, so it cannot know the table or a fixture in Cartesian space.
What it can refuse is a joint vector: a box is the set of joint vectors ``q`` with
``lower[i] <= q[i] <= upper[i]`` for every joint ``i``, a bound of ±inf leaving that joint
free. A point-to-point move goes from the current joints to the target; here it is taken as
the straight segment in joint space (the path an axis-interpolated move follows), and it is
refused when the segment meets a box (the slab method). Cartesian zones are the robot
controller's business (the IRC5's World Zones), which it enforces itself.

Pure: numpy only. Joint values in rad.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cell.core.errors import KeepOut
from cell.core.types import FloatArray

__all__ = [
    "KeepOutBox",
    "box_contains",
    "boxes_from_degrees",
    "check_keep_out",
    "check_keep_out_path",
    "segment_hits",
]

_JOINTS = ("J1", "J2", "J3", "J4", "J5", "J6")


@dataclass(frozen=True)
class KeepOutBox:
    """One keep-out box in joint space.

    Attributes:
        name: the operator's name for it (shown in every refusal).
        lower, upper: 6 bounds each (rad); ``-inf`` / ``+inf`` leave a joint unbounded.
    """

    name: str
    lower: FloatArray
    upper: FloatArray

    def describe(self) -> str:
        """The box's bounded joints in degrees, e.g. ``J2 in [40.0°, 90.0°], J3 ≤ -10.0°``."""
        parts = []
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True)):
            if math.isinf(lo) and math.isinf(hi):
                continue
            if math.isinf(lo):
                parts.append(f"{_JOINTS[i]} ≤ {math.degrees(hi):.1f}°")
            elif math.isinf(hi):
                parts.append(f"{_JOINTS[i]} ≥ {math.degrees(lo):.1f}°")
            else:
                parts.append(f"{_JOINTS[i]} in [{math.degrees(lo):.1f}°, {math.degrees(hi):.1f}°]")
        return ", ".join(parts)


def box_contains(box: KeepOutBox, q: FloatArray) -> bool:
    """Whether joint vector ``q`` (rad) is inside ``box`` (its faces included)."""
    return bool(((q >= box.lower) & (q <= box.upper)).all())


# Joint motion below this is no motion (rad): far below any encoder's resolution, and a
# division by it could overflow.
_STILL_RAD = 1e-12


def segment_hits(box: KeepOutBox, q0: FloatArray, q1: FloatArray) -> bool:
    """Whether the straight joint-space segment ``q0 -> q1`` (rad) meets ``box``.

    The slab method: on each joint the segment ``q0 + t·(q1 - q0)``, ``t`` in [0, 1], lies
    between the box's two faces for an interval of ``t``; the segment meets the box when
    the intersection of those intervals is not empty. A joint that does not move keeps
    the segment inside its slab for every ``t`` or for none.
    """
    d = q1 - q0
    t_lo, t_hi = 0.0, 1.0
    for i in range(len(d)):
        lo, hi = box.lower[i], box.upper[i]
        if abs(d[i]) < _STILL_RAD:  # a joint that (all but) does not move: no overflow
            if not lo <= q0[i] <= hi:
                return False
            continue
        a, b = (lo - q0[i]) / d[i], (hi - q0[i]) / d[i]
        if a > b:
            a, b = b, a
        t_lo, t_hi = max(t_lo, a), min(t_hi, b)
        if t_lo > t_hi:
            return False
    return True


def check_keep_out(boxes: Sequence[KeepOutBox], q: FloatArray, what: str = "the target") -> None:
    """Refuse a joint vector ``q`` (rad) inside any box.

    Raises:
        KeepOut: naming the box, its bounds and the joints (deg).
    """
    for box in boxes:
        if box_contains(box, q):
            raise KeepOut(
                f"{what} is inside the keep-out box {box.name!r} ({box.describe()}); "
                "choose joints outside it",
                box=box.name,
                joints_deg=[math.degrees(x) for x in q],
            )


def check_keep_out_path(
    boxes: Sequence[KeepOutBox], q0: FloatArray, q1: FloatArray, what: str = "the move"
) -> None:
    """Refuse the straight joint-space path from ``q0`` to ``q1`` (rad) when its end is in
    a box or it crosses one.

    A path that starts inside a box and ends outside it is allowed: a box is convex, so a
    straight path leaving it never enters it again, and that is how the arm is brought
    out of a box it was put in (a box configured around where it stood).

    Raises:
        KeepOut: naming the box, and whether the end is inside it or the path crosses it.
    """
    for box in boxes:
        if box_contains(box, q1):
            check_keep_out((box,), q1, f"the end of {what}")
        if not box_contains(box, q0) and segment_hits(box, q0, q1):
            raise KeepOut(
                f"{what} passes through the keep-out box {box.name!r} ({box.describe()}) "
                "on its straight joint path; go around it in two moves",
                box=box.name,
                from_deg=[math.degrees(x) for x in q0],
                to_deg=[math.degrees(x) for x in q1],
            )


def boxes_from_degrees(
    boxes: Sequence[tuple[str, Sequence[float | None], Sequence[float | None]]],
) -> tuple[KeepOutBox, ...]:
    """Boxes from ``(name, lower_deg, upper_deg)`` with None for an unbounded joint (deg)."""
    out = []
    for name, lo, hi in boxes:
        lower = np.array([-math.inf if v is None else math.radians(v) for v in lo])
        upper = np.array([math.inf if v is None else math.radians(v) for v in hi])
        out.append(KeepOutBox(name, lower, upper))
    return tuple(out)
