"""The operator's stand-in (``grasp_joints_deg`` in the ground truth) and the place's pad.

The stand-in's joints must grasp each die by the gripper's own rule (centre within 5 mm of
the TCP, square within 8°) with the marker facing every camera; a place's joints must
put a held die down onto its pad. The pad is drawn, solid, not graspable, and the dice
finder does not report it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from cell.core.errors import ConfigError
from cell.vision.dice import find_dice
from drivers.sim import SimCell, model, parse_scene, standin
from drivers.sim.config import SceneConfig

# Cameras from /work/shared/tools/random-scene --seed 3, 5 and 11 (30-90° apart, some low):
# (position, fov_deg, resolution, noise_px), all looking at the marker's home position.
RANDOM_CAMERAS: dict[int, list[tuple[list[float], float, list[int], float]]] = {
    3: [([3.72, -1.07, 1.27], 29.2, [640, 480], 0.1),
        ([4.35, 1.50, 0.75], 22.2, [800, 600], 0.21)],
    5: [([4.04, -1.56, 1.96], 27.8, [800, 600], 0.27),
        ([3.67, 2.40, 0.73], 20.5, [640, 480], 0.17)],
    11: [([4.36, -1.74, 1.14], 24.7, [800, 600], 0.14),
         ([3.68, 1.63, 1.35], 30.2, [640, 480], 0.16)],
}  # fmt: skip


def cameras(seed: int) -> list[dict[str, Any]]:
    """The random scene's cameras as scene entries."""
    return [
        {"name": f"cam{i + 1}", "position": pos, "look_at": [0.9, 0.0, 0.8], "fov_deg": fov,
         "resolution": res, "noise_px": noise}
        for i, (pos, fov, res, noise) in enumerate(RANDOM_CAMERAS[seed])
    ]  # fmt: skip


def random_world(seed: int, n_dice: int = 3) -> list[dict[str, Any]]:
    """A pad and ``n_dice`` dice at random positions and yaws that the scene accepts."""
    rng = np.random.default_rng(seed)
    pad = {"name": "pad", "kind": "place", "position": [0.75, float(rng.uniform(-0.2, 0.2)), 0.4]}
    objects: list[dict[str, Any]] = [pad]
    colours = ["green", "yellow", "orange", "red", "blue"]
    while len(objects) < n_dice + 1:
        die = {
            "name": f"die{len(objects)}",
            "kind": "dice",
            "color": colours[len(objects) - 1],
            "position": [float(rng.uniform(0.65, 1.3)), float(rng.uniform(-0.5, 0.5)), 0.42],
            "yaw_deg": float(rng.uniform(-180.0, 180.0)),
        }
        try:
            parse_scene({"objects": [*objects, die]})
        except ConfigError:
            continue  # on the pad, on another die or in the robot: draw again
        objects.append(die)
    return objects


def scenes() -> list[tuple[str, SceneConfig]]:
    out = [("default", SceneConfig())]
    for seed in RANDOM_CAMERAS:
        raw = {"cameras": cameras(seed), "objects": random_world(seed)}
        out.append((f"random-scene-{seed}", parse_scene(raw)))
    out.append(("random-scene-3-default-dice", parse_scene({"cameras": cameras(3)})))
    return out


SCENES = scenes()


@pytest.mark.parametrize(("label", "scene"), SCENES, ids=[s[0] for s in SCENES])
def test_grasp_joints_grasp_every_die_by_the_grasp_rule(label: str, scene: SceneConfig) -> None:
    with SimCell(scene) as c:
        truth = c.truth()
        assert len(truth["dice"]) >= 3 and len(truth["places"]) == 1
        for name, die in truth["dice"].items():
            q_deg = die["grasp_joints_deg"]
            assert q_deg is not None and len(q_deg) == 6, name
            q = np.radians(q_deg)
            assert standin.usual_branch(q)
            c.set_joints(q)
            t = c.truth()
            tool, centre = t["tool_pose"], die["pose"][:3, 3]
            assert np.linalg.norm(tool[:3, 3] - centre) < 1e-3  # TCP at the die's centre
            assert tool[2, 2] == pytest.approx(-1.0, abs=1e-6)  # the gripper vertical
            # the marker faces every camera, and each sees it whole
            assert all(t["marker_in_view"].values()), (name, t["marker_in_view"])
            # of the die's four yaws, the one nearest home's: within 45° of it
            yaw = math.degrees(math.atan2(tool[1, 0], tool[0, 0]))
            assert abs(yaw - math.degrees(standin.home_yaw())) <= 45.0 + 1e-6
            res = c.set_gripper(True)
            assert res.holding, (name, res.reason)
            assert c.truth()["gripper"]["holding"] == name
            c.set_gripper(False)
            c.advance_to(c.time + 0.3)
            # the approach pose: straight above, 10 cm up
            c.set_joints(np.radians(die["approach_joints_deg"]))
            above = c.truth()["tool_pose"]
            assert np.allclose(above[:3, :3], tool[:3, :3], atol=1e-4)
            assert np.allclose(above[:3, 3] - tool[:3, 3], [0.0, 0.0, 0.10], atol=2e-4)


