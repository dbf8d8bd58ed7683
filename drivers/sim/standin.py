"""The operator's stand-in: the joint angles a person with a teach pendant would reach.

For each die, the grasp pose; for each place, the pose that holds a die whose bottom rests
on the pad. Computed from the simulator's model (the arm's parameter table), for demos
and checks only: the controller never sees them.

The rules (issue #12, item 5):

- the gripper vertical (tool z pointing straight down), its TCP at the die's centre, or
  at a held die's centre over the pad;
- the fingers across two opposite faces of the die: of the die's four symmetric yaws
  (one per 90°) those that leave the marker facing every camera (its plate's normal
  within :data:`MARKER_FACING_DEG` of the direction to each), and of those the one
  nearest the gripper's yaw at home; ``None`` where none does (cameras 90° apart and a
  die turned 40°: each of its grasps turns the marker 85° or more from one camera, which
  then sees the plate edge-on; no operator could teach there);
- the inverse-kinematics solution on the arm's usual branch (wrist not flipped, J5 on the
  side of home) nearest the home joints;
- ``None`` where that pose is out of reach within the joint limits, or where a die does not
  stand on a face (no vertical grasp squares it).

Pure numpy over :mod:`drivers.sim.model`; no pybullet.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache
from typing import Final

import numpy as np

from cell.core.types import FloatArray
from drivers.sim import model

MARKER_FACING_DEG: Final = 80.0
"""How far (deg) the marker's normal may turn from the direction to a camera for a grasp
of the stand-in's: beyond, the tracker sees the plate too obliquely."""

UPRIGHT_TOL_DEG: Final = 8.0
"""How far (deg) a die's nearest-to-vertical axis may lean for a vertical grasp: the
grasp rule's squareness tolerance (:mod:`drivers.sim.gripper`)."""


def home_yaw(params: model.ArmParameters = model.IRB2000) -> float:
    """The gripper's yaw at home, rad: the direction of the tool's x axis (the marker's
    normal) in the horizontal plane, from world +x towards +y."""
    r = model.forward_kinematics(params.home, params)[:3, :3]
    return math.atan2(float(r[1, 0]), float(r[0, 0]))


def tool_down(position: FloatArray, yaw: float) -> FloatArray:
    """The TCP pose (4×4, world) pointing straight down at ``position`` (m), the tool's x
    axis (the marker's normal) at ``yaw`` (rad) in the horizontal plane."""
    c, s = math.cos(yaw), math.sin(yaw)
    t = np.eye(4)
    # columns: tool x horizontal at yaw, tool y = z × x, tool z down
    t[:3, :3] = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    t[:3, 3] = position
    return t


def nearest_symmetric_yaw(yaw: float, reference: float) -> float:
    """Of ``yaw + k·90°`` (rad), the one nearest ``reference`` (rad)."""
    quarter = math.pi / 2
    return reference + math.remainder(yaw - reference, quarter)


def standing_yaw(rotation: FloatArray) -> float | None:
    """The yaw (rad) of a die standing on a face, from its orientation (3×3, world): the
    angle of one of its horizontal axes; ``None`` when no axis is within
    :data:`UPRIGHT_TOL_DEG` of vertical."""
    r = np.asarray(rotation, dtype=float)
    up = int(np.argmax(np.abs(r[2, :])))
    if math.degrees(math.acos(min(1.0, abs(float(r[2, up]))))) > UPRIGHT_TOL_DEG:
        return None
    side = r[:, (up + 1) % 3]
    return math.atan2(float(side[1]), float(side[0]))


def usual_branch(q: FloatArray, params: model.ArmParameters = model.IRB2000) -> bool:
    """Whether joints ``q`` (rad) lie on the arm's usual branch: the wrist bent to the
    same side as at home (J5 of the same sign), J4 within a half-turn of home."""
    home = params.home
    return bool(q[4] * home[4] > 0 and abs(q[3] - home[3]) < math.pi / 2)


def ik_nearest_home(
    target: FloatArray, params: model.ArmParameters = model.IRB2000
) -> FloatArray | None:
    """The inverse kinematics of ``target`` (TCP pose, 4×4, world) on the usual branch
    nearest the home joints (rad), or ``None`` when no such solution is within the limits.

    Solved from a few starting points (home, and home turned about J1 towards the target)
    and the solution nearest home kept.
    """
    home = params.home
    x, y = float(target[0, 3]), float(target[1, 3])
    turned = home.copy()
    turned[0] = math.atan2(y, x)
    turned[5] = home[5] + turned[0]  # keep the tool's yaw roughly where home has it
    found: list[FloatArray] = []
    for q0 in (home, turned):
        try:
            q = model.inverse_kinematics(target, q0, params)
        except ValueError:
            continue
        if usual_branch(q, params):
            found.append(q)
    if not found:
        return None
    return min(found, key=lambda q: float(np.linalg.norm(q - home)))


