"""DiceView: each die's last unoccluded view per camera, matched across cameras."""

from __future__ import annotations

import numpy as np

from cell.core.types import DiceDetection
from cell.runtime.dice_view import DiceView, gripper_region


def _det(color: str, x: float, y: float, area: float = 200.0) -> DiceDetection:
    c = np.array([x, y])
    corners = c + np.array([[-7.0, -2.0], [7.0, -2.0], [7.0, 2.0], [-7.0, 2.0]])
    return DiceDetection(color, c, corners, area, np.array([0.0, 13.0]))


def _observe(
    view: DiceView,
    found: dict[str, list[DiceDetection]],
    marker: np.ndarray | None,
    t: float,
    holding: bool = False,
) -> None:
    region = None if marker is None else gripper_region(marker)
    for cam, dets in found.items():
        view._tracks[cam] = view._update(view._tracks[cam], dets, region, t, holding)


MARKER = np.array([[300.0, 100.0], [340.0, 100.0], [333.0, 118.0], [307.0, 118.0]])


def test_same_die_matched_across_cameras_by_colour_and_order() -> None:
    view = DiceView(["left", "right"])
    _observe(
        view,
        {
            "left": [_det("green", 100, 300), _det("green", 400, 310), _det("red", 250, 300)],
            "right": [_det("red", 200, 320), _det("green", 450, 300), _det("green", 150, 330)],
        },
        MARKER,
        0.0,
    )
    dice = view.dice()
    assert len(dice) == 3
    by_x = {d.color + str(int(d.views["left"].center[0])): d for d in dice}
    assert by_x["green100"].views["right"].center[0] == 150  # leftmost with leftmost
    assert by_x["green400"].views["right"].center[0] == 450
    assert by_x["red250"].views["right"].center[0] == 200
    labels = {d.label for d in dice}
    assert view.dice()[0].label in labels and {d.label for d in view.dice()} == labels  # stable


def test_a_hidden_die_keeps_its_last_view_and_a_taken_one_is_dropped() -> None:
    view = DiceView(["left"])
    under = _det("green", 320, 150)  # below the marker: where the fingers are
    away = _det("red", 500, 300)
    _observe(view, {"left": [under, away]}, None, 0.0)
    # the gripper comes down on the green die: it is hidden (or seen in part); red is gone
    _observe(view, {"left": [_det("green", 321, 151, area=60.0)]}, MARKER, 1.0)
    (die,) = view.dice()
    assert die.color == "green"
    assert np.allclose(die.views["left"].center, [320, 150])  # the unoccluded view
    assert die.views["left"].t == 0.0
    _observe(view, {"left": []}, MARKER, 2.0)
    assert [d.color for d in view.dice()] == ["green"]  # still hidden, still kept
    view.forget(die.label)
    assert view.dice() == []


def test_the_die_in_the_fingers_starts_no_track() -> None:
    view = DiceView(["left"])
    _observe(view, {"left": [_det("blue", 320, 150)]}, MARKER, 0.0, holding=True)
    assert view.dice() == []
