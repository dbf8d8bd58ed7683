"""The capture trigger that times camera exposures to the control ticks (pure arithmetic)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cell.runtime.pipeline import TickAlignedTrigger, best_lead

rates = st.sampled_from([10.0, 15.0, 25.0, 30.0, 60.0])
ticks = st.sampled_from([1 / 250, 1 / 200, 1 / 100, 1 / 50, 1 / 10])
leads = st.floats(0.0005, 0.03)


def _on_grid(t: float, step: float) -> bool:
    k = t / step
    return abs(k - round(k)) < 1e-6


@settings(max_examples=200, deadline=None)
@given(rates, ticks, leads, st.floats(0.0, 0.1), st.floats(0.0, 100.0))
def test_each_exposure_is_lead_before_a_tick_and_never_in_the_past(
    rate: float, tick: float, lead: float, phase: float, start: float
) -> None:
    trig = TickAlignedTrigger(rate, tick, phase_s=phase, lead_s=lead)
    lead = trig.lead_s  # capped at one frame period
    now, last = start, -math.inf
    for _ in range(40):
        t = trig.next_exposure(now)
        assert t >= now - 1e-12
        assert t > last
        assert _on_grid(t + lead, tick)
        # no burst: two exposures are at least a frame period less one tick apart
        if math.isfinite(last):
            assert t - last >= 1 / rate - tick - 1e-9
        last = t
        now = t + 0.3 * lead  # the frame is being processed


@settings(max_examples=100, deadline=None)
@given(rates, ticks, leads)
def test_the_frame_rate_is_kept_on_average(rate: float, tick: float, lead: float) -> None:
    assume(1 / tick >= rate)  # at most one frame per tick is of use to the loop
    trig = TickAlignedTrigger(rate, tick, lead_s=lead)
    first = trig.next_exposure(0.0)
    t = first
    n = 300
    for _ in range(n):
        t = trig.next_exposure(t + 1e-6)
    assert (t - first) / n == pytest.approx(1 / rate, abs=tick / n + 1e-9)


def test_a_stall_skips_frames_instead_of_catching_up() -> None:
    trig = TickAlignedTrigger(30.0, 0.01, lead_s=0.005)
    t = trig.next_exposure(0.0)
    after = trig.next_exposure(t + 2.0)  # the capture thread was stalled for 2 s
    assert t + 2.0 <= after < t + 2.0 + 1 / 30 + 0.01
    following = trig.next_exposure(after + 0.001)
    assert following - after >= 1 / 30 - 0.01


def test_the_lead_follows_the_observed_processing_times() -> None:
    trig = TickAlignedTrigger(30.0, 0.01, lead_s=0.02, margin_s=0.001)
    assert trig.lead_s == pytest.approx(0.02)  # too few frames seen yet
    for i in range(100):
        trig.observe(0.004 + 0.00001 * i)  # 4.00 … 4.99 ms, less than a period apart
    assert trig.lead_s == pytest.approx(0.00499 + 0.001)  # just beyond every one of them
    trig.observe(float("nan"))
    trig.observe(-1.0)  # nonsense is ignored
    assert trig.lead_s == pytest.approx(0.00499 + 0.001)
    for _ in range(300):
        trig.observe(0.0372)  # longer than a frame period: the lead keeps its phase
    assert trig.lead_s == pytest.approx(0.0372 + 0.001)


def test_frames_are_ready_just_before_their_tick() -> None:
    # 30 Hz camera, 100 Hz loop, frames take 6 ms: each is done 1 ms before a tick.
    trig = TickAlignedTrigger(30.0, 0.01, lead_s=0.007)
    t, ready = 0.0, []
    for _ in range(9):
        t = trig.next_exposure(t)
        done = t + 0.006
        ready.append(round(done * 1000 % 10, 6))
        t = done
    assert ready == [9.0] * 9


def test_bad_rates_are_refused() -> None:
    with pytest.raises(ValueError):
        TickAlignedTrigger(0.0, 0.01)
    with pytest.raises(ValueError):
        TickAlignedTrigger(30.0, -0.01)


# --- the lead's choice, and where frames land on the tick grid (a model on virtual time) ---


def _mean_wait(delays: np.ndarray, lead: float, tick: float, margin: float) -> float:
    """Mean of each frame's wait from tracked to the first tick at least ``margin`` after
    it, for frames exposed ``lead`` before a tick: brute force (a frame within 1e-12 s of
    the edge counts as on time: rounding)."""
    return float(np.mean(np.mod(lead - margin - delays + 1e-12, tick) + margin))


@settings(max_examples=150, deadline=None)
@given(
    ticks,
    st.lists(st.floats(0.0005, 0.06), min_size=1, max_size=80),
    st.floats(0.0, 0.001),
)
def test_best_lead_minimises_the_mean_wait(tick: float, delays: list[float], margin: float) -> None:
    d = np.array(delays)
    lead = best_lead(d, tick, margin)
    # no lead on a fine grid of the period, nor one putting any frame just on time, does
    # better
    leads = np.concatenate([np.linspace(0.0, tick, 401), d + margin])
    best = min(_mean_wait(d, float(f), tick, margin) for f in leads)
    assert _mean_wait(d, lead, tick, margin) <= best + 1e-9
    # the lead reads as an exposure-to-measurement time: the phase's value above the median
    assert float(np.median(d)) - 1e-9 <= lead < float(np.median(d)) + tick + 1e-9


def _arrival_to_tick(
    delays: np.ndarray, tracking: np.ndarray, lead: float, tick: float, margin: float
) -> float:
    """The median over frames of each one's time from arrival to the tick that uses it:
    its tracking plus its wait once tracked (brute force)."""
    return float(np.median(np.mod(lead - margin - delays + 1e-12, tick) + margin + tracking))


@settings(max_examples=300, deadline=None)
@given(
    ticks,
    st.lists(st.tuples(st.floats(0.0005, 0.06), st.floats(0.0, 1.0)), min_size=1, max_size=80),
    st.floats(0.0, 0.001),
    st.floats(0.0, 0.01),
)
def test_best_lead_keeps_the_median_frames_arrival_to_tick_within_its_bound(
    tick: float, frames: list[tuple[float, float]], margin: float, max_wait: float
) -> None:
    """With ``max_wait_s`` the median frame takes no longer than that from its arrival to
    its tick where some observed frame's phase allows it, and the lead has the least mean
    wait of those phases; where none does, the least median (brute force over every
    frame's phase). Each frame's tracking is a share of its delay."""
    d = np.array([f[0] for f in frames])
    track = d * np.array([f[1] for f in frames])
    lead = best_lead(d, tick, margin, max_wait, track)

    def median(f: float) -> float:
        return _arrival_to_tick(d, track, f, tick, margin)

    candidates = [float(f) for f in d + margin]
    allowed = [f for f in candidates if median(f) <= max_wait + 1e-9]
    if allowed:
        assert median(lead) <= max_wait + 1e-9
        best = min(_mean_wait(d, f, tick, margin) for f in allowed)
        assert _mean_wait(d, lead, tick, margin) <= best + 1e-9
    else:
        assert median(lead) <= min(median(f) for f in candidates) + 1e-9


def _steady_camera() -> tuple[np.ndarray, np.ndarray]:
    """Delays (s) of frames that arrive 30 ms after exposure (a steady camera) and are
    tracked in 1–1.5 ms, a third of them in 3–4 ms (queued behind the other camera's
    frame on a busy 2-core machine) and a few in 4–9 ms, and the tracking times."""
    rng = np.random.default_rng(3)
    track = np.concatenate(
        [
            rng.uniform(0.001, 0.0015, 60),
            rng.uniform(0.003, 0.004, 35),
            rng.uniform(0.004, 0.009, 5),
        ]
    )
    return 0.030 + track, track


def test_a_bounded_lead_does_not_hold_every_frame_back_for_a_slow_tail() -> None:
    """The mean wait alone puts every frame's arrival more than 4 ms before its tick, so
    that the slow third makes it too; bounded at 3 ms the median arrives at most that
    early, and fewer than half the frames miss their tick."""
    d, track = _steady_camera()
    free = best_lead(d, 0.01, 0.0005, tracking=track)
    bounded = best_lead(d, 0.01, 0.0005, 0.003, track)
    assert _arrival_to_tick(d, track, free, 0.01, 0.0005) > 0.004
    assert _arrival_to_tick(d, track, bounded, 0.01, 0.0005) <= 0.003 + 1e-9
    missed = np.mod(bounded - 0.0005 - d + 1e-12, 0.01) + 0.0005 + track > 0.005
    assert 0.0 < missed.mean() < 0.5


def test_the_bound_counts_each_frames_tracking_after_its_arrival() -> None:
    """The bound is on arrival to tick, the latency the loop adds. Told nothing of the
    tracking times, the same delays read as frames that arrive late and are tracked at
    once: bounded at 4 ms, the median frame then arrives more than 4 ms before its tick
    (it waits 3 ms once tracked)."""
    d, track = _steady_camera()
    told = best_lead(d, 0.01, 0.0005, 0.004, track)
    untold = best_lead(d, 0.01, 0.0005, 0.004)
    assert _arrival_to_tick(d, track, told, 0.01, 0.0005) <= 0.004 + 1e-9
    assert _arrival_to_tick(d, track, untold, 0.01, 0.0005) > 0.004
    with pytest.raises(ValueError):
        best_lead(d, 0.01, tracking=track[:-1])


def test_best_lead_refuses_no_delays() -> None:
    with pytest.raises(ValueError):
        best_lead(np.array([]), 0.01)


def _land(tick: float, delay: Callable[[int], float], frames: int = 400) -> np.ndarray:
    """A 30 Hz triggered camera on virtual time: frame i, exposed when the trigger says,
    reaches the host and is tracked ``delay(i)`` s later (render, delivery delay,
    tracking); the capture thread asks for the next exposure once the frame is in. Returns
    each frame's wait (s) from tracked to the first control tick after it, after 200
    frames of warm-up (the trigger has seen a window of them)."""
    trig = TickAlignedTrigger(30.0, tick)
    now, waits = 0.0, []
    for i in range(frames):
        t = trig.next_exposure(now)
        done = t + delay(i)
        trig.observe(done - t)
        waits.append(math.ceil(done / tick - 1e-9) * tick - done)
        now = done
    return np.array(waits[200:])


def _render(i: int) -> float:
    return 0.007 + 0.0003 * math.sin(i)  # a 320×240 render and tracking, 6.7 to 7.3 ms


def _slow_frames(i: int) -> float:
    return _render(i) if i % 20 else 0.010 + 0.001 * (i // 20 % 5)


@pytest.mark.parametrize("tick", [1 / 100, 1 / 250])
@pytest.mark.parametrize(
    ("label", "delay", "median_ms", "p99_ms"),
    [
        ("render", _render, 1.2, 1.2),
        # delay_ms 30 beyond a 7 ms render: longer than the 33 ms frame period
        ("delivery delay", lambda i: 0.030 + _render(i), 1.2, 1.2),
        # one frame in 20 rendered slowly (a busy machine), 10 to 14 ms
        ("slow frames", _slow_frames, 1.2, None),
        # 640×480: 23 to 25 ms, one frame in 33 at 36 ms
        ("640x480", lambda i: 0.024 + 0.001 * math.sin(i) if i % 33 else 0.036, 2.0, None),
    ],
)
def test_triggered_frames_are_tracked_just_before_a_tick(
    tick: float,
    label: str,
    delay: Callable[[int], float],
    median_ms: float,
    p99_ms: float | None,
) -> None:
    """The alignment control.align_capture asks for: a triggered camera's frames reach the
    host and are tracked within a millisecond or so before the next control tick, not at
    a random point of the period (a median wait of half a period), whether the delivery
    takes less or more than a frame period and when a few frames come late."""
    waits = _land(tick, delay) * 1e3
    assert float(np.median(waits)) <= min(median_ms, tick * 1e3 / 2), label
    if p99_ms is not None:
        assert float(np.percentile(waits, 99)) <= p99_ms, label
