"""The marker tracker on synthetic images with exact ground truth (tests/cell/synth.py)."""

from __future__ import annotations

import math
from types import ModuleType

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cell.core.errors import ConfigError
from cell.vision import dice, marker
from cell.vision import filter as vfilter
from cell.vision.image import ImageError, check_image
from cell.vision.marker import MARKER_DOTS_MM, MarkerTracker, TrackerConfig, order_dots
from tests.cell.vision import synth
from tests.public_names import assert_public_names


def _errors(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.asarray(np.linalg.norm(points - truth, axis=1))


def _random_view(rng: np.random.Generator, shape: tuple[int, int] = (480, 640)) -> synth.View:
    h, w = shape
    scale = w / 640.0
    return synth.View(
        center=(rng.uniform(0.15, 0.85) * w, rng.uniform(0.2, 0.8) * h),
        width_px=rng.uniform(45.0, 75.0) * scale,
        rotation_deg=rng.uniform(-60.0, 60.0),
        tilt_deg=rng.uniform(0.0, 50.0),
        tilt_axis_deg=rng.uniform(0.0, 180.0),
    )


# --- accuracy ----------------------------------------------------------------------------


@pytest.mark.parametrize("noise", [0.0, 4.0])
def test_random_views_are_found_with_subpixel_accuracy(noise: float) -> None:
    # Rotated ±60°, tilted up to 50°, brightness ±40 %, sub-pixel placement, textured table.
    rng = np.random.default_rng(7)
    errs = []
    for i in range(60):
        view = _random_view(rng)
        brightness = rng.uniform(0.6, 1.4)
        img, truth = synth.marker_image(view, brightness=brightness, noise=noise, seed=i)
        det = MarkerTracker().detect(img)
        assert det is not None, f"view {view}, brightness {brightness:.2f}"
        errs.append(_errors(det.points, truth))
    e = np.concatenate(errs)
    # Measured: mean 0.010 / max 0.07 px noise-free; mean 0.015 / max 0.07 with σ = 4.
    assert e.mean() < 0.05
    assert e.max() < 0.25


def test_small_frames_are_found_with_subpixel_accuracy() -> None:
    rng = np.random.default_rng(11)
    errs = []
    for i in range(30):
        view = _random_view(rng, shape=(240, 320))
        img, truth = synth.marker_image(view, shape=(240, 320), seed=i)
        det = MarkerTracker().detect(img)
        assert det is not None, f"view {view}"
        errs.append(_errors(det.points, truth))
    e = np.concatenate(errs)
    # Dots 2.7–4.4 px across, a pixel or two from the plate's edge: measured mean 0.05 px,
    # max 0.37 px.
    assert e.mean() < 0.1
    assert e.max() < 0.5


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cx=st.floats(150.0, 490.0),
    cy=st.floats(120.0, 360.0),
    width=st.floats(48.0, 80.0),
    rotation=st.floats(-60.0, 60.0),
    tilt=st.floats(0.0, 50.0),
    axis=st.floats(0.0, 180.0),
    brightness=st.floats(0.6, 1.4),
)
def test_any_view_in_range_is_found_in_order(
    cx: float,
    cy: float,
    width: float,
    rotation: float,
    tilt: float,
    axis: float,
    brightness: float,
) -> None:
    view = synth.View((cx, cy), width, rotation, tilt, axis)
    img, truth = synth.marker_image(view, brightness=brightness)
    tracker = MarkerTracker()
    det = tracker.detect(img)
    assert det is not None, tracker.last_failure
    assert _errors(det.points, truth).max() < 0.25


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cx=st.floats(-40.0, 680.0),
    cy=st.floats(-40.0, 520.0),
    width=st.floats(20.0, 300.0),
    rotation=st.floats(-180.0, 180.0),
    tilt=st.floats(0.0, 60.0),
    axis=st.floats(0.0, 180.0),
)
def test_a_detection_is_never_wrong_even_at_the_image_edge(
    cx: float, cy: float, width: float, rotation: float, tilt: float, axis: float
) -> None:
    # Partly outside the image, huge, tiny or upside down: found or not, never misplaced.
    img, truth = synth.marker_image(synth.View((cx, cy), width, rotation, tilt, axis))
    det = MarkerTracker().detect(img)
    if det is not None:
        assert _errors(det.points, truth).max() < 1.0


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), h=st.integers(8, 120), w=st.integers(8, 160))
def test_random_pixels_give_no_detection(seed: int, h: int, w: int) -> None:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    assert MarkerTracker().detect(img) is None


