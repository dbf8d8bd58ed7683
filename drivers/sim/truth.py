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
    yawed as the pad), size_m [x, y], thickness_m, color, grasp_joints_deg}};
    ``gripper`` {closed, opening_m, holding}; ``cameras`` {name: {K, pose}}.

    ``grasp_joints_deg`` is the operator's stand-in (:mod:`drivers.sim.standin`): 6 joint
    angles (deg) that grasp the die, or, for a place, that hold a die (the scene's first
    die's size) with its bottom on the pad; ``None`` where unreachable.
    """
    m = world.marker_pose()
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
            q_grasp = standin.grasp_joints(body_pose[:3, 3], body_pose[:3, :3])
            objects["dice"][obj.name]["grasp_joints_deg"] = _degrees(q_grasp)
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
            "grasp_joints_deg": _degrees(standin.place_joints(top[:3, 3], yaw, die)),
        }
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
