"""Random cells inside issue 24's envelope of "a reasonable cell": ``cell scenes generate``.

The envelope (all angles in degrees, distances in metres, images 640×480):

- two cameras 40–90° apart in azimuth, each 2.5–3.3 m from the marker's home (the centre
  of the marker's dots at the home pose, :func:`drivers.sim.config.work_point`) and 2–22°
  above it, looking at it;
- a focal length that makes the marker's 12 cm long side 30–45 px long in each image;
- 25 or 30 Hz, 0.1–0.3 px of dot noise per camera, a control loop of 40–50 Hz;
- three dice of distinct colours, centres at least 16 cm apart, in x 0.75–1.15 and
  y −0.38–0.38, any yaw; the place pad in the same area, turned up to ±20°.

Every bounded quantity is drawn at one of its two edges with probability :data:`EDGE_P`
(each edge half of that), uniformly between them otherwise, so that a few hundred seeds
reach every corner of the envelope: the tuning and holdout seeds are in
:mod:`tools.scenes_seeds`. The output is a cell config (``robot``, ``cameras``,
``objects``, ``control``) in the shape of ``/work/shared/tools/random-scene``'s, which
:func:`cell.config.load_config` and :func:`drivers.sim.config.load_scene` both load.

Pure: no simulator is started (the placement checks are the scene model's own).
"""

from __future__ import annotations

import math
import random
from typing import Any, Final

import numpy as np
import yaml

from cell.core.errors import ConfigError
from drivers.sim import model
from drivers.sim.config import WorldConfig, work_point
from drivers.sim.optics import PinholeCamera, look_at_pose, orbit_position

__all__ = [
    "DICE_COLOURS",
    "EDGE_P",
    "ENVELOPE",
    "generate",
    "marker_width_px",
    "scene_yaml",
]

EDGE_P: Final = 0.3
"""The probability that a bounded quantity is drawn at one of its edges (half each)."""

ENVELOPE: Final[dict[str, tuple[float, float]]] = {
    "spread_deg": (40.0, 90.0),
    "distance_m": (2.5, 3.3),
    "elevation_deg": (2.0, 22.0),
    "marker_px": (30.0, 45.0),
    "noise_px": (0.1, 0.3),
    "loop_hz": (40.0, 50.0),
    "x_m": (0.75, 1.15),
    "y_m": (-0.38, 0.38),
    "pad_yaw_deg": (-20.0, 20.0),
}
"""Each bounded quantity's (low, high) edges; see the module docstring."""

DICE_COLOURS: Final = ("red", "green", "blue", "yellow", "orange", "purple")
"""The simulator's strongly coloured colours (:data:`drivers.sim.config.COLOURS`), those
a die can have: the marker's red and blue and the arm's orange among them."""

RESOLUTION: Final = (640, 480)
CAMERA_RATES_HZ: Final = (25, 30)
DICE_APART_M: Final = 0.16
PAD_CLEAR_M: Final = 0.09  # pad centre to die centre: the 8 cm pad clear of a 4 cm die
DIE_M: Final = 0.04
TABLE_Z: Final = 0.40
_AZIMUTH_CENTRE_DEG: Final = 15.0  # the pair's mid-azimuth within ±15° of the robot's front


def _draw(rng: random.Random, key: str) -> float:
    lo, hi = ENVELOPE[key]
    u = rng.random()
    if u < EDGE_P / 2:
        return lo
    if u < EDGE_P:
        return hi
    return rng.uniform(lo, hi)


def _trapezoid_long_side_world() -> np.ndarray:
    """The marker trapezoid's long side's two corners (2×3, world m) at the home pose."""
    layout = model.marker_layout()
    frame = model.marker_frame_in_flange_tool()
    pts = np.column_stack([layout.corners_uv[:2], np.zeros(2), np.ones(2)]) @ frame.T
    pts[:, 2] -= model.IRB2000.tool_length
    home = model.forward_kinematics(model.IRB2000.home)
    out: np.ndarray = pts[:, :3] @ home[:3, :3].T + home[:3, 3]
    return out


def marker_width_px(position: tuple[float, float, float], focal_px: float) -> float:
    """How long (px) the marker's 12 cm long side appears at the home pose, to a 640×480
    camera at ``position`` (world m) looking at the marker's home with focal ``focal_px``."""
    w, h = RESOLUTION
    pose = look_at_pose(np.array(position), np.array(work_point()))
    cam = PinholeCamera(w, h, focal_px, (w - 1) / 2.0, (h - 1) / 2.0, pose)
    uv = cam.project(_trapezoid_long_side_world())
    return float(np.linalg.norm(uv[1] - uv[0]))