@pytest.mark.parametrize("brightness", [0.6, 1.0, 1.4])
def test_brightness_does_not_move_the_points(brightness: float) -> None:
    view = synth.View((301.3, 244.6), 56.0, 25.0, 30.0, 40.0)
    img, truth = synth.marker_image(view, brightness=brightness)
    det = MarkerTracker().detect(img)
    assert det is not None
    assert _errors(det.points, truth).max() < 0.05


def test_quality_figures() -> None:
    img, truth = synth.marker_image(synth.View((320.4, 240.2), 60.0, 10.0))
    det = MarkerTracker().detect(img)
    assert det is not None
    assert det.points.shape == (4, 2)
    assert det.blob_areas.shape == (4,)
    # 14 mm dots on a 120 mm wide marker drawn 60 px wide: radius 3.5 px, area ≈ 38 px².
    assert np.all(np.abs(det.blob_areas - math.pi * 3.5**2) < 10.0)
    assert 0.0 <= det.polygon_fit_px < 3.0
    assert det.affine_rms_px < 0.1
    assert _errors(det.points, truth).max() < 0.1


# --- order -------------------------------------------------------------------------------


def test_order_is_the_contract_for_an_upright_marker() -> None:
    img, truth = synth.marker_image(synth.View((320.0, 240.0), 56.0))
    det = MarkerTracker().detect(img)
    assert det is not None
    ul, ur, lr, ll = det.points
    assert ul[0] < ur[0] and ll[0] < lr[0]  # left before right
    assert ul[1] < ll[1] and ur[1] < lr[1]  # top above bottom
    assert ur[0] - ul[0] > lr[0] - ll[0]  # the long side is on top
    assert _errors(det.points, truth).max() < 0.1


def test_order_follows_the_marker_through_a_full_turn() -> None:
    # The order is the marker's: turning the tool by 360° in 10° steps never swaps it, with
    # ROI tracking and continuity in play.
    tracker = MarkerTracker()
    for step, angle in enumerate(range(0, 361, 10)):
        view = synth.View((320.0 + step, 240.0 - 0.5 * step), 58.0, float(angle), 20.0, 30.0)
        img, truth = synth.marker_image(view, seed=step)
        det = tracker.detect(img)
        assert det is not None, f"angle {angle}: {tracker.last_failure}"
        assert _errors(det.points, truth).max() < 0.2, f"angle {angle}"
    assert tracker.stats.roi_detections >= 30


_LAYOUT = np.asarray(MARKER_DOTS_MM)


@settings(max_examples=200, deadline=None)
@given(
    angle=st.floats(-math.pi, math.pi),
    log_scale=st.floats(math.log(0.3), math.log(1.5)),
    squash=st.floats(0.45, 1.0),
    shear=st.floats(-0.4, 0.4),
    perm=st.permutations(range(4)),
)
def test_order_dots_undoes_any_affine_view_and_any_input_order(
    angle: float, log_scale: float, squash: float, shear: float, perm: list[int]
) -> None:
    c, s = math.cos(angle), math.sin(angle)
    lin = (
        math.exp(log_scale) * np.array([[c, -s], [s, c]]) @ np.array([[1.0, shear], [0.0, squash]])
    )
    truth = _LAYOUT @ lin.T + [320.0, 240.0]
    order = order_dots(truth[perm])
    assert order.points is not None, order.reason
    assert np.allclose(order.points, truth)
    assert order.index is not None
    assert np.allclose(truth[perm][order.index], truth)
    assert not order.by_continuity
    assert order.rms_px < 1e-9


def test_order_dots_rejects_shapes_that_are_not_the_marker() -> None:
    square = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 40.0], [0.0, 40.0]])
    assert order_dots(square).points is None
    dart = np.array([[0.0, 0.0], [40.0, 0.0], [10.0, 10.0], [0.0, 40.0]])
    assert "convex" in order_dots(dart).reason


