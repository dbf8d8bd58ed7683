"""``cell bench dice-scenes``: the dice finder on generated cells (:mod:`tools.scenes`).

Each scene is rendered at the home pose; every camera's image goes through the marker
tracker and :func:`cell.vision.dice.find_dice` (the marker's plate excluded by its
detection), as the runtime's :class:`~cell.runtime.dice_view.DiceView` does. A die counts
as found in a camera when a detection of its colour lies within half its image size of
the exact projection of its top-face centre. Its yaw error is how far the detection's top
face, read by :func:`tasks.primitives.face_yaw` with its vertical edge (where
:func:`tasks.primitives.plausible_edge` keeps it, as the die's turn does), turns from the
exact projection of the die's top face read the same way (modulo 90°): the error the
finder's corners put into the die's yaw, in the camera's own frame.

``CELL_BENCH_SCENES`` (a count) shortens the default run over the tuning seeds.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from cell.core.types import DiceDetection
from cell.vision.dice import DiceConfig, find_dice
from cell.vision.marker import MarkerTracker
from drivers.sim import SimCell, parse_scene
from drivers.sim.optics import PinholeCamera
from tasks.primitives import face_yaw, plausible_edge
from tools.scenes import generate
from tools.scenes_seeds import TUNE_SEEDS

__all__ = ["bench_dice_scenes", "die_errors", "in_view", "measure"]

# the finder's name of a hue range where the simulator names the colour otherwise
_SIM_NAME = {"magenta": "purple"}


def _top_face(die: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """A die's top-face corners and the corners under them (4×3 each, world m)."""
    pose = np.asarray(die["pose"], dtype=float)
    h = float(die["size_m"]) / 2
    sq = np.array([[-h, -h, h], [h, -h, h], [h, h, h], [-h, h, h]])
    top = sq @ pose[:3, :3].T + pose[:3, 3]
    bottom = top - pose[:3, :3] @ np.array([0.0, 0.0, 2 * h])
    return top, bottom


def in_view(pin: PinholeCamera, die: dict[str, Any], margin: float = 1.0) -> bool:
    """Whether the whole die (its 8 corners) projects inside the camera's image."""
    top, bottom = _top_face(die)
    return bool(pin.contains(pin.project(np.vstack([top, bottom])), margin=margin))


def die_errors(
    pin: PinholeCamera, die: dict[str, Any], dets: Sequence[DiceDetection]
) -> tuple[float, float] | None:
    """(centre error px, yaw error deg) of the detection that is ``die`` (a truth entry),
    or None when no detection of its colour lies within half its image size."""
    top, bottom = _top_face(die)
    uv = pin.project(top)
    ub = pin.project(bottom)
    centre = uv.mean(axis=0)
    size_px = pin.focal_px * float(die["size_m"]) / float(pin.to_camera(top.mean(0)[None])[0, 2])
    near = [
        (float(np.linalg.norm(np.asarray(d.center) - centre)), d)
        for d in dets
        if _SIM_NAME.get(d.color, d.color) == die["color"]
    ]
    if not near:
        return None
    gap, best = min(near, key=lambda g: g[0])
    if gap >= size_px / 2:
        return None
    k = int(np.argmax(uv[:, 1]))
    want = face_yaw(uv, ub[k] - uv[k])
    optics = (pin.focal_px, np.array([pin.cx, pin.cy]))
    edge = plausible_edge(best.edge, np.asarray(best.center), optics)
    got = face_yaw(np.asarray(best.corners), edge)
    return gap, abs(math.degrees(math.remainder(got - want, math.pi / 2)))


def measure(seeds: Sequence[int], config: DiceConfig | None = None) -> dict[str, Any]:
    """Found rate (die-camera views) and the centre and yaw errors over ``seeds``' scenes;
    ``misses`` lists (seed, camera, die, colour) of every die not found, ``outside`` (seed,
    camera, die) of every die not wholly inside a camera's image (left out of the rate);
    ``extra`` counts the detections that are no die's."""
    views = found = 0
    centre_err: list[float] = []
    yaw_err: list[float] = []
    misses: list[tuple[int, str, str, str]] = []
    worst: list[tuple[float, int, str, str]] = []
    outside: list[tuple[int, str, str]] = []
    extra = 0
    for seed in seeds:
        with SimCell(parse_scene(generate(seed))) as cell:
            truth = cell.truth()
            for cam in cell.camera_names:
                image = cell.render(cam)
                marker = MarkerTracker().detect(image)
                dets = find_dice(image, config, exclude=[] if marker is None else [marker])
                pin = cell.camera_model(cam)
                # a detection that is no die's (within half a die of one of its colour)
                extra += sum(
                    not any(die_errors(pin, die, [d]) for die in truth["dice"].values())
                    for d in dets
                )
                for name, die in truth["dice"].items():
                    if not in_view(pin, die):
                        outside.append((seed, cam, name))
                        continue  # not (wholly) in this camera's image at home
                    views += 1
                    got = die_errors(pin, die, dets)
                    if got is None:
                        misses.append((seed, cam, name, str(die["color"])))
                        continue
                    found += 1
                    centre_err.append(got[0])
                    yaw_err.append(got[1])
                    worst.append((got[1], seed, cam, name))
    worst.sort(reverse=True)
    return {
        "scenes": len(seeds),
        "views": views,
        "found_rate": found / views if views else 0.0,
        "centre_px_median": float(np.median(centre_err)) if centre_err else math.nan,
        "centre_px_max": float(np.max(centre_err)) if centre_err else math.nan,
        "yaw_deg_median": float(np.median(yaw_err)) if yaw_err else math.nan,
        "yaw_deg_max": float(np.max(yaw_err)) if yaw_err else math.nan,
        "misses": misses,
        "outside": outside,
        "extra": extra,
        "worst_yaw": worst[:5],
    }


def bench_dice_scenes(quick: bool = False) -> dict[str, Any]:
    """The dice finder over the tuning seeds (5 in the quick run); prints the figures."""
    n = int(os.environ.get("CELL_BENCH_SCENES", "5" if quick else str(len(TUNE_SEEDS))))
    res = measure(TUNE_SEEDS[:n])
    print(
        f"dice finder on {res['scenes']} generated scenes ({res['views']} die-camera views): "
        f"found {100 * res['found_rate']:.1f} %"
    )
    print(
        f"  top-face centre error px: median {res['centre_px_median']:.2f}, "
        f"max {res['centre_px_max']:.2f}"
    )
    print(f"  yaw error deg: median {res['yaw_deg_median']:.2f}, max {res['yaw_deg_max']:.2f}")
    print(f"  detections that are no die's: {res['extra']}")
    for seed, cam, die, colour in res["misses"]:
        print(f"  not found: seed {seed}, camera {cam}, {die} ({colour})")
    return res