def test_the_place_joints_put_a_held_die_down_on_the_pad() -> None:
    with SimCell(SceneConfig()) as c:
        truth = c.truth()
        pad = truth["places"]["pad"]
        assert pad["pose"][2, 3] == pytest.approx(0.405)  # the table at 0.40, a 5 mm pad
        c.set_joints(np.radians(truth["dice"]["dice2"]["grasp_joints_deg"]))
        assert c.set_gripper(True).holding
        q_place = np.radians(pad["grasp_joints_deg"])
        # lift first, then over the pad: a held die follows a teleport
        c.set_joints(c.joint_state()[0] + np.radians([0.0, -5.0, -5.0, 0.0, 0.0, 0.0]))
        c.set_joints(q_place)
        held = c.truth()["dice"]["dice2"]["pose"]
        assert held[2, 3] - 0.02 == pytest.approx(pad["pose"][2, 3], abs=1e-3)
        c.set_gripper(False)
        c.advance_to(c.time + 0.5)
        rest = c.truth()["dice"]["dice2"]["pose"]
        assert np.linalg.norm(rest[:2, 3] - pad["pose"][:2, 3]) < 0.002
        assert rest[2, 3] == pytest.approx(0.405 + 0.02, abs=0.001)  # on the pad, not in it


def test_unreachable_dice_and_places_get_null() -> None:
    # a table far in front of the robot: nothing on it is in reach
    raw = {
        "table": {"position": [2.1, 0.0], "size_m": [0.8, 1.4]},
        "objects": [
            {"name": "far", "kind": "dice", "position": [2.3, 0.0, 0.42]},
            {"name": "pad", "kind": "place", "position": [2.2, 0.3, 0.4]},
        ],
    }
    with SimCell(parse_scene(raw)) as c:
        truth = c.truth()
        assert truth["dice"]["far"]["grasp_joints_deg"] is None
        assert truth["places"]["pad"]["grasp_joints_deg"] is None


def test_a_die_lying_on_an_edge_has_no_vertical_grasp() -> None:
    tilted = model.rot_x(math.radians(30.0))
    assert standin.grasp_joints(np.array([0.9, 0.0, 0.43]), tilted) is None
    # a die turned a quarter turn about a horizontal axis still stands on a face
    on_side = model.rot_z(0.3) @ model.rot_x(math.pi / 2)
    assert standin.grasp_joints(np.array([0.9, 0.0, 0.42]), on_side) is not None


def test_nearest_symmetric_yaw_keeps_within_45_degrees() -> None:
    for yaw in np.linspace(-4.0, 4.0, 33):
        got = standin.nearest_symmetric_yaw(float(yaw), 0.2)
        assert abs(got - 0.2) <= math.pi / 4 + 1e-9
        assert math.remainder(got - float(yaw), math.pi / 2) == pytest.approx(0.0, abs=1e-9)


def test_the_marker_faces_every_camera_or_there_is_no_grasp() -> None:
    # Cameras 90° apart (±45° about +x, where the marker faces at home): a die turned 40°
    # has no grasp of its four that keeps the marker within 80° of both (each leaves it
    # 85° or more from one); turned 20°, its nearest-home grasp does.
    centre = np.array([1.0, 0.0, 0.42])
    eyes = [centre + 2.8 * np.array([math.cos(a), math.sin(a), 0.27]) for a in (-0.785, 0.785)]
    assert standin.facing_yaw(math.radians(40), centre, eyes) is None
    assert standin.grasp_joints(centre, model.rot_z(math.radians(40)), eyes=eyes) is None
    assert standin.grasp_joints(centre, model.rot_z(math.radians(40))) is not None
    got = standin.facing_yaw(math.radians(20), centre, eyes)
    assert got == pytest.approx(standin.nearest_symmetric_yaw(math.radians(20), 0.0))
    # cameras 30° apart on one side (+15°, +45°): of a die turned −40° the grasp at +50°,
    # further from home, is the one the cameras see
    side = [centre + 2.8 * np.array([math.cos(a), math.sin(a), 0.27]) for a in (0.26, 0.785)]
    assert standin.facing_yaw(math.radians(-40), centre, side) == pytest.approx(math.radians(50))


