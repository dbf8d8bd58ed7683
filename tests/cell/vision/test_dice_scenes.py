"""The dice finder on generated cells (tools/scenes.py): every die wholly in a camera's
image at home is found, its top face's yaw within tolerance of the simulator's truth.

Rendered, so marked slow: 6 tuning scenes, two cameras each (~12 s here)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tools.bench.dice_scenes import die_errors, in_view, measure
from tools.scenes import generate
from tools.scenes_seeds import TUNE_SEEDS

# Tuning scenes with a camera 2° above the marker (dice seen at ~8-10°), cameras 40° and
# 90° apart, and red, blue, orange and purple dice among them.
SEEDS = (1003, 1006, 1008, 1010, 1013, 1016)
# Per camera, the face's yaw from the finder's corners against the exact projection's:
# 1.5° median and 6.5° worst over the 20 tuning scenes (113 views), pixel steps on dice
# 10-20 px wide; the two cameras' mean (die_turn) halves the spread.
YAW_MAX_DEG = 9.0
YAW_MEDIAN_DEG = 3.0


def test_the_seeds_cover_the_hard_cases() -> None:
    scenes = [generate(s) for s in SEEDS]
    assert set(SEEDS) <= set(TUNE_SEEDS)
    elevations = [c["elevation"] for sc in scenes for c in sc["cameras"]]
    assert min(elevations) == pytest.approx(2.0)
    colours = {o["color"] for sc in scenes for o in sc["objects"] if o["kind"] == "dice"}
    assert {"red", "blue", "orange", "purple"} <= colours


@pytest.mark.slow
def test_every_die_in_view_is_found_with_its_yaw() -> None:
    res = measure(SEEDS)
    assert res["views"] >= 30
    assert res["misses"] == [], res["misses"]
    assert res["yaw_deg_max"] < YAW_MAX_DEG, res["worst_yaw"]
    assert res["yaw_deg_median"] < YAW_MEDIAN_DEG
    assert res["centre_px_max"] < 3.0


def test_die_errors_match_by_colour_and_distance() -> None:
    from cell.core.types import DiceDetection
    from drivers.sim.optics import PinholeCamera, look_at_pose

    cam = PinholeCamera(
        640, 480, 900.0, 319.5, 239.5, look_at_pose(np.array([3.5, 0.0, 1.2]), np.zeros(3))
    )
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 0.02]
    die = {"pose": pose, "size_m": 0.04, "color": "purple"}
    assert in_view(cam, die)
    top = np.array(
        [[-0.02, -0.02, 0.04], [0.02, -0.02, 0.04], [0.02, 0.02, 0.04], [-0.02, 0.02, 0.04]]
    )
    uv = cam.project(top)
    bottom = cam.project(top - [0.0, 0.0, 0.04])
    k = int(np.argmax(uv[:, 1]))
    exact = DiceDetection("magenta", uv.mean(0), uv, 100.0, bottom[k] - uv[k])
    got = die_errors(cam, die, [exact])
    assert got is not None and got[0] < 1e-9 and got[1] < 1e-9
    assert die_errors(cam, die, [DiceDetection("red", uv.mean(0), uv, 100.0)]) is None
    far = DiceDetection("magenta", uv.mean(0) + 30.0, uv + 30.0, 100.0)
    assert die_errors(cam, die, [far]) is None
    turned = (
        uv.mean(0)
        + (uv - uv.mean(0))
        @ np.array([[math.cos(0.1), -math.sin(0.1)], [math.sin(0.1), math.cos(0.1)]]).T
    )
    got = die_errors(cam, die, [DiceDetection("magenta", uv.mean(0), turned, 100.0)])
    assert got is not None and got[1] > 1.0
