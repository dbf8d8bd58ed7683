"""The settle window and the arrival test: averaging, motion compensation, the χ² bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.core.arrival import (
    ArrivalCriterion,
    SettleWindow,
    averaging_gain,
    chi2_quantile,
    dot_noise_px,
    pose_covariance,
    precision_frames,
    systematic_floor,
)
from cell.core.errors import ConfigError

SIGMA = np.tile([0.1, 0.1, 0.008, 0.008, 0.008, 0.008], 2)  # two cameras, one frame (σ)


def _jacobian(seed: int, k: int = 2) -> np.ndarray:
    """A well-conditioned random J (6k × 6), rows scaled like the affine modes."""
    rng = np.random.default_rng(seed)
    scale = np.tile([300.0, 300.0, 1.0, 1.0, 1.0, 1.0], k)
    j = rng.normal(size=(6 * k, 6)) * scale[:, None]
    return j


def test_chi2_quantile_of_six_dof() -> None:
    # The table value: 99 % of χ²(6) lies below 16.81.
    assert chi2_quantile(0.99, 6) == pytest.approx(16.812, abs=1e-3)


def test_chi2_quantile_refuses_nonsense() -> None:
    with pytest.raises(ConfigError):
        chi2_quantile(1.0, 6)
    with pytest.raises(ConfigError):
        chi2_quantile(0.99, 0)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    steps=st.lists(
        st.lists(st.floats(-0.01, 0.01), min_size=6, max_size=6), min_size=1, max_size=12
    ),
)
def test_frames_moved_by_j_read_the_current_error(seed: int, steps: list[list[float]]) -> None:
    # A plant that is exactly linear, A(q) = J·q, with no noise: every frame, wherever the
    # joints were, moved to the current joints reads the current error.
    j = _jacobian(seed)
    rng = np.random.default_rng(seed + 1)
    goal = j @ rng.normal(scale=0.01, size=6)
    win = SettleWindow(j, SIGMA, window_s=10.0)
    q = np.zeros(6)
    for i, dq in enumerate(steps):
        for c in range(2):
            win.add(c, 0.01 * i, (goal - j @ q)[6 * c : 6 * c + 6], q)
        q = q + np.asarray(dq)
    np.testing.assert_allclose(win.estimate(q), goal - j @ q, atol=1e-9)


def test_the_window_forgets_frames_older_than_its_span() -> None:
    win = SettleWindow(_jacobian(0), SIGMA, window_s=1.0)
    for i in range(50):
        win.add(0, 0.1 * i, np.full(6, float(i)), np.zeros(6))
    assert win.counts.tolist() == [10, 0]
    np.testing.assert_allclose(win.estimate(np.zeros(6))[:6], 44.5)  # frames 40..49
    assert math.isinf(win.statistic(np.zeros(6)))  # camera 1 has no frame yet
    win.clear()
    assert win.counts.tolist() == [0, 0]


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    frames=st.integers(1, 1200),
    window_s=st.floats(0.05, 5.0),
    scale=st.sampled_from([1e-3, 1.0, 300.0]),
)
def test_the_window_reads_the_mean_of_the_frames_it_holds(
    seed: int, frames: int, window_s: float, scale: float
) -> None:
    # The window keeps running sums; after any number of frames (well past its span, and
    # past its resummation every 256 frames) it reads what the plain mean of its frames
    # gives, and its correction's deviation follows its frame counts.
    j = _jacobian(seed)
    rng = np.random.default_rng(seed)
    win = SettleWindow(j, SIGMA, window_s=window_s)
    kept: list[list[tuple[float, np.ndarray, np.ndarray]]] = [[], []]
    for i in range(frames):
        t = i / 30.0
        c = int(rng.integers(0, 2))
        e, q = rng.normal(scale=scale, size=6), rng.normal(scale=0.1, size=6)
        win.add(c, t, e, q)
        kept[c] = [f for f in kept[c] + [(t, e, q)] if f[0] > t - window_s]
    q_now = rng.normal(scale=0.1, size=6)
    expected = np.zeros(12)
    for c in range(2):
        if kept[c]:
            e_mean = np.mean([f[1] for f in kept[c]], axis=0)
            q_mean = np.mean([f[2] for f in kept[c]], axis=0)
            expected[6 * c : 6 * c + 6] = e_mean - j[6 * c : 6 * c + 6] @ (q_now - q_mean)
    assert win.counts.tolist() == [len(k) for k in kept]
    np.testing.assert_allclose(win.estimate(q_now), expected, rtol=1e-9, atol=1e-9 * scale)
    fresh = SettleWindow(j, SIGMA, window_s=window_s)
    for c in range(2):
        for t, e, q in kept[c]:
            fresh.add(c, t, e, q)
    np.testing.assert_allclose(win.correction_sd(), fresh.correction_sd(), rtol=1e-12)


def _still(seed: int, n: int, offset_q: np.ndarray) -> tuple[SettleWindow, np.ndarray]:
    """n still frames per camera of a marker whose joints are ``offset_q`` off the goal."""
    j = _jacobian(seed)
    rng = np.random.default_rng(seed)
    win = SettleWindow(j, SIGMA, window_s=100.0)
    for i in range(n):
        e = j @ offset_q + rng.normal(size=12) * SIGMA
        for c in range(2):
            win.add(c, 0.03 * i, e[6 * c : 6 * c + 6], np.zeros(6))
    return win, j


def test_a_marker_on_its_goal_passes_at_the_configured_confidence() -> None:
    # Sitting on its goal, the statistic is χ²(6): mean 6, and 99 % of checks pass.
    stats = [_still(s, 30, np.zeros(6))[0].statistic(np.zeros(6)) for s in range(300)]
    assert np.mean(stats) == pytest.approx(6.0, rel=0.15)
    bound = ArrivalCriterion(settle_s=1.0, confidence=0.99).bound
    assert 0.97 <= np.mean(np.asarray(stats) <= bound) <= 1.0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(10, 200), axis=st.integers(0, 5))
def test_an_offset_of_eight_standard_errors_is_not_arrival(seed: int, n: int, axis: int) -> None:
    # However many frames, an offset the frames resolve at 8 σ is refused, and the same
    # offset at a hundredth of that reads far less.
    j = _jacobian(seed)
    sd = np.sqrt(np.diag(pose_covariance(j, SIGMA, frames=n)))
    far = np.zeros(6)
    far[axis] = 8.0 * sd[axis]
    win, _ = _still(seed, n, far)
    crit = ArrivalCriterion(settle_s=0.0, confidence=0.99)
    verdict = crit.decide(1.0, win, np.zeros(6), residual_px=0.0)
    assert not verdict.arrived and "standard errors" in verdict.reason
    near, _ = _still(seed, n, far / 100.0)
    assert near.statistic(np.zeros(6)) < verdict.statistic


def test_correction_sd_falls_as_one_over_root_n() -> None:
    j = _jacobian(3)
    w10, _ = _still(3, 10, np.zeros(6))
    w40, _ = _still(3, 40, np.zeros(6))
    np.testing.assert_allclose(w10.correction_sd() / w40.correction_sd(), 2.0, rtol=1e-9)
    np.testing.assert_allclose(
        w40.correction_sd() ** 2, np.diag(pose_covariance(j, SIGMA, frames=40)), rtol=1e-9
    )


@given(t=st.floats(0.0, 100.0), k=st.floats(0.1, 20.0), a=st.floats(0.5, 4.0))
def test_the_averaging_gain_falls_from_one_as_strength_over_time(
    t: float, k: float, a: float
) -> None:
    g = averaging_gain(t, k, a)
    assert 0.0 < g <= 1.0
    assert g == pytest.approx(a / (a + k * t))
    assert averaging_gain(0.0, k, a) == 1.0
    assert averaging_gain(t, k) == pytest.approx(2.0 / (2.0 + k * t))  # the default, 2


def test_a_slow_mode_forgets_the_trajectory_offset_on_the_stronger_averaging() -> None:
    # J_est is off away from its calibration pose: the loop corrects a mode at λ = 0.5 of
    # its rate. On gain k/(1 + k·t) an offset of 2.4 mm-like size (a third of one frame's
    # noise) then decays only as (1 + k·t)^-λ, slower than the noise averages; on
    # 2k/(2 + k·t) it is gone, and the exact mode (λ = 1) loses little.
    rng = np.random.default_rng(11)
    h, k, seconds, runs = 1.0 / 30.0, 1.2, 10.0, 300
    n = round(seconds / h)
    rms: dict[tuple[float, float], float] = {}
    for lam in (0.5, 1.0):
        noise = rng.normal(size=(runs, n))
        for a in (1.0, 2.0):
            x = np.full(runs, 0.32)
            for i in range(n):
                x -= h * lam * k * averaging_gain(i * h, k, a) * (x + noise[:, i])
            rms[lam, a] = float(np.sqrt(np.mean(x**2)) * math.sqrt(n))  # over σ/√N
    assert rms[0.5, 1.0] > 1.4
    assert rms[0.5, 2.0] < 0.85 * rms[0.5, 1.0]
    assert rms[1.0, 2.0] < 1.2 * rms[1.0, 1.0]


def test_precision_frames_read_every_joint_to_the_asked_deviation() -> None:
    j = _jacobian(3)
    sd = np.sqrt(np.diag(pose_covariance(j, SIGMA)))  # one frame's, per joint (rad)
    n = precision_frames(j, SIGMA, 0.1 * float(sd.max()))
    assert n == pytest.approx(100.0)
    # twice the noise, four times the frames
    assert precision_frames(j, 2 * SIGMA, 0.1 * float(sd.max())) == pytest.approx(400.0)
    with pytest.raises(ConfigError):
        precision_frames(j, SIGMA, 0.0)


def test_the_criterion_settles_past_settle_s_until_the_average_is_precise() -> None:
    win, _ = _still(5, 60, np.zeros(6))
    crit = ArrivalCriterion(settle_s=2.0, precision_frames=150.0, max_s=6.0)
    short = crit.decide(3.0, win, np.zeros(6), residual_px=0.01, averaged=90)
    assert not short.arrived and "averaging 90 of 150 frames" in short.reason
    assert crit.decide(5.0, win, np.zeros(6), residual_px=0.01, averaged=150).arrived
    # a camera set that never gets there stops at max_s
    assert crit.decide(6.0, win, np.zeros(6), residual_px=0.01, averaged=100).arrived
    with pytest.raises(ConfigError):
        ArrivalCriterion(settle_s=1.0, max_s=0.0)


def test_a_loop_on_the_averaging_gain_holds_the_mean_of_its_frames() -> None:
    # A first-order loop x ← x − h·k(t)·(x + noise) on 30 Hz frames: at a constant gain
    # its error levels off at √(k·h/2)·σ; on the averaging gain of strength 1 it keeps
    # falling as σ/√N.
    rng = np.random.default_rng(4)
    h, k, sigma, seconds = 1.0 / 30.0, 1.2, 1.0, 6.0
    n = round(seconds / h)
    finals = {"constant": [], "averaging": []}
    for _ in range(400):
        noise = rng.normal(scale=sigma, size=n)
        for kind in finals:
            x = 0.0
            for i in range(n):
                g = k if kind == "constant" else k * averaging_gain(i * h, k, 1.0)
                x -= h * g * (x + noise[i])
            finals[kind].append(x)
    rms = {kind: float(np.sqrt(np.mean(np.square(v)))) for kind, v in finals.items()}
    assert rms["constant"] == pytest.approx(math.sqrt(k * h / 2.0) * sigma, rel=0.15)
    # the mean of n + 1/(k·h) frames (the loop starts with 1/(k·h) frames' worth of gain)
    assert rms["averaging"] == pytest.approx(sigma * math.sqrt(n) / (n + 1 / (k * h)), rel=0.15)
    assert rms["averaging"] < 0.6 * rms["constant"]


def test_noise_px_is_the_dots_noise_over_root_n() -> None:
    assert dot_noise_px(SIGMA).tolist() == pytest.approx([0.2, 0.2])
    win, _ = _still(0, 25, np.zeros(6))
    # mean 2-D displacement of 25 frames of 0.2 px per coordinate: √2·0.2/5
    assert win.noise_px() == pytest.approx(math.sqrt(2.0) * 0.2 / 5.0)


def test_the_criterion_waits_for_the_settle_time_and_honours_a_user_bound() -> None:
    win, _ = _still(5, 60, np.zeros(6))
    crit = ArrivalCriterion(settle_s=2.0)
    early = crit.decide(1.5, win, np.zeros(6), residual_px=0.01)
    assert not early.arrived and "settling" in early.reason
    assert crit.decide(2.0, win, np.zeros(6), residual_px=0.01).arrived
    strict = ArrivalCriterion(settle_s=2.0, converge_px=0.005)
    v = strict.decide(2.0, win, np.zeros(6), residual_px=0.01)
    assert not v.arrived and "converge_px" in v.reason
    few = ArrivalCriterion(settle_s=0.0, min_frames=100).decide(1.0, win, np.zeros(6), 0.0)
    assert not few.arrived and "frames" in few.reason


@pytest.mark.parametrize(
    "kw",
    [
        {"settle_s": -1.0},
        {"settle_s": 1.0, "converge_px": 0.0},
        {"settle_s": 1.0, "confidence": 1.5},
    ],
)
def test_the_criterion_refuses_bad_settings(kw: dict[str, float]) -> None:
    with pytest.raises(ConfigError):
        ArrivalCriterion(**kw)  # type: ignore[arg-type]


def test_the_window_refuses_bad_inputs() -> None:
    j = _jacobian(0)
    with pytest.raises(ConfigError):
        SettleWindow(j, SIGMA[:6], window_s=1.0)
    with pytest.raises(ConfigError):
        SettleWindow(j, -SIGMA, window_s=1.0)
    with pytest.raises(ConfigError):
        SettleWindow(j, SIGMA, window_s=0.0)
    win = SettleWindow(j, SIGMA, window_s=1.0)
    with pytest.raises(ConfigError):
        win.add(2, 0.0, np.zeros(6), np.zeros(6))
    with pytest.raises(ConfigError):
        win.add(0, 0.0, np.full(6, np.nan), np.zeros(6))
    with pytest.raises(ConfigError):
        averaging_gain(-1.0, 1.0)
    with pytest.raises(ConfigError):
        averaging_gain(1.0, 0.0)
    with pytest.raises(ConfigError):
        averaging_gain(1.0, 1.0, 0.0)


def test_the_tracker_floor_bounds_the_standard_error() -> None:
    # A noise-free camera repeats the same frame: the mean of N of them is no more exact
    # than the tracker's systematic error, which no averaging removes.
    ref = np.array([[[-20.0, 10.0], [20.0, 10.0], [15.0, -10.0], [-15.0, -10.0]]] * 2)
    floor = systematic_floor(ref, 0.05)
    radius = math.sqrt(float(np.mean(np.sum(ref[0] ** 2, axis=1))))
    assert floor[:6] == pytest.approx([0.05, 0.05] + [0.05 / radius] * 4)
    j = _jacobian(7)
    offset = j @ np.full(6, 1e-4)  # steady: many standard errors of N frames, under the floor
    bare = SettleWindow(j, SIGMA, window_s=10.0)
    floored = SettleWindow(j, SIGMA, window_s=10.0, floor=floor)
    for i in range(200):
        for c in range(2):
            bare.add(c, 0.03 * i, offset[6 * c : 6 * c + 6], np.zeros(6))
            floored.add(c, 0.03 * i, offset[6 * c : 6 * c + 6], np.zeros(6))
    bound = ArrivalCriterion(settle_s=0.0).bound
    assert floored.statistic(np.zeros(6)) < bound < bare.statistic(np.zeros(6))
    assert np.all(floored.correction_sd() > bare.correction_sd())
    with pytest.raises(ConfigError):
        SettleWindow(j, SIGMA, window_s=1.0, floor=-floor)
    with pytest.raises(ConfigError):
        systematic_floor(ref, 0.0)
