"""Grasp physics (issue #12, item 6): a grasped die moves with the gripper, a released die
falls and settles under pybullet, and a die put down off-centre on another falls off the
stack, which the ground truth's ``places[...].stack`` shows."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from drivers.sim import SimCell, standin
from drivers.sim.config import SceneConfig

DIE = 0.04


def _hold(c: SimCell, name: str) -> None:
    """Grasp ``name`` at the stand-in's joints and lift it 10 cm."""
    c.set_joints(np.radians(c.truth()["dice"][name]["grasp_joints_deg"]))
    assert c.set_gripper(True).holding
    tcp = c.truth()["tool_pose"][:3, 3]
    _tool_at(c, tcp + np.array([0.0, 0.0, 0.10]))


def _tool_at(c: SimCell, position: np.ndarray) -> None:
    q = standin.ik_nearest_home(standin.tool_down(position, 0.0))
    assert q is not None
    c.set_joints(q)  # a held die follows a teleport


def _release_and_settle(c: SimCell, seconds: float = 1.5) -> None:
    c.set_gripper(False)
    c.advance_to(c.time + seconds)


def _speed(c: SimCell, name: str) -> float:
    body = c.bodies.objects[name].body
    v, w = p.getBaseVelocity(body, physicsClientId=c.physics_client)
    return float(np.linalg.norm(v) + np.linalg.norm(w) * DIE)


def test_a_released_die_falls_onto_the_pad_and_settles() -> None:
    with SimCell(SceneConfig()) as c:
        pad = c.truth()["places"]["pad"]["pose"][:3, 3]
        _hold(c, "dice1")
        _tool_at(c, pad + np.array([0.0, 0.0, DIE / 2 + 0.08]))  # 8 cm above the pad
        assert c.truth()["places"]["pad"]["stack"] == []
        c.command_gripper(False)  # the grasp lets go at once; the fingers open meanwhile
        c.advance_to(c.time + 0.05)
        assert _speed(c, "dice1") > 0.3  # falling: about 0.5 m/s after 50 ms
        c.advance_to(c.time + 1.5)
        assert _speed(c, "dice1") < 1e-3  # at rest
        pose = c.truth()["dice"]["dice1"]["pose"]
        assert pose[2, 3] == pytest.approx(pad[2] + DIE / 2, abs=1e-3)
        assert standin.standing_yaw(pose[:3, :3]) is not None  # flat on a face
        truth = c.truth()["places"]["pad"]
        assert truth["stack"] == ["dice1"] and truth["height_m"] == pytest.approx(DIE)


@pytest.mark.parametrize(("offset_m", "stands"), [(0.006, True), (0.03, False)])
def test_a_die_put_down_off_centre_falls_off_the_stack(offset_m: float, stands: bool) -> None:
    with SimCell(SceneConfig()) as c:
        pad = c.truth()["places"]["pad"]["pose"][:3, 3]
        _hold(c, "dice1")
        _tool_at(c, pad + np.array([0.0, 0.0, DIE / 2 + 0.001]))
        _release_and_settle(c, 0.5)
        below = c.truth()["dice"]["dice1"]["pose"][:3, 3]
        _tool_at(c, below + np.array([0.0, 0.0, 0.12]))  # the empty gripper clears the stack
        _hold(c, "dice2")
        _tool_at(c, below + np.array([offset_m, 0.0, DIE + 0.001]))
        assert c.truth()["places"]["pad"]["stack"] == ["dice1"]  # a held die is not stacked
        _release_and_settle(c)
        _tool_at(c, below + np.array([0.0, 0.0, 0.20]))
        c.advance_to(c.time + 0.2)
        truth = c.truth()
        top = truth["dice"]["dice2"]["pose"]
        if stands:
            assert truth["places"]["pad"]["stack"] == ["dice1", "dice2"]
            assert truth["places"]["pad"]["height_m"] == pytest.approx(2 * DIE)
            assert top[2, 3] == pytest.approx(below[2] + DIE, abs=2e-3)
        else:
            assert truth["places"]["pad"]["stack"] == ["dice1"]
            assert truth["places"]["pad"]["height_m"] == pytest.approx(DIE)
            # it tipped over the edge: lower than the top of the stack, or leaning on it
            tilt = math.degrees(math.acos(min(1.0, float(np.abs(top[2, :3]).max()))))
            assert top[2, 3] < below[2] + DIE - 0.005 or tilt > 10.0
        assert truth["dice"]["dice1"]["pose"][2, 3] == pytest.approx(below[2], abs=2e-3)


def test_a_grasped_die_moves_with_the_gripper() -> None:
    with SimCell(SceneConfig()) as c:
        c.set_joints(np.radians(c.truth()["dice"]["dice1"]["grasp_joints_deg"]))
        assert c.set_gripper(True).holding
        before = np.linalg.inv(c.truth()["tool_pose"]) @ c.truth()["dice"]["dice1"]["pose"]
        c.start_move(c.joint_state()[0] + np.radians([15.0, -10.0, -8.0, 0.0, 10.0, 30.0]), 0.6)
        while not c.move_done():
            c.step()
        after = np.linalg.inv(c.truth()["tool_pose"]) @ c.truth()["dice"]["dice1"]["pose"]
        assert np.allclose(after, before, atol=1e-3)  # rigid in the fingers
        assert c.truth()["dice"]["dice1"]["pose"][2, 3] > 0.5  # off the table
