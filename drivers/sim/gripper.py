"""The simulated parallel gripper and its grasp rule.

Closing decides at once whether a grasp forms: only for a dice whose centre lies within
5 mm of the grasp point (TCP) and whose faces are within 8° of square to the fingers.
The fingers then close onto the dice, and when they arrive a fixed constraint holds it
to the TCP, centred and squared as a parallel gripper would. Otherwise the fingers close
onto whatever is between them (or fully) and nothing is held.

The :class:`Gripper` is not locked; its world calls it under the world's lock.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
import pybullet as p

from cell.core.types import FloatArray
from drivers.base import GripperResult
from drivers.sim import model
from drivers.sim.bodies import Bodies, SimObject, quat

GRASP_CENTRE_TOL_M: Final = 0.005
GRASP_SQUARE_TOL_DEG: Final = 8.0
FINGER_SPEED_M_S: Final = 0.10
FINGER_CLEARANCE_M: Final = 0.0005
# The links that must not collide with a held object (it sits between the fingers).
_HOLDING_LINKS: Final = ("gripper", "plate", "finger_left", "finger_right", "tcp", "link6")


def _cube_rotations() -> FloatArray:
    """The 24 proper rotations that map a cube onto itself (signed permutation matrices)."""
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for signs in np.ndindex(2, 2, 2):
            m = np.zeros((3, 3))
            for row, col in enumerate(perm):
                m[row, col] = 1.0 if signs[row] == 0 else -1.0
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.array(out)


CUBE_ROTATIONS: Final = _cube_rotations()
"""The cube's 24 proper symmetries (24×3×3)."""


def squareness_deg(r_rel: FloatArray) -> tuple[float, FloatArray]:
    """Angle (deg) from ``r_rel`` to the nearest cube symmetry, and that symmetry's rotation.

    ``r_rel`` is a dice's orientation in the tool frame; 0° means its faces are square to
    the fingers.
    """
    best, best_s = 180.0, np.eye(3)
    for s in CUBE_ROTATIONS:
        c = (np.trace(s.T @ r_rel) - 1.0) / 2.0
        ang = math.degrees(math.acos(max(-1.0, min(1.0, c))))
        if ang < best:
            best, best_s = ang, s
    return best, best_s