def _camera(rng: random.Random, name: str, azimuth_deg: float) -> dict[str, Any]:
    target = np.array(work_point())
    distance = _draw(rng, "distance_m")
    elevation = _draw(rng, "elevation_deg")
    pos = orbit_position(target, distance, azimuth_deg, elevation)
    position = (float(pos[0]), float(pos[1]), float(pos[2]))
    # the marker's image width is proportional to the focal length
    focal = _draw(rng, "marker_px") / marker_width_px(position, 1.0)
    fov = math.degrees(2.0 * math.atan(RESOLUTION[1] / 2.0 / focal))
    return {
        "name": name,
        "source": "sim",
        "distance": round(distance, 4),
        "azimuth": round(azimuth_deg, 3),
        "elevation": round(elevation, 3),
        "fov_deg": round(fov, 3),
        "resolution": list(RESOLUTION),
        "rate_hz": rng.choice(CAMERA_RATES_HZ),
        "noise_px": round(_draw(rng, "noise_px"), 3),
    }


def _objects(rng: random.Random) -> list[dict[str, Any]]:
    """Three dice and the pad, redrawn until the scene model accepts their placement."""
    for _ in range(1000):
        colours = rng.sample(DICE_COLOURS, 3)
        xy: list[tuple[float, float]] = []
        for _ in range(200):
            p = (_draw(rng, "x_m"), _draw(rng, "y_m"))
            if all(math.dist(p, q) >= DICE_APART_M for q in xy):
                xy.append(p)
                if len(xy) == 3:
                    break
        if len(xy) < 3:
            continue
        pad = (_draw(rng, "x_m"), _draw(rng, "y_m"))
        if any(math.dist(pad, q) < PAD_CLEAR_M for q in xy):
            continue
        objects: list[dict[str, Any]] = [
            {
                "name": f"d{i + 1}",
                "kind": "dice",
                "color": colour,
                "position": [round(x, 4), round(y, 4), round(TABLE_Z + DIE_M / 2, 4)],
                "yaw_deg": round(rng.uniform(-180.0, 180.0), 2),
            }
            for i, (colour, (x, y)) in enumerate(zip(colours, xy, strict=True))
        ]
        objects.append(
            {
                "name": "pad",
                "kind": "place",
                "position": [round(pad[0], 4), round(pad[1], 4), TABLE_Z],
                "yaw_deg": round(_draw(rng, "pad_yaw_deg"), 2),
            }
        )
        try:
            WorldConfig.model_validate({"objects": objects})
        except (ValueError, ConfigError):
            continue  # inside the arm at home, say: draw again
        return objects
    raise RuntimeError("no placement of three dice and a pad found in 1000 draws")


def generate(seed: int) -> dict[str, Any]:
    """The cell config (a dict, YAML-ready) of the scene drawn with ``seed``.

    Keys: ``robot`` ({driver: sim}), ``cameras`` (two, by distance/azimuth/elevation around
    the marker's home, see :class:`drivers.sim.config.CameraConfig`), ``objects`` (dice
    ``d1``–``d3`` and the place ``pad``), ``control`` ({rate_hz}). The same seed gives the
    same scene.
    """
    rng = random.Random(seed)
    spread = _draw(rng, "spread_deg")
    centre = rng.uniform(-_AZIMUTH_CENTRE_DEG, _AZIMUTH_CENTRE_DEG)
    azimuths = [centre - spread / 2, centre + spread / 2]
    cameras = [_camera(rng, f"c{i + 1}", az) for i, az in enumerate(azimuths)]
    objects = _objects(rng)
    loop = round(_draw(rng, "loop_hz"))
    return {
        "robot": {"driver": "sim"},
        "cameras": cameras,
        "objects": objects,
        "control": {"rate_hz": loop},
    }


def scene_yaml(seed: int) -> str:
    """:func:`generate`'s scene as YAML, headed by a comment naming the seed and spread."""
    scene = generate(seed)
    a, b = (c["azimuth"] for c in scene["cameras"])
    head = (
        f"# cell scenes generate --seed {seed}: cameras {abs(b - a):.1f}° apart; "
        "a cell inside issue 24's envelope\n"
    )
    body = yaml.safe_dump(scene, sort_keys=False, default_flow_style=None, width=100)
    return head + body
