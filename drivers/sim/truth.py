"""Ground truth of the simulated cell: the exact poses a real cell never tells anyone.

The controller never reads it; the API's ``/sim/truth``, the tests and the tools do.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from cell.core.types import FloatArray
from drivers.sim import standin
from drivers.sim.bodies import DOT_LIFT, Bodies
from drivers.sim.config import COLOURS, PlaceConfig
from drivers.sim.gripper import Gripper
from drivers.sim.rendering import CameraState

DEFAULT_DIE_M = 0.04
"""The die a place's stand-in pose holds when the scene has no die, m."""


def ground_truth(
    t: float,
    q: FloatArray,
    world: Bodies,
    gripper: Gripper,
    cameras: dict[str, CameraState],
    places: Sequence[PlaceConfig] = (),
) -> dict[str, Any]:
    """Ground truth of ``world`` as it stands, at time ``t`` (s) with joints ``q`` (rad).

    Keys: ``time`` (s); ``joints`` (6, rad); ``tool_pose`` (4×4, TCP in world);
    ``marker_world`` (4×3, dot centres, m, tracker order); ``marker_normal`` (3);
    ``marker_px`` {camera: 4×2 exact pinhole projections, px}; ``marker_in_view``
    {camera: bool}; ``dice`` and ``clutter`` {name: {pose 4×4, size_m, color}}, each die
    with ``grasp_joints_deg`` too; ``places`` {name: {pose 4×4 (the pad's top-face centre,
    yawed as the pad), size_m [x, y], thickness_m, color, grasp_joints_deg, stack (the
    dice standing on it one on another, bottom up: :func:`stack_on`), height_m (the
    stack's height above the pad)}};
    ``gripper`` {closed, opening_m, holding}; ``cameras`` {name: {K, pose}}.

    ``grasp_joints_deg`` is the operator's stand-in (:mod:`drivers.sim.standin`): 6 joint
    angles (deg) that grasp the die, or, for a place, that hold a die (the scene's first
    die's size) with its bottom on the pad; ``None`` where unreachable.
    ``approach_joints_deg``: the same pose 10 cm higher, where the gripper comes down from.
    """
    m = world.marker_pose()
    eyes = [c.pinhole.pose[:3, 3] for c in cameras.values()]  # the stand-in's marker rule
    # the dots' own surface, which sits DOT_LIFT in front of the plate
    uv = world.marker.dots_uv
    dots = np.column_stack([uv, np.full(4, DOT_LIFT)]) @ m[:3, :3].T + m[:3, 3]
    objects: dict[str, dict[str, dict[str, Any]]] = {"dice": {}, "clutter": {}}
    for obj in world.objects.values():
        body_pose = world.body_pose(obj.body)
        objects[obj.kind][obj.name] = {
            "pose": body_pose,
            "size_m": obj.size[0] if obj.kind == "dice" else obj.size,
            "color": colour_name(obj.color),
        }
        if obj.kind == "dice":
            q_grasp = standin.grasp_joints(body_pose[:3, 3], body_pose[:3, :3], eyes=eyes)
            q_above = standin.grasp_joints(
                body_pose[:3, 3], body_pose[:3, :3], lift=standin.APPROACH_M, eyes=eyes
            )
            objects["dice"][obj.name]["grasp_joints_deg"] = _degrees(q_grasp)
            objects["dice"][obj.name]["approach_joints_deg"] = _degrees(q_above)
    die = next((o.size[0] for o in world.objects.values() if o.kind == "dice"), DEFAULT_DIE_M)
    pads: dict[str, dict[str, Any]] = {}
    for place in places:
        top = world.body_pose(world.static.pads[place.name])
        top[:3, 3] += top[:3, 2] * (place.thickness_m / 2)
        yaw = math.atan2(float(top[1, 0]), float(top[0, 0]))
        pads[place.name] = {
            "pose": top,
            "size_m": list(place.size_m),
            "thickness_m": place.thickness_m,
            "color": colour_name(place.color),
            "grasp_joints_deg": _degrees(standin.place_joints(top[:3, 3], yaw, die, eyes=eyes)),
            "approach_joints_deg": _degrees(
                standin.place_joints(top[:3, 3], yaw, die, lift=standin.APPROACH_M, eyes=eyes)
            ),
        }
        held = gripper.held.name if gripper.held else None
        resting = {n: d for n, d in objects["dice"].items() if n != held}
        stack = stack_on(top, place.size_m, resting)
        pads[place.name]["stack"] = stack
        pads[place.name]["height_m"] = sum(float(resting[n]["size_m"]) for n in stack)
    px = {name: c.pinhole.project(dots) for name, c in cameras.items()}
    return {
        "time": t,
        "joints": q,
        "tool_pose": world.link_pose("tcp"),
        "marker_world": dots,
        "marker_normal": m[:3, 2].copy(),
        "marker_px": px,
        "marker_in_view": {
            name: bool(
                c.pinhole.contains(px[name])
                and (c.pinhole.to_camera(dots)[:, 2] > 0).all()
                and float(m[:3, 2] @ (c.pinhole.pose[:3, 3] - m[:3, 3])) > 0
            )
            for name, c in cameras.items()
        },
        "dice": objects["dice"],
        "clutter": objects["clutter"],
        "places": pads,
        "gripper": {
            "closed": gripper.closed,
            "opening_m": 2 * gripper.position,
            "holding": gripper.held.name if gripper.held else None,
        },
        "cameras": {
            n: {"K": c.pinhole.intrinsic_matrix, "pose": c.pinhole.pose.copy()}
            for n, c in cameras.items()
        },
    }


def colour_name(rgb: tuple[float, float, float]) -> str | tuple[float, float, float]:
    """The scene's name for a colour (``red``...), or the RGB triple when it has none."""
    for name, c in COLOURS.items():
        if np.allclose(c, rgb):
            return name
    return rgb


def _degrees(q: FloatArray | None) -> list[float] | None:
    return None if q is None else [math.degrees(float(v)) for v in q]


STACK_TOL_M = 0.003
"""How far (m) a die's bottom may sit from the face below it and still stand on it."""


def stack_on(
    top: FloatArray, pad_size: Sequence[float], dice: dict[str, dict[str, Any]]
) -> list[str]:
    """The dice standing in a column on a pad, bottom up: a tower, as the truth sees it.

    The first stands on the pad (upright, its bottom on the pad's top face ``top``, 4×4
    world, within :data:`STACK_TOL_M`, its centre over the pad of extents ``pad_size``
    [x, y] m); each next one stands upright on the one below, its bottom on that one's top
    and its centre over that one's top face. ``dice``: name -> {pose 4×4, size_m}. A die
    that fell off, or leans, ends the column.
    """
    column: list[str] = []
    inv = np.linalg.inv(top)
    below_z = float(top[2, 3])
    below_xy = np.zeros(2)  # the support's centre, in the pad's frame
    half: tuple[float, float] = (pad_size[0] / 2, pad_size[1] / 2)
    while True:
        nxt = None
        for name, die in dice.items():
            if name in column or standin.standing_yaw(die["pose"][:3, :3]) is None:
                continue
            size = float(die["size_m"])
            local = inv @ die["pose"][:, 3]
            off = local[:2] - below_xy
            on = abs(float(die["pose"][2, 3]) - size / 2 - below_z) < STACK_TOL_M
            if on and abs(off[0]) <= half[0] and abs(off[1]) <= half[1]:
                nxt = (name, size, local[:2])
                break
        if nxt is None:
            return column
        name, size, below_xy = nxt
        column.append(name)
        below_z += size
        half = (size / 2, size / 2)