def test_order_dots_falls_back_to_continuity_when_geometry_is_ambiguous() -> None:
    truth = _LAYOUT * 0.4 + [300.0, 200.0]
    shuffled = truth[[2, 0, 3, 1]]
    # A gap no rotation can clear makes the geometry undecided.
    assert order_dots(shuffled, order_gap=0.45).points is None
    near = order_dots(shuffled, order_gap=0.45, previous=truth + np.array([1.5, -1.0]))
    assert near.points is not None and near.by_continuity
    assert np.allclose(near.points, truth)
    far = order_dots(shuffled, order_gap=0.45, previous=truth + np.array([40.0, 0.0]))
    assert far.points is None and "too far" in far.reason


# --- region of interest --------------------------------------------------------------------


def test_roi_tracking_follows_a_moving_marker_and_falls_back_when_lost() -> None:
    tracker = MarkerTracker()
    for step in range(10):
        view = synth.View((200.0 + 9.3 * step, 200.0 + 4.1 * step), 56.0, 3.0 * step)
        img, truth = synth.marker_image(view, seed=step)
        det = tracker.detect(img)
        assert det is not None
        assert _errors(det.points, truth).max() < 0.1
    assert tracker.stats.roi_detections == 9
    assert tracker.stats.full_searches == 1
    # A jump across the image: the ROI misses, the full-frame search finds it.
    img, truth = synth.marker_image(synth.View((540.0, 380.0), 56.0))
    det = tracker.detect(img)
    assert det is not None and _errors(det.points, truth).max() < 0.1
    assert tracker.stats.full_searches == 2
    # No marker: None, and the next frame searches the full frame.
    assert tracker.detect(synth.finish(synth.background())) is None
    assert tracker.last_failure
    img, truth = synth.marker_image(synth.View((120.0, 100.0), 56.0))
    assert tracker.detect(img) is not None
    assert tracker.stats.full_searches == 4


def test_roi_off_always_searches_the_full_frame() -> None:
    tracker = MarkerTracker(TrackerConfig(roi_tracking=False))
    img, _ = synth.marker_image()
    for _ in range(3):
        assert tracker.detect(img) is not None
    assert tracker.stats.full_searches == 3 and tracker.stats.roi_detections == 0


# --- no false detections -------------------------------------------------------------------


