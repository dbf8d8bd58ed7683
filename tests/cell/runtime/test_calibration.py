"""Calibration's pieces around the test movements: the stored calibration and the σ floor.

The test movements themselves run in the session fixture (``conftest.calibrated_db``) on
the simulated cell; these tests read what it stored.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cell.config import CalibrationConfig
from cell.core.errors import NotCalibrated
from cell.runtime.calibration import (
    SETTLE_S,
    TEACH_S_MAX,
    WRIST_JOINTS,
    WRIST_STEP_SCALE_MAX,
    Stills,
    active_calibration,
    calibration_info,
    calibration_steps_deg,
    sigma_floor,
    teach_frame_count,
)
from cell.runtime.clock import Clock
from cell.runtime.pipeline import Measurement, MeasurementStore
from cell.runtime.store import Store


def test_active_calibration_is_typed_and_checked_against_the_cameras(db: Path) -> None:
    store = Store(db)
    try:
        cal = active_calibration(store, ["left", "right"])
        assert cal.cameras == ["left", "right"]
        assert cal.reference.shape == (2, 4, 2)
        assert cal.estimate.jacobian.shape == (12, 6)
        with pytest.raises(NotCalibrated, match=r"cameras \['right'\] that this cell"):
            active_calibration(store, ["left"])
        info = calibration_info(store)
        assert info.id == cal.id and info.rank == 6
        assert np.asarray(info.jacobian).shape == (12, 6)
        assert info.condition_number is not None and info.condition_number < 1000
    finally:
        store.close()


def test_no_calibration_is_not_calibrated(tmp_path: Path) -> None:
    store = Store(tmp_path / "empty.db")
    try:
        with pytest.raises(NotCalibrated, match="not calibrated yet"):
            active_calibration(store, ["left"])
        with pytest.raises(NotCalibrated):
            calibration_info(store)
    finally:
        store.close()


@given(
    radius=st.floats(1.0, 500.0),
    accuracy=st.floats(0.001, 5.0),
    centre=st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
)
def test_sigma_floor_is_the_accuracy_over_the_marker_radius(
    radius: float, accuracy: float, centre: tuple[float, float]
) -> None:
    square = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]]) / np.sqrt(2.0)
    ref = np.stack([square * radius + centre, square * 2.0 * radius + centre])
    out = sigma_floor(ref, accuracy)
    assert out.shape == (12,)
    # translations in px; the dimensionless modes in px over the RMS radius
    assert np.allclose(out[[0, 1, 6, 7]], accuracy)
    assert np.allclose(out[2:6], accuracy / radius, rtol=1e-9)
    assert np.allclose(out[8:12], accuracy / (2.0 * radius), rtol=1e-9)


class _FrameClock(Clock):
    """A clock whose every sleep delivers ``per_sleep`` new frames of camera ``a``; every
    other frame has no marker. Dot x of frame seq is seq, so a frame counted twice shows."""

    def __init__(self, store: MeasurementStore, per_sleep: int) -> None:
        self.t = 0.0
        self.seq = -1
        self.store = store
        self.per_sleep = per_sleep

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)
        for _ in range(self.per_sleep):
            self.seq += 1
            pts = np.full((4, 2), float(self.seq))
            raw = None if self.seq % 2 else pts
            self.store.put(Measurement("a", self.seq, self.t, self.t, raw, raw, None))


@pytest.mark.parametrize("per_sleep", [1, 3, 4])
def test_stills_collects_more_frames_than_the_history_each_once(per_sleep: int) -> None:
    # teach_frames may exceed the store's short history: frames are gathered as they come.
    store = MeasurementStore(["a"], history=4)
    clock = _FrameClock(store, per_sleep)
    stills = Stills(store, {"a": 30.0}, clock)
    got = asyncio.run(stills.collect(20, ["a"]))["a"]
    seqs = [int(p[0, 0]) for p in got]
    assert len(seqs) == 20
    assert seqs == sorted(set(seqs))  # each frame once, oldest first, none skipped...
    assert all(s % 2 == 0 for s in seqs)  # ...and only frames that saw the marker
    assert np.all(np.diff(seqs) == 2)


def test_a_settle_right_after_another_is_not_waited_again_until_the_joints_move() -> None:
    store = MeasurementStore(["a"], history=4)
    clock = _FrameClock(store, 1)
    q = np.zeros(6)

    async def joints() -> np.ndarray:
        return q.copy()

    stills = Stills(store, {"a": 30.0}, clock, joints)

    async def settled_for() -> float:
        t0 = clock.now()
        await stills.settle()
        return clock.now() - t0

    assert asyncio.run(settled_for()) == pytest.approx(SETTLE_S)  # the first waits
    assert asyncio.run(settled_for()) == 0.0  # nothing moved since: not again
    q[2] = 1e-12  # the least motion
    assert asyncio.run(settled_for()) == pytest.approx(SETTLE_S)
    assert asyncio.run(settled_for()) == 0.0
    # without the joints every settle waits
    blind = Stills(store, {"a": 30.0}, clock)
    t0 = clock.now()
    asyncio.run(blind.settle())
    asyncio.run(blind.settle())
    assert clock.now() - t0 == pytest.approx(2 * SETTLE_S)


def _mode_sigma(dot_px: list[float]) -> np.ndarray:
    """Mode noise (6k) of cameras whose dots flicker by ``dot_px``: translations σ/2."""
    return np.concatenate([[d / 2, d / 2, 0.01, 0.01, 0.01, 0.01] for d in dot_px])


@given(
    frames=st.integers(1, 400),
    noise=st.lists(st.floats(0.01, 1.0), min_size=1, max_size=3),
    rate=st.floats(5.0, 120.0),
)
def test_a_noisier_camera_teaches_longer_so_the_taught_dots_stay_as_precise(
    frames: int, noise: list[float], rate: float
) -> None:
    cfg = CalibrationConfig(teach_frames=frames, teach_noise_px=0.1)
    n = teach_frame_count(cfg, _mode_sigma(noise), rate)
    worst = max(noise)
    assert n >= frames  # never fewer than asked for
    if worst <= 0.1:
        assert n == frames  # the default scene's noise: unchanged
    elif n < TEACH_S_MAX * rate - 1:
        # the fewest frames whose taught dots are as precise as teach_frames at 0.1 px
        assert worst / np.sqrt(n) <= 0.1 / np.sqrt(frames) * (1 + 1e-9)
        assert n == frames or worst / np.sqrt(n - 1) > 0.1 / np.sqrt(frames)
    else:
        assert n == max(frames, int(TEACH_S_MAX * rate))  # the longest a teach waits
    assert (
        teach_frame_count(cfg.model_copy(update={"teach_noise_px": None}), _mode_sigma(noise), rate)
        == frames
    )


def test_teach_frames_for_the_default_and_noisier_cameras_within_ten_seconds() -> None:
    cfg = CalibrationConfig()  # 150 frames sized for 0.1 px
    assert teach_frame_count(cfg, _mode_sigma([0.1, 0.1]), 30.0) == 150
    assert teach_frame_count(cfg, _mode_sigma([0.1, 0.15]), 40.0) == 338
    assert teach_frame_count(cfg, _mode_sigma([0.2, 0.2]), 30.0) == 300  # 600 > 10 s at 30 Hz


@given(noise=st.floats(0.0, 2.0), step=st.floats(0.5, 5.0))
def test_the_wrist_steps_grow_with_the_noise_within_the_limits(noise: float, step: float) -> None:
    cfg = CalibrationConfig(teach_noise_px=0.1)
    q0 = np.zeros(6)
    lo, hi = np.full(6, -np.radians(90.0)), np.full(6, np.radians(90.0))
    out = calibration_steps_deg(cfg, [step] * 6, noise, q0, lo, hi)
    scale = min(WRIST_STEP_SCALE_MAX, max(1.0, noise / 0.1))
    for j in range(6):
        want = step * scale if j in WRIST_JOINTS else step  # the arm's joints as configured
        assert out[j] == pytest.approx(want)
    # never past the limits, never below the configured step
    tight = np.full(6, np.radians(4.0))
    near = calibration_steps_deg(cfg, [step] * 6, noise, q0, -tight, tight)
    assert all(step <= s <= max(step, 4.0 + 1e-9) for s in near)
    assert calibration_steps_deg(
        cfg.model_copy(update={"teach_noise_px": None}), [step] * 6, noise, q0, lo, hi
    ) == tuple([step] * 6)


def test_the_default_scene_calibrates_with_the_configured_steps() -> None:
    cfg = CalibrationConfig()
    lim = np.full(6, np.radians(170.0))
    assert calibration_steps_deg(cfg, [3.0] * 6, 0.1, np.zeros(6), -lim, lim) == (3.0,) * 6
    noisy = calibration_steps_deg(cfg, [3.0] * 6, 0.3, np.zeros(6), -lim, lim)
    assert noisy == pytest.approx((3.0,) * 3 + (9.0,) * 3)


def test_stills_within_a_time_answer_with_the_frames_that_came() -> None:
    # A teach asks for more frames than a slow camera delivers in TEACH_S_MAX: it answers
    # then with what came (each frame once), not after its client gave up.
    store = MeasurementStore(["a"], history=4)
    clock = _FrameClock(store, 1)  # 30 marker frames a second
    stills = Stills(store, {"a": 30.0}, clock)
    got = asyncio.run(stills.collect(1000, ["a"], at_least=10, within_s=4.0))["a"]
    seqs = [int(p[0, 0]) for p in got]
    assert 10 <= len(seqs) < 1000 and clock.t < 4.0 + 0.25 + 0.1  # settle + within_s
    assert len(seqs) >= 115  # all that came in the 4 s, not the first 10
    assert seqs == sorted(set(seqs))
