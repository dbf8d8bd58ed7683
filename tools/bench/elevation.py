"""``cell bench dice-elevation``: the dice finder against the camera's elevation.

Three dice (random yaws) and the pad lie on the table; cameras 2.6 m from them at one
elevation and three azimuths (−25°, 0°, 25°), and a reference camera at 30° beside them,
render them; :func:`cell.vision.dice.find_dice`
reads each image. Per elevation (the angle of the line of sight from the dice above the
table) it prints the detection rate (a die counts as found when a detection of its colour
lies within half its image size of its true top-face centre), the top-face centre error
(px: median and worst, against the exact projection of the face's centre), and the
elevation that :func:`cell.vision.elevation.camera_elevation` estimates from the image
alone, and how often calibration's :func:`~cell.vision.elevation.elevation_warnings` warns
about a camera (given all four cameras' dice). ``CELL_BENCH_ELEVATIONS`` (degrees,
comma-separated) overrides the sweep.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cell.vision.dice import find_dice
from cell.vision.elevation import camera_elevation, elevation_warnings
from drivers.sim import SimCell, parse_scene
from tools.bench import env_numbers

ELEVATIONS_DEG = (3.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 75.0)
AZIMUTHS_DEG = (-25.0, 0.0, 25.0)
DISTANCE_M = 2.6
LOOK_AT = (1.0, 0.0, 0.45)
DICE_XY = ((1.0, -0.15), (1.05, 0.0), (0.95, 0.15))
COLOURS = ("green", "yellow", "orange")
YAW_SEEDS = (1, 2)


def scene(elevation_deg: float, seed: int) -> dict[str, Any]:
    """Three dice at random yaws, a pad, and one camera per azimuth at ``elevation_deg``."""
    rng = np.random.default_rng(seed)
    objects: list[dict[str, Any]] = [
        {"name": f"die{i}", "kind": "dice", "color": col, "position": [x, y, 0.42],
         "yaw_deg": float(rng.uniform(-45.0, 45.0))}
        for i, ((x, y), col) in enumerate(zip(DICE_XY, COLOURS, strict=True))
    ]  # fmt: skip
    objects.append({"name": "pad", "kind": "place", "position": [0.75, 0.0, 0.40]})
    cameras = [
        {"name": f"az{i}", "distance": DISTANCE_M, "azimuth": az, "elevation": elevation_deg,
         "look_at": list(LOOK_AT), "fov_deg": 30.0, "resolution": [640, 480]}
        for i, az in enumerate(AZIMUTHS_DEG)
    ]  # fmt: skip
    # a well-placed camera beside them, as a cell has: calibration compares the cameras
    cameras.append(
        {
            "name": "ref",
            "distance": DISTANCE_M,
            "azimuth": 0.0,
            "elevation": 30.0,
            "look_at": list(LOOK_AT),
            "fov_deg": 30.0,
            "resolution": [640, 480],
        }
    )
    return {"cameras": cameras, "objects": objects}


def measure(elevation_deg: float, seeds: tuple[int, ...] = YAW_SEEDS) -> dict[str, Any]:
    """Detection rate, centre errors (px) and estimated elevations at one elevation."""
    found = total = seen = coherent = warned = views = 0
    errors: list[float] = []
    true_el: list[float] = []
    estimates: list[float] = []
    for seed in seeds:
        with SimCell(parse_scene(scene(elevation_deg, seed))) as c:
            truth = c.truth()
            seen_by: dict[str, list[Any]] = {}
            for cam in c.camera_names:
                dets = find_dice(c.render(cam))
                seen_by[cam] = [d for d in dets if d.color in COLOURS]
                if cam == "ref":
                    continue
                views += 1
                pin = c.camera_model(cam)
                est = camera_elevation(seen_by[cam])
                if est.elevation_deg is not None:
                    estimates.append(est.elevation_deg)
                seen += est.seen
                coherent += est.coherent
                for name, die in truth["dice"].items():
                    total += 1
                    centre = die["pose"][:3, 3]
                    top = centre + np.array([0.0, 0.0, die["size_m"] / 2])
                    uv = pin.project(top[None])[0]
                    size_px = pin.focal_px * die["size_m"] / float(pin.to_camera(top[None])[0, 2])
                    los = pin.pose[:3, 3] - top
                    true_el.append(math.degrees(math.atan2(los[2], math.hypot(los[0], los[1]))))
                    colour = COLOURS[int(name[3:])]
                    near = [
                        float(np.linalg.norm(np.asarray(d.center) - uv))
                        for d in dets
                        if d.color == colour
                    ]
                    if near and min(near) < size_px / 2:
                        found += 1
                        errors.append(min(near))
            warnings = elevation_warnings(seen_by)
            warned += len({w["details"]["camera"] for w in warnings} - {"ref"})
    return {
        "elevation_deg": elevation_deg,
        "true_elevation_deg": float(np.mean(true_el)),
        "detection_rate": found / total if total else 0.0,
        "centre_error_px_median": float(np.median(errors)) if errors else math.nan,
        "centre_error_px_max": float(np.max(errors)) if errors else math.nan,
        "estimated_elevation_deg": float(np.median(estimates)) if estimates else math.nan,
        "estimated_range_deg": (
            (float(np.min(estimates)), float(np.max(estimates))) if estimates else None
        ),
        "coherent_faces": coherent / seen if seen else 0.0,
        "warned": warned / views if views else 0.0,
    }


def bench_elevation(quick: bool = False) -> dict[str, Any]:
    """Print the dice finder's detection rate and centre error per camera elevation.

    ``quick``: 5°, 15° and 45° only (unless ``CELL_BENCH_ELEVATIONS`` says otherwise).
    """
    default = (5.0, 15.0, 45.0) if quick else ELEVATIONS_DEG
    elevations = tuple(env_numbers("CELL_BENCH_ELEVATIONS", "")) or default
    print(
        f"{'camera el':>9} {'at dice':>7} {'found':>6} {'centre err px':>15} "
        f"{'estimated el (range)':>22} {'coherent':>8} {'warned':>6}"
    )
    rows = []
    for el in elevations:
        r = measure(el)
        rows.append(r)
        lo, hi = r["estimated_range_deg"] or (math.nan, math.nan)
        print(
            f"{el:8.0f}° {r['true_elevation_deg']:6.1f}° {100 * r['detection_rate']:5.0f}% "
            f"{r['centre_error_px_median']:6.2f} / {r['centre_error_px_max']:5.2f}  "
            f"{r['estimated_elevation_deg']:9.1f}° ({lo:4.1f}..{hi:4.1f}) "
            f"{100 * r['coherent_faces']:7.0f}% {100 * r['warned']:5.0f}%"
        )
    print(
        "(centre error: median / worst over 3 dice × 3 azimuths × 2 yaw draws; estimated: "
        "median (range) over the views; coherent: faces that agree with their silhouette; "
        "warned: views that calibration warns about)"
    )
    return {"rows": rows}
