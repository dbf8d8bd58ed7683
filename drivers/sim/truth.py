"""Ground truth of the simulated cell: the exact poses a real cell never tells anyone.

The controller never reads it; the API's ``/sim/truth``, the tests and the tools do.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cell.core.types import FloatArray
from drivers.sim.bodies import DOT_LIFT, Bodies
from drivers.sim.config import COLOURS
from drivers.sim.gripper import Gripper
from drivers.sim.rendering import CameraState


def ground_truth(
    t: float,
    q: FloatArray,
    world: Bodies,
    gripper: Gripper,
    cameras: dict[str, CameraState],
) -> dict[str, Any]:
    """Ground truth of ``world`` as it stands, at time ``t`` (s) with joints ``q`` (rad).

    Keys: ``time`` (s); ``joints`` (6, rad); ``tool_pose`` (4×4, TCP in world);
    ``marker_world`` (4×3, dot centres, m, tracker order); ``marker_normal`` (3);
    ``marker_px`` {camera: 4×2 exact pinhole projections, px}; ``marker_in_view``
    {camera: bool}; ``dice`` and ``clutter`` {name: {pose 4×4, size_m, color}};
    ``gripper`` {closed, opening_m, holding}; ``cameras`` {name: {K, pose}}.
    """
    m = world.marker_pose()
    # the dots' own surface, which sits DOT_LIFT in front of the plate
    uv = world.marker.dots_uv
    dots = np.column_stack([uv, np.full(4, DOT_LIFT)]) @ m[:3, :3].T + m[:3, 3]
    objects: dict[str, dict[str, dict[str, Any]]] = {"dice": {}, "clutter": {}}
    for obj in world.objects.values():
        objects[obj.kind][obj.name] = {
            "pose": world.body_pose(obj.body),
            "size_m": obj.size[0] if obj.kind == "dice" else obj.size,
            "color": colour_name(obj.color),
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