def _clutter_image(kind: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = synth.background(seed=seed)
    for _ in range(6):
        c = (rng.uniform(60, 580), rng.uniform(60, 420))
        w = rng.uniform(30, 90)
        h = rng.uniform(20, 60)
        quad = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2 + c
        synth.draw_quad(img, quad, synth.BLUE)
        if kind == "dots":
            # A blue rectangle with the wrong number of red dots, or a square layout of four.
            n = int(rng.choice([1, 2, 3, 5, 6]))
            for j in range(n):
                synth.draw_disc(img, (c[0] + (j - n / 2) * 7.0, c[1]), 2.8, synth.RED)
        elif kind == "square":
            for dx, dy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                synth.draw_disc(img, (c[0] + dx * w / 3, c[1] + dy * h / 3), 3.0, synth.RED)
    for _ in range(6):
        synth.draw_disc(
            img, (rng.uniform(20, 620), rng.uniform(20, 460)), rng.uniform(3, 25), synth.RED
        )
    return synth.finish(img, brightness=rng.uniform(0.6, 1.4), noise=2.0, seed=seed)


@pytest.mark.parametrize("kind", ["plain", "dots", "square"])
def test_clutter_without_the_marker_gives_no_detection(kind: str) -> None:
    tracker = MarkerTracker()
    for seed in range(12):
        assert tracker.detect(_clutter_image(kind, seed)) is None, f"seed {seed}"


def test_marker_with_a_hidden_dot_gives_no_detection() -> None:
    img = synth.background()
    synth.draw_marker(img, synth.View((320.0, 240.0), 56.0), dots=3)
    tracker = MarkerTracker()
    assert tracker.detect(synth.finish(img)) is None
    assert "3 red dots" in (tracker.last_failure or "")


def test_marker_among_clutter_is_still_found() -> None:
    img = synth.background(seed=3)
    synth.draw_quad(img, np.array([[40, 40], [140, 40], [140, 100], [40, 100]]), synth.BLUE)
    synth.draw_disc(img, (500.0, 100.0), 20.0, synth.RED)
    synth.draw_disc(img, (90.0, 70.0), 3.0, synth.RED)
    truth = synth.draw_marker(img, synth.View((330.2, 260.7), 56.0, -35.0, 25.0, 80.0))
    det = MarkerTracker().detect(synth.finish(img, noise=2.0))
    assert det is not None
    assert _errors(det.points, truth).max() < 0.15


# --- bad input -----------------------------------------------------------------------------

_BAD_INPUTS = {
    "None": None,
    "list": [[1, 2, 3]],
    "empty": np.zeros((0, 0, 3), np.uint8),
    "grey": np.zeros((48, 64), np.uint8),
    "bgra": np.zeros((48, 64, 4), np.uint8),
    "float": np.zeros((48, 64, 3), np.float32),
    "nan": np.full((48, 64, 3), np.nan),
    "uint16": np.zeros((48, 64, 3), np.uint16),
    "tiny": np.zeros((4, 4, 3), np.uint8),
}


@pytest.mark.parametrize("name", list(_BAD_INPUTS))
def test_bad_input_is_not_found_and_never_raises(name: str) -> None:
    tracker = MarkerTracker()
    good, _ = synth.marker_image()
    assert tracker.detect(good) is not None
    assert tracker.detect(_BAD_INPUTS[name]) is None
    assert (tracker.last_failure or "").startswith("bad input")
    assert tracker.stats.bad_input == 1
    # The tracker carries on with the next good frame.
    assert tracker.detect(good) is not None


@pytest.mark.parametrize(
    ("name", "words"),
    [
        ("None", "None"),
        ("list", "numpy array"),
        ("empty", "empty"),
        ("grey", "H×W×3"),
        ("bgra", "H×W×3"),
        ("float", "float32"),
        ("nan", "NaN"),
        ("uint16", "uint16"),
        ("tiny", "too small"),
    ],
)
def test_check_image_says_what_is_wrong(name: str, words: str) -> None:
    with pytest.raises(ImageError, match=words):
        check_image(_BAD_INPUTS[name])


def test_check_image_accepts_a_non_contiguous_view() -> None:
    img, _ = synth.marker_image()
    flipped = img[:, ::-1]
    assert check_image(flipped).flags.c_contiguous
    det = MarkerTracker().detect(flipped)
    # Mirrored, the trapezoid is still upright, so the mirror image is found and ordered.
    assert det is not None


# --- configuration -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("blue_chroma_min", 1.5),
        ("blue_level_min", -1),
        ("segment_max_width", 10),
        ("marker_area_min_px", 0.0),
        ("dot_area_fraction", (0.1, 0.01)),
        ("dot_mask_grow_px", 9),
        ("shape_tolerance", 0.0),
        ("order_gap", 0.7),
        ("roi_margin", -1.0),
        ("dots", ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0))),
        ("dots", ((-30.0, 25.0), (30.0, 25.0), (44.0, -25.0), (-44.0, -25.0))),
        ("dots", ((-44.0, -25.0), (-30.0, 25.0), (30.0, 25.0), (44.0, -25.0))),
        ("dots", ((-44.0, -25.0), (44.0, -25.0), (30.0, 25.0), (float("nan"), 25.0))),
    ],
)
def test_bad_config_names_the_key(key: str, value: object) -> None:
    with pytest.raises(ConfigError) as info:
        TrackerConfig(**{key: value})  # type: ignore[arg-type]
    assert info.value.details["key"] == f"tracker.marker.{key}"
    assert key in info.value.message


def test_config_from_mapping_rejects_unknown_keys() -> None:
    assert TrackerConfig.from_mapping({"roi_margin_px": 20}).roi_margin_px == 20
    with pytest.raises(ConfigError, match=r"tracker\.marker\.roi_marign: unknown"):
        TrackerConfig.from_mapping({"roi_marign": 20})


@pytest.mark.parametrize(
    ("module", "names"),
    [
        (
            marker,
            {
                "MARKER_DOTS_MM",
                "DotLayout",
                "DotOrder",
                "MarkerTracker",
                "TrackerConfig",
                "TrackerStats",
                "check_layout",
                "order_dots",
            },
        ),
        (vfilter, {"FilterConfig", "FilterStatus", "MarkerFilter", "alpha_lower_bound"}),
        (dice, {"DEFAULT_DICE_HUES", "DiceConfig", "find_dice"}),
    ],
    ids=["marker", "filter", "dice"],
)
def test_public_names(module: ModuleType, names: set[str]) -> None:
    assert_public_names(module, names)