# --- the pad --------------------------------------------------------------------------


def _pad_scene(with_pad: bool, with_dice: bool = True) -> SceneConfig:
    objects: list[dict[str, Any]] = []
    if with_dice:
        objects += [o.model_dump() for o in SceneConfig().objects]
    if with_pad:
        objects.append({"name": "pad", "kind": "place", "position": [0.75, 0.0, 0.4]})
    return parse_scene({"objects": objects})


def test_the_pad_is_drawn_and_the_dice_finder_does_not_report_it() -> None:
    with SimCell(_pad_scene(True, False)) as pad_only, SimCell(_pad_scene(False, False)) as bare:
        for cam in pad_only.camera_names:
            img, empty = pad_only.render(cam), bare.render(cam)
            centre = pad_only.camera_model(cam).project(np.array([[0.75, 0.0, 0.405]]))[0]
            u, v = (round(float(x)) for x in centre)
            window = (slice(v - 3, v + 4), slice(u - 3, u + 4))
            # white pad over the wooden table: much brighter where the pad is
            assert img[window].mean() > empty[window].mean() + 40, cam
            # the finder sees the same as without the pad (the marker's blue plate, which
            # the cell excludes with the marker's detection, is all there is)
            with_pad = [(d.color, tuple(np.round(d.center))) for d in find_dice(img)]
            without = [(d.color, tuple(np.round(d.center))) for d in find_dice(empty)]
            assert with_pad == without and all(col == "blue" for col, _ in with_pad), cam
    with SimCell(SceneConfig()) as c:
        for cam in c.camera_names:
            found = [d for d in find_dice(c.render(cam)) if d.color != "blue"]
            pad_px = c.camera_model(cam).project(np.array([[0.75, 0.0, 0.405]]))[0]
            assert sorted(d.color for d in found) == ["green", "orange", "yellow"], cam
            assert all(np.linalg.norm(np.asarray(d.center) - pad_px) > 15 for d in found), cam


def test_the_pad_is_not_graspable() -> None:
    with SimCell(SceneConfig()) as c:
        top = c.truth()["places"]["pad"]["pose"][:3, 3]
        q = standin.ik_nearest_home(standin.tool_down(top + np.array([0.0, 0.0, 0.016]), 0.0))
        assert q is not None
        c.set_joints(q)
        res = c.set_gripper(True)
        assert res.closed and not res.holding
        assert res.reason == "nothing between the fingers"


def test_scene_files_add_pads_and_dice_and_refuse_bad_ones() -> None:
    scene = parse_scene(
        {
            "objects": [
                {"name": "a", "kind": "dice", "position": [1.0, 0.2, 0.42]},
                {"name": "b", "kind": "dice", "position": [1.0, -0.2, 0.42], "color": "red"},
                {"name": "base", "kind": "place", "position": [0.8, 0.0, 0.4],
                 "size_m": [0.1, 0.06], "thickness_m": 0.008, "yaw_deg": 30, "color": "grey"},
                {"name": "other", "kind": "place", "position": [1.2, 0.0, 0.4]},
            ]
        }
    )  # fmt: skip
    assert [p.name for p in scene.places] == ["base", "other"]
    assert scene.places[0].top_z == pytest.approx(0.408)
    bad = [
        ({"name": "p", "kind": "place", "position": [0.8, 0, 0.4], "color": "red"}, "pale"),
        ({"name": "p", "kind": "place", "position": [0.8, 0, 0.45]}, "above the table"),
        ({"name": "p", "kind": "place", "position": [0.9, -0.3, 0.4]}, "overlaps 'dice1'"),
        ({"name": "p", "kind": "place", "position": [1.38, 0, 0.4]}, "overhangs the table"),
    ]
    for obj, reason in bad:
        objects = [o.model_dump() for o in SceneConfig().objects] + [obj]
        with pytest.raises(ConfigError, match=reason):
            parse_scene({"objects": objects})