class Gripper:
    """The fingers' state, the grasp rule and the held object; see the module docstring.

    ``position`` and ``target`` are each finger's travel from the centre line (m).

    Args:
        world: the bodies (the arm's links and the objects between the fingers).
        params: the arm's parameter table (finger and tool geometry).
    """

    def __init__(self, world: Bodies, params: model.ArmParameters) -> None:
        self._w = world
        self._params = params
        self.position = params.max_opening / 2
        self.target = params.max_opening / 2
        self.closed = False
        self.held: SimObject | None = None
        self.result = GripperResult(False, False, "")
        self._constraint: int | None = None
        self._pending: SimObject | None = None  # a grasp that forms when the fingers arrive
        self._held_pose: FloatArray | None = None  # the held object's pose in the TCP frame

    @property
    def done(self) -> bool:
        """Whether the fingers have reached their target."""
        return self.position == self.target

    def command(self, closed: bool) -> None:
        """Start closing (the grasp rule decides now) or opening; see the module docstring."""
        if closed:
            self.result = self._plan_grasp()
        else:
            self._release()
            self.target = self._params.max_opening / 2
            self.closed = False
            self.result = GripperResult(closed=False, holding=False, reason="")

    def advance(self, dt: float) -> None:
        """Move the fingers ``dt`` s towards their target; a planned grasp forms on arrival."""
        if self.position == self.target:
            return
        d = FINGER_SPEED_M_S * dt
        gap = self.target - self.position
        self.position = self.target if abs(gap) <= d else self.position + math.copysign(d, gap)
        if self.position == self.target:
            self._finish()

    def snap(self) -> None:
        """Put the fingers at their target at once (``instant`` motion)."""
        self.position = self.target
        self._finish()

    def carry(self) -> None:
        """Put a held object back in the fingers, at rest (after the arm was teleported)."""
        if self.held is None or self._held_pose is None:
            return
        cid = self._w.cid
        t = self._w.link_pose("tcp") @ self._held_pose
        body = self.held.body
        p.resetBasePositionAndOrientation(
            body, t[:3, 3].tolist(), quat(t[:3, :3]), physicsClientId=cid
        )
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=cid)

    def _plan_grasp(self) -> GripperResult:
        if self.held is not None:
            return GripperResult(True, True, "")
        if self.closed:
            return GripperResult(True, False, "the gripper is already closed")
        self.closed = True
        prm = self._params
        inv = np.linalg.inv(self._w.link_pose("tcp"))
        best: tuple[float, SimObject, FloatArray] | None = None
        reach = prm.max_opening / 2
        tip = prm.body_size[2] + prm.finger_length - prm.tool_length
        for obj in self._w.objects.values():
            rel = inv @ self._w.body_pose(obj.body)
            x, y, z = rel[:3, 3]
            h = max(obj.size) / 2
            between = (
                abs(y) < reach
                and abs(x) < prm.finger_depth / 2 + h
                and -prm.finger_length + tip - h < z < tip + h
            )
            if between and (best is None or np.linalg.norm(rel[:3, 3]) < best[0]):
                best = (float(np.linalg.norm(rel[:3, 3])), obj, rel)
        if best is None:
            self.target = 0.0
            return GripperResult(True, False, "nothing between the fingers")
        off, obj, rel = best
        # half the object's extent along the fingers' closing direction (tool y)
        extent_y = 0.5 * float(np.abs(rel[1, :3]) @ np.array(obj.size))
        y = float(rel[1, 3])
        if obj.kind != "dice":
            self.target = self._contact_target(y, extent_y)
            return GripperResult(True, False, f"{obj.name} is clutter, not a dice")
        ang, sym = squareness_deg(rel[:3, :3])
        if off > GRASP_CENTRE_TOL_M:
            self.target = self._contact_target(y, extent_y)
            return GripperResult(
                True,
                False,
                f"{obj.name} is {off * 1000:.1f} mm from the grasp point "
                f"(tolerance {GRASP_CENTRE_TOL_M * 1000:.0f} mm)",
            )
        if ang > GRASP_SQUARE_TOL_DEG:
            self.target = self._contact_target(y, extent_y)
            return GripperResult(
                True,
                False,
                f"{obj.name} is {ang:.1f}° from square to the fingers "
                f"(tolerance {GRASP_SQUARE_TOL_DEG:.0f}°)",
            )
        # a parallel gripper centres the dice between its fingers and squares it
        held = np.eye(4)
        held[:3, :3] = sym
        held[:3, 3] = [rel[0, 3], 0.0, rel[2, 3]]
        self._pending = obj
        self._held_pose = held
        self.target = obj.size[0] / 2 + FINGER_CLEARANCE_M
        self._collide_with_hand(obj, False)
        return GripperResult(True, True, "")

    def _contact_target(self, y: float, extent: float) -> float:
        """Finger travel that stops both fingers just short of an object at ``y`` (tool)."""
        left = y + extent + FINGER_CLEARANCE_M  # the +y finger meets the object's +y face
        right = -(y - extent) + FINGER_CLEARANCE_M
        return float(np.clip(max(left, right), 0.0, self._params.max_opening / 2))

    def _collide_with_hand(self, obj: SimObject, enable: bool) -> None:
        w = self._w
        for link in _HOLDING_LINKS:
            p.setCollisionFilterPair(
                w.robot.body, obj.body, w.robot.links[link], -1, int(enable), physicsClientId=w.cid
            )

    def _finish(self) -> None:
        """The fingers have arrived: a planned grasp becomes a fixed constraint to the TCP."""
        obj, rel = self._pending, self._held_pose
        if obj is None:
            return
        assert rel is not None
        w = self._w
        self._constraint = int(
            p.createConstraint(
                w.robot.body,
                w.robot.links["tcp"],
                obj.body,
                -1,
                p.JOINT_FIXED,
                [0, 0, 0],
                parentFramePosition=rel[:3, 3].tolist(),
                childFramePosition=[0, 0, 0],
                parentFrameOrientation=quat(rel[:3, :3]),
                physicsClientId=w.cid,
            )
        )
        p.changeConstraint(self._constraint, maxForce=200.0, physicsClientId=w.cid)
        self.held, self._pending = obj, None

    def _release(self) -> None:
        if self._constraint is not None:
            p.removeConstraint(self._constraint, physicsClientId=self._w.cid)
        obj = self.held or self._pending
        if obj is not None:
            self._collide_with_hand(obj, True)
        self.held = self._pending = None
        self._constraint = None
        self._held_pose = None