def facing_yaw(
    yaw: float,
    centre: FloatArray,
    eyes: Sequence[FloatArray] = (),
    params: model.ArmParameters = model.IRB2000,
) -> float | None:
    """Of ``yaw + k·90°`` (rad), the gripper's yaw for a grasp at ``centre`` (m): the one
    nearest the yaw at home among those whose marker normal (the tool's x axis) lies within
    :data:`MARKER_FACING_DEG` of the direction to every camera at ``eyes`` (m, world);
    ``None`` when none does. Without cameras, the one nearest home."""
    home = home_yaw(params)
    best = nearest_symmetric_yaw(yaw, home)
    if not eyes:
        return best
    limit = math.cos(math.radians(MARKER_FACING_DEG))
    fits = []
    for k in range(4):
        cand = best + k * math.pi / 2
        normal = np.array([math.cos(cand), math.sin(cand), 0.0])
        if all(
            float(normal @ (np.asarray(e, dtype=float) - centre))
            >= limit * float(np.linalg.norm(np.asarray(e, dtype=float) - centre))
            for e in eyes
        ):
            fits.append(cand)
    if not fits:
        return None
    return min(fits, key=lambda c: abs(math.remainder(c - home, 2 * math.pi)))


def grasp_pose(
    centre: FloatArray,
    rotation: FloatArray,
    params: model.ArmParameters = model.IRB2000,
    eyes: Sequence[FloatArray] = (),
) -> FloatArray | None:
    """The TCP pose (4×4, world) that grasps a die at ``centre`` (m) with orientation
    ``rotation`` (3×3, world), by the module's rules, for cameras at ``eyes`` (m, world);
    ``None`` when it does not stand on a face or the marker would face away from a camera
    (:func:`facing_yaw`)."""
    yaw = standing_yaw(rotation)
    if yaw is None:
        return None
    centre = np.asarray(centre, dtype=float)
    facing = facing_yaw(yaw, centre, eyes, params)
    if facing is None:
        return None
    return tool_down(centre, facing)


@lru_cache(maxsize=512)
def _cached_ik(key: tuple[float, ...]) -> tuple[float, ...] | None:
    x, y, z, yaw = key
    q = ik_nearest_home(tool_down(np.array([x, y, z]), yaw))
    return None if q is None else tuple(float(v) for v in q)


APPROACH_M: Final = 0.10
"""How far above the grasp (or place) pose the approach pose is, m: the gripper comes
straight down from there."""


def grasp_joints(
    centre: FloatArray,
    rotation: FloatArray,
    lift: float = 0.0,
    eyes: Sequence[FloatArray] = (),
) -> FloatArray | None:
    """Joint angles (rad) that grasp the die at ``centre`` (m, world) with orientation
    ``rotation`` (3×3, world) for the default arm, or stand ``lift`` m straight above that
    pose, with the marker facing the cameras at ``eyes`` (m, world); ``None`` where
    unreachable, the die does not stand on a face, or the marker would face away from a
    camera. Cached on the pose rounded to 0.1 mm and 0.01°, as a die at rest barely moves
    between two looks."""
    t = grasp_pose(centre, rotation, eyes=eyes)
    if t is None:
        return None
    t[2, 3] += lift
    yaw = math.atan2(float(t[1, 0]), float(t[0, 0]))
    key = (*(round(float(v), 4) for v in t[:3, 3]), round(yaw, 4))
    q = _cached_ik(key)
    return None if q is None else np.array(q)


def place_joints(
    top_centre: FloatArray,
    place_yaw: float,
    die_size: float,
    lift: float = 0.0,
    eyes: Sequence[FloatArray] = (),
) -> FloatArray | None:
    """Joint angles (rad) that hold a die of edge ``die_size`` (m) with its bottom resting on
    a pad whose top face is centred at ``top_centre`` (m, world), the die squared to the
    pad's yaw ``place_yaw`` (rad), or stand ``lift`` m above that; ``None`` where
    unreachable."""
    centre = np.asarray(top_centre, dtype=float) + np.array([0.0, 0.0, die_size / 2])
    return grasp_joints(centre, model.rot_z(place_yaw), lift, eyes)
