"""The tower demo's judge (tools.tower) on towers built in the simulator, and its command
line. The demo end to end is in test_tower_demo_e2e.py (it needs the dice_tower job)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim import SimCell, standin
from drivers.sim.config import SceneConfig
from tools.cli import build_parser
from tools.tower import judge_tower, move_error, step_ends, support


def _stack(c: SimCell, dice: list[str], offsets_m: list[float]) -> None:
    """Put ``dice`` one on another on the pad with the stand-in's joints, each shifted
    ``offset`` m along x from the one below."""
    for name, dx in zip(dice, offsets_m, strict=True):
        truth = c.truth()
        c.set_joints(np.radians(truth["dice"][name]["grasp_joints_deg"]))
        assert c.set_gripper(True).holding
        c.set_joints(np.radians(truth["dice"][name]["approach_joints_deg"]))
        base, _, _ = support(c.truth(), "pad")
        top = base[:3, 3] + np.array([dx, 0.0, 0.001])
        q = standin.place_joints(top, math.radians(standin.home_yaw()), 0.04)
        assert q is not None
        c.set_joints(q)
        err = move_error(c.truth(), "pad")  # holding: against the top of the stack
        assert err.xy_mm == pytest.approx(abs(dx) * 1e3, abs=0.5)
        assert err.z_mm == pytest.approx(1.0, abs=0.5)
        assert err.yaw_deg < 1.0
        c.set_gripper(False)
        c.set_joints(q + np.radians([0.0, -6.0, -6.0, 0.0, 0.0, 0.0]))
        c.advance_to(c.time + 1.0)


def test_a_straight_tower_stands_and_its_placements_are_measured() -> None:
    with SimCell(SceneConfig()) as c:
        _stack(c, ["dice2", "dice1", "dice3"], [0.0, 0.003, -0.002])
        verdict = judge_tower(c.truth(), "pad", 3)
        assert verdict.stands
        assert verdict.stack == ["dice2", "dice1", "dice3"]
        assert verdict.height_m == pytest.approx(0.12, abs=0.002)
        assert verdict.expected_m == pytest.approx(0.12)
        offsets = [p.offset_mm for p in verdict.placements]
        assert offsets == pytest.approx([0.0, 3.0, 2.0], abs=1.0)  # each from the one below
        assert not judge_tower(c.truth(), "pad", 4).stands  # four were asked for


def test_a_die_that_fell_off_means_the_tower_does_not_stand() -> None:
    with SimCell(SceneConfig()) as c:
        _stack(c, ["dice2", "dice1"], [0.0, 0.03])
        verdict = judge_tower(c.truth(), "pad", 2)
        assert not verdict.stands and verdict.stack == ["dice2"]
        assert verdict.height_m == pytest.approx(0.04, abs=0.002)


def test_an_empty_gripper_is_measured_against_the_die_nearest_it() -> None:
    with SimCell(SceneConfig()) as c:
        die = c.truth()["dice"]["dice3"]
        c.set_joints(np.radians(die["approach_joints_deg"]))
        err = move_error(c.truth(), "pad")
        assert err.against == "TCP at dice3"
        assert err.xy_mm < 0.5 and err.z_mm == pytest.approx(100.0, abs=0.5)
        assert err.yaw_deg < 0.1


def test_the_command_line_has_the_tower_and_the_servo_demos() -> None:
    parser = build_parser()
    args = parser.parse_args(["demo"])
    assert (args.which, args.viewer, args.keep_serving) == ("tower", False, False)
    args = parser.parse_args(["demo", "servo", "--config", "x.yaml"])
    assert (args.which, args.config) == ("servo", "x.yaml")
    args = parser.parse_args(["demo", "--viewer", "--keep-serving"])
    assert args.viewer and args.keep_serving
    with pytest.raises(SystemExit):
        parser.parse_args(["demo", "tower2"])


def test_each_step_gets_the_snapshot_of_the_next_steps_event_and_the_last_the_jobs_end() -> None:
    begun = [("approach", {"die": "dice1"}, 11), ("grasp", {}, 14), ("lift", {}, 20)]
    asked: list[int | None] = []

    def truth_at(event: int | None) -> dict[str, object]:
        asked.append(event)
        return {"at": event}

    ends = step_ends(begun, 23, truth_at)
    assert [(e.step, e.truth["at"]) for e in ends] == [
        ("approach", 14),
        ("grasp", 20),
        ("lift", 23),
    ]
    assert ends[0].details == {"die": "dice1"}
    # the stream missed the job's end: the last step reads the truth now
    assert step_ends(begun[:1], None, truth_at)[0].truth == {"at": None}
