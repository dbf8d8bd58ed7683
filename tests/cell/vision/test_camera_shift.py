"""The camera-moved comparison (cell.vision.camera_shift) on synthetic images."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.vision.camera_shift import BackgroundReference, measure_shift, reference_image


def scene(seed: int, w: int = 640, h: int = 480) -> np.ndarray:
    """A static background: a gradient, rectangles and discs of random greys, some noise."""
    rng = np.random.default_rng(seed)
    img = np.tile(np.linspace(40, 120, w, dtype=np.float32), (h, 1))
    out = np.dstack([img] * 3).astype(np.uint8)
    for _ in range(40):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        if rng.random() < 0.5:
            sz = rng.integers(8, 60, 2)
            cv2.rectangle(out, (x, y), (x + int(sz[0]), y + int(sz[1])), c, -1)
        else:
            cv2.circle(out, (x, y), int(rng.integers(5, 30)), c, -1)
    return out


def shifted(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    m = np.array([[1, 0, dx], [0, 1, dy]], dtype=np.float64)
    size = (img.shape[1], img.shape[0])
    out = cv2.warpAffine(img, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.uint8)


def noisy(img: np.ndarray, seed: int, sigma: float = 2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(img + rng.normal(0, sigma, img.shape), 0, 255).astype(np.uint8)


def with_arm(img: np.ndarray, x: int, y: int) -> np.ndarray:
    """A moving foreground (an 'arm'): a textured orange bar across part of the view."""
    out = img.copy()
    cv2.rectangle(out, (x, y), (x + 120, y + 260), (30, 110, 230), -1)
    for k in range(6):
        cv2.circle(out, (x + 30 + 12 * k, y + 40 + 35 * k), 9, (200, 40, 40), -1)
    return out


BASE = scene(7)
REF = reference_image(BASE)
REF_FEATURES = BackgroundReference.of(REF)  # the same reference, its features found once


@settings(max_examples=40)
@given(st.floats(-8.0, 8.0), st.floats(-8.0, 8.0), st.integers(0, 10_000))
def test_a_shift_is_measured_within_half_a_pixel(dx: float, dy: float, seed: int) -> None:
    # ORB keypoints sit on whole pixels of a pyramid level: the consensus of their
    # displacements is good to a few tenths of a pixel (hypothesis found 0.35 px at dx 6.4,
    # dy 0.5), a quarter of the 2 px bound it decides against.
    got = measure_shift(REF_FEATURES, noisy(shifted(BASE, dx, dy), seed))
    assert got.found
    assert got.dx_px == pytest.approx(dx, abs=0.5)
    assert got.dy_px == pytest.approx(dy, abs=0.5)


@settings(max_examples=25)
@given(st.integers(0, 10_000), st.integers(0, 480), st.integers(0, 200))
def test_a_still_camera_with_the_arm_elsewhere_is_not_moved(seed: int, x: int, y: int) -> None:
    ref = reference_image(with_arm(BASE, 60, 100))
    got = measure_shift(ref, noisy(with_arm(BASE, x, y), seed))
    assert not got.moved(2.0), got
    assert got.shift_px < 0.5


@settings(max_examples=25)
@given(st.floats(3.0, 8.0), st.floats(0, 2 * math.pi), st.integers(0, 480))
def test_a_bump_is_found_with_the_arm_elsewhere(r: float, angle: float, x: int) -> None:
    dx, dy = r * math.cos(angle), r * math.sin(angle)
    ref = reference_image(with_arm(BASE, 60, 100))
    # the camera moved: the background and the arm's image alike slide by (dx, dy)
    got = measure_shift(ref, noisy(shifted(with_arm(BASE, x, 150), dx, dy), 3))
    assert got.moved(2.0)
    # within half a pixel, as test_a_shift_is_measured_within_half_a_pixel says why
    assert got.dx_px == pytest.approx(dx, abs=0.5) and got.dy_px == pytest.approx(dy, abs=0.5)


def test_another_view_counts_as_moved_a_blank_one_does_not() -> None:
    elsewhere = measure_shift(REF, scene(8))  # knocked round to another view entirely
    assert not elsewhere.blind and not elsewhere.found
    assert elsewhere.moved(100.0) and math.isinf(elsewhere.shift_px)
    assert "no longer matches" in elsewhere.describe()
    covered = measure_shift(REF, np.zeros_like(BASE))  # a covered lens: nothing to compare
    assert covered.blind and not covered.moved(2.0)
    assert "too little to compare" in covered.describe()


def test_a_wide_camera_is_downscaled_and_measured_in_its_own_pixels() -> None:
    big = np.asarray(cv2.resize(BASE, (1280, 960), interpolation=cv2.INTER_CUBIC), np.uint8)
    ref = reference_image(big)
    assert ref.shape == (480, 640)
    got = measure_shift(ref, shifted(big, 6.0, -4.0))
    assert got.dx_px == pytest.approx(6.0, abs=0.7) and got.dy_px == pytest.approx(-4.0, abs=0.7)


def test_another_resolution_is_not_comparable() -> None:
    got = measure_shift(REF, BASE[:240, :320])
    assert not got.found and got.matches == 0
