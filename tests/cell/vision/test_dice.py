"""The dice finder on synthetic dice with known top-face corners."""

from __future__ import annotations

import numpy as np
import pytest

from cell.core.errors import ConfigError
from cell.vision.dice import DiceConfig, find_dice
from cell.vision.marker import MarkerTracker
from tests.cell.vision import synth


def _corner_errors(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distance from each true corner to the nearest found one (a die's corners are alike)."""
    return np.asarray(np.linalg.norm(truth[:, None] - found[None], axis=2).min(axis=1))


def test_random_dice_are_found_with_their_colour_and_top_face() -> None:
    rng = np.random.default_rng(0)
    corner_errs, centre_errs = [], []
    for i in range(25):
        img = synth.background(seed=i)
        truth = {}
        for j, (name, color) in enumerate(synth.DICE_COLORS.items()):
            centre = (100.0 + 140.0 * j + rng.uniform(-20, 20), rng.uniform(150, 350))
            truth[name] = synth.draw_die(
                img,
                color,
                centre,
                size_px=rng.uniform(16.0, 30.0),
                yaw_deg=rng.uniform(0.0, 90.0),
                elevation_deg=rng.uniform(15.0, 40.0),
            )
        dice = find_dice(synth.finish(img, noise=2.0, seed=i))
        assert sorted(d.color for d in dice) == sorted(truth), f"image {i}"
        assert [d.center[0] for d in dice] == sorted(d.center[0] for d in dice)
        for d in dice:
            top = truth[d.color]
            corner_errs.append(_corner_errors(d.corners, top))
            centre_errs.append(float(np.linalg.norm(d.center - top.mean(axis=0))))
            assert d.area_px > 0
    # Measured: corners 0.75 px mean, centres 0.5 px mean (2.6 px worst) on 16–30 px dice.
    assert np.concatenate(corner_errs).mean() < 1.5
    assert np.mean(centre_errs) < 1.0
    assert np.max(centre_errs) < 4.0


@pytest.mark.parametrize(
    ("yaw", "elevation"),
    [(0.0, 25.0), (45.0, 25.0), (20.0, 35.0), (15.0, 90.0)],
    ids=["square-on", "corner-on", "oblique", "from-above"],
)
def test_top_face_in_each_view(yaw: float, elevation: float) -> None:
    img = synth.background(seed=5)
    top = synth.draw_die(img, synth.DICE_COLORS["green"], (320.3, 240.6), 26.0, yaw, elevation)
    dice = find_dice(synth.finish(img))
    assert [d.color for d in dice] == ["green"]
    (d,) = dice
    assert _corner_errors(d.corners, top).max() < 2.5
    assert np.linalg.norm(d.center - top.mean(axis=0)) < 1.5


def test_corners_run_clockwise_from_the_upper_left() -> None:
    img = synth.background()
    synth.draw_die(img, synth.DICE_COLORS["red"], (300.0, 200.0), 24.0, 30.0, 25.0)
    (d,) = find_dice(synth.finish(img))
    c = d.corners
    x, y = c[:, 0], c[:, 1]
    shoelace = float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
    assert shoelace > 0  # clockwise on screen, y down
    assert int(np.argmin(x + y)) == 0


def test_the_marker_is_not_a_die() -> None:
    img, _ = synth.marker_image(synth.View((320.0, 240.0), 40.0))
    det = MarkerTracker().detect(img)
    assert det is not None
    assert find_dice(img, exclude=[det]) == []


def test_grey_clutter_and_bad_input_give_no_dice() -> None:
    assert find_dice(synth.finish(synth.background(seed=1), noise=3.0)) == []
    assert find_dice(None) == []
    assert find_dice(np.zeros((10, 10), np.uint8)) == []
    assert find_dice(np.full((20, 20, 3), np.nan)) == []


def test_colour_palette_is_configurable() -> None:
    img = synth.background()
    synth.draw_die(img, synth.DICE_COLORS["green"], (300.0, 200.0), 24.0, 30.0, 25.0)
    cfg = DiceConfig(hues=(("lime", 35.0, 85.0),))
    assert [d.color for d in find_dice(synth.finish(img), cfg)] == ["lime"]


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("hues", (("red", 200.0, 10.0),)),
        ("saturation_min", 300),
        ("area_px", (50.0, 10.0)),
        ("solidity_min", 0.0),
    ],
)
def test_bad_dice_config_names_the_key(key: str, value: object) -> None:
    with pytest.raises(ConfigError) as info:
        DiceConfig(**{key: value})  # type: ignore[arg-type]
    assert info.value.details["key"].startswith(f"dice.{key}")
