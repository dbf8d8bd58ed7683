"""The capture trigger that times camera exposures to the control ticks (pure arithmetic)."""

from __future__ import annotations

import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cell.runtime.pipeline import TickAlignedTrigger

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
    trig = TickAlignedTrigger(30.0, 0.01, lead_s=0.02, quantile=0.9, margin_s=0.001)
    assert trig.lead_s == pytest.approx(0.02)  # too few frames seen yet
    for i in range(100):
        trig.observe(0.004 + 0.00001 * i)  # 4.00 … 4.99 ms
    assert trig.lead_s == pytest.approx(0.004 + 0.00001 * 89.1 + 0.001, abs=2e-5)
    trig.observe(float("nan"))
    trig.observe(-1.0)  # nonsense is ignored
    assert trig.lead_s == pytest.approx(0.004 + 0.00001 * 89.1 + 0.001, abs=2e-5)
    for _ in range(300):
        trig.observe(1.0)  # slower than a frame period: the lead is capped
    assert trig.lead_s == pytest.approx(1 / 30)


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
