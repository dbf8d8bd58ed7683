"""The speed override's time scaling and the limiter under it (pure, no I/O)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.core.errors import RequestInvalid
from cell.core.override import RAMP_S, SpeedOverride, TimeScale
from cell.core.safety import SafetyLimits, limit_command

H = 0.02  # the control period (s)
LIMITS = SafetyLimits(
    lower=np.full(6, -1e4),  # far: these tests are about speed, not joint range
    upper=np.full(6, 1e4),
    margin=0.0,
    max_speed=np.radians([30.0, 30.0, 40.0, 60.0, 60.0, 90.0]),
    max_accel=np.full(6, math.radians(300.0)),
)

percents = st.integers(min_value=1, max_value=100)
# A sequence of override changes: (ticks until the next change, the new percentage).
changes = st.lists(
    st.tuples(st.integers(min_value=0, max_value=30), percents), min_size=1, max_size=12
)


def test_the_override_starts_at_its_value_and_takes_1_to_100() -> None:
    ov = SpeedOverride()
    assert ov.percent == 100 and ov.fraction == 1.0
    assert ov.set(30) == 30 and ov.fraction == pytest.approx(0.3)
    assert SpeedOverride(1).fraction == pytest.approx(0.01)


@pytest.mark.parametrize("bad", [0, 101, 150, -5, 30.5, True, "30"])
def test_the_override_refuses_anything_but_1_to_100(bad: object) -> None:
    ov = SpeedOverride(40)
    with pytest.raises(RequestInvalid) as err:
        ov.set(bad)  # type: ignore[arg-type]
    assert err.value.code == "VALIDATION_ERROR"
    assert "speed override" in err.value.message
    assert ov.percent == 40  # a refused value changes nothing


def test_at_a_steady_100_percent_trajectory_time_is_the_cell_time_exactly() -> None:
    ts = TimeScale()
    for k in range(1, 2000):
        assert ts.advance(k * H, 1.0) == k * H


def test_a_steady_override_stretches_time_by_its_fraction() -> None:
    ts = TimeScale(0.3)
    assert ts.advance(10.0, 0.3) == pytest.approx(3.0)


def test_a_change_ramps_linearly_and_ends_within_the_ramp() -> None:
    ts = TimeScale(1.0)
    ts.advance(1.0, 1.0)
    rates = []
    for k in range(1, 20):
        ts.advance(1.0 + k * 0.01, 0.3)
        rates.append(ts.rate)
    # 0.7 of the range at the slope 1/RAMP_S: 0.14 s, on the 10 ms grid 14 steps of 0.05
    assert rates[:13] == pytest.approx([1.0 - 0.05 * (k + 1) for k in range(13)])
    assert rates[13] == pytest.approx(0.3)
    assert all(r == 0.3 for r in rates[14:])
    # the largest change (99 points) ends within RAMP_S too
    big = TimeScale(1.0)
    big.advance(RAMP_S, 0.01)
    assert big.rate == 0.01


def test_tau_is_the_exact_integral_of_the_ramped_rate() -> None:
    ts = TimeScale(1.0)
    ts.advance(0.5, 0.2)  # ramps 0.16 s from 1 to 0.2, then 0.34 s at 0.2
    assert ts.tau == pytest.approx(0.5 * (1.0 + 0.2) * 0.16 + 0.2 * 0.34, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(changes)
def test_tau_is_monotone_and_its_rate_continuous_for_any_override_sequence(
    seq: list[tuple[int, int]],
) -> None:
    ts = TimeScale(1.0)
    t = tau = rate = 0.0
    rate = ts.rate
    since_change, target = 0.0, 1.0
    for ticks, percent in seq:
        target = percent / 100.0
        since_change = 0.0
        for _ in range(ticks):
            t += H
            new = ts.advance(t, target)
            assert new >= tau  # τ never goes back
            assert new - tau <= H + 1e-12  # nor runs faster than the cell time (s ≤ 1)
            # dτ/dt is continuous: the rate moves by at most H/RAMP_S per tick
            assert abs(ts.rate - rate) <= H / RAMP_S + 1e-12
            assert 0.0 < ts.rate <= 1.0
            since_change += H
            if since_change >= RAMP_S - 1e-12:
                assert ts.rate == target  # every change is over within RAMP_S
            tau, rate = new, ts.rate


def _stream(
    seq: list[tuple[int, int]], v_wanted: np.ndarray
) -> tuple[list[np.ndarray], list[float]]:
    """A controller asking ``v_wanted`` (rad/s) of every joint every tick, through the
    limiter under the override sequence; the velocities commanded and the rates."""
    ts = TimeScale(1.0)
    q, v = np.zeros(6), np.zeros(6)
    vs, rates = [], []
    t = 0.0
    for ticks, percent in seq:
        for _ in range(ticks):
            t += H
            ts.advance(t, percent / 100.0)
            cmd = limit_command(LIMITS, q, q + v_wanted * H, v, H, ts.rate)
            q, v = cmd.q, cmd.velocity
            vs.append(v)
            rates.append(ts.rate)
    return vs, rates


@settings(max_examples=200, deadline=None)
@given(changes, st.lists(st.floats(-20.0, 20.0), min_size=6, max_size=6))
def test_no_override_sequence_exceeds_the_configured_speed_or_acceleration(
    seq: list[tuple[int, int]], wanted: list[float]
) -> None:
    vs, rates = _stream(seq, np.asarray(wanted))
    prev = np.zeros(6)
    for v, s in zip(vs, rates, strict=True):
        assert (np.abs(v) <= LIMITS.max_speed + 1e-12).all()
        assert (np.abs(v - prev) <= LIMITS.max_accel * H + 1e-9).all()
        # above the override's speed only while slowing to it at the acceleration limit
        over = np.abs(v) > LIMITS.max_speed * s + 1e-12
        assert (np.abs(v[over]) < np.abs(prev[over]) - LIMITS.max_accel[over] * H + 1e-9).all()
        prev = v


def test_30_percent_caps_every_joint_at_30_percent_of_its_speed_and_halves_no_limit() -> None:
    vs, _ = _stream([(200, 30)], np.full(6, 20.0))
    v = vs[-1]
    assert v == pytest.approx(0.3 * LIMITS.max_speed)
    # the acceleration limit is untouched: the first ticks ramp at the full max_accel
    assert vs[0] == pytest.approx(LIMITS.max_accel * H)


def test_an_override_above_100_percent_never_exceeds_the_joint_speed_limits() -> None:
    # MoveIt Servo once let an override scale commands past the joint limits: here a
    # fraction above 1 (had one got through) counts as 1, in the limiter and the scale.
    q, v = np.zeros(6), np.zeros(6)
    for _ in range(100):
        cmd = limit_command(LIMITS, q, q + np.full(6, 20.0) * H, v, H, 1.5)
        q, v = cmd.q, cmd.velocity
        assert (np.abs(v) <= LIMITS.max_speed + 1e-12).all()
    ts = TimeScale(1.0)
    ts.advance(1.0, 1.5)
    assert ts.rate == 1.0 and ts.tau == 1.0
