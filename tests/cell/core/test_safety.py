"""The safety supervisor's pure parts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st

from cell.core import safety
from cell.core.errors import LimitViolation

LIMITS = safety.SafetyLimits(
    lower=np.radians([-180, -100, -60, -200, -120, -200]),
    upper=np.radians([180, 100, 60, 200, 120, 200]),
    margin=math.radians(2),
    max_speed=np.radians([150, 150, 150, 360, 360, 450]),
    max_accel=np.radians([600] * 6),
)


def test_target_inside_limits_passes() -> None:
    safety.check_joint_target(LIMITS, np.zeros(6))


def test_target_beyond_margin_is_refused_with_joint_named() -> None:
    q = np.zeros(6)
    q[2] = math.radians(59)  # inside J3's ±60° but inside the 2° margin
    with pytest.raises(LimitViolation, match=r"J3 at 59\.0°") as err:
        safety.check_joint_target(LIMITS, q)
    assert err.value.details["joint"] == "J3"
    with pytest.raises(LimitViolation, match="6 finite"):
        safety.check_joint_target(LIMITS, np.array([np.nan] * 6))


def _unit(draw: st.DrawFn) -> np.ndarray:
    return np.array(draw(st.lists(st.floats(-1, 1), min_size=6, max_size=6)))


@st.composite
def commands(draw: st.DrawFn, *, inner: bool) -> tuple[np.ndarray, ...]:
    """(q_now, q_cmd, v_prev, h): the previous velocity within the speed limits, any next
    set-point (up to 5 rad/s away). ``inner``: q_now at least one tick's travel at full
    speed inside the safe range, so that no limited set-point can leave it."""
    h = draw(st.floats(0.004, 0.1))
    reach = LIMITS.max_speed * h
    lo, hi = LIMITS.safe_lower, LIMITS.safe_upper
    if inner:  # (and 1 µrad more, against rounding at the edge)
        lo, hi = lo + reach + 1e-6, hi - reach - 1e-6
    q_now = lo + (hi - lo) * (_unit(draw) + 1.0) / 2.0
    v_prev = LIMITS.max_speed * _unit(draw)
    q_cmd = q_now + 5.0 * h * _unit(draw)
    return q_now, q_cmd, v_prev, np.float64(h)


def _assert_limited(
    out: safety.CommandCheck, q_now: np.ndarray, v_prev: np.ndarray, h: float
) -> None:
    assert np.all(np.abs(out.velocity) <= LIMITS.max_speed + 1e-12)
    assert np.all(np.abs(out.velocity - v_prev) <= LIMITS.max_accel * h + 1e-12)
    assert np.allclose(out.q, q_now + out.velocity * h)
    assert np.all(LIMITS.safe_lower <= out.q) and np.all(out.q <= LIMITS.safe_upper)


@given(commands(inner=True))
def test_limited_command_respects_speed_and_accel(cmd: tuple[np.ndarray, ...]) -> None:
    q_now, q_cmd, v_prev, h = cmd
    # One tick's travel from here stays inside the limits: limit_command must not refuse.
    out = safety.limit_command(LIMITS, q_now, q_cmd, v_prev, float(h))
    _assert_limited(out, q_now, v_prev, float(h))
    requested = (q_cmd - q_now) / h
    assert out.limited == bool(np.any(np.abs(out.velocity - requested) > 1e-12))


@given(commands(inner=False))
def test_a_refused_command_names_a_joint_it_would_really_push_out(
    cmd: tuple[np.ndarray, ...],
) -> None:
    q_now, q_cmd, v_prev, h = cmd
    try:
        out = safety.limit_command(LIMITS, q_now, q_cmd, v_prev, float(h))
    except LimitViolation as err:
        event("refused")
        # Refused only for a joint whose limited set-point lies outside its safe range,
        # within one tick's travel at full speed of where it is now.
        i = safety.JOINT_NAMES.index(err.details["joint"])
        value = math.radians(err.details["value_deg"])
        assert not LIMITS.safe_lower[i] <= value <= LIMITS.safe_upper[i]
        assert abs(value - q_now[i]) <= LIMITS.max_speed[i] * h + 1e-9
    else:
        event("passed")
        _assert_limited(out, q_now, v_prev, float(h))


def test_streamed_command_into_limit_is_refused() -> None:
    q_now = LIMITS.safe_upper.copy()
    q_now[0] -= 1e-4
    with pytest.raises(LimitViolation, match="next set-point puts J1"):
        safety.limit_command(LIMITS, q_now, q_now + 0.01, np.full(6, 0.5), 0.01)


def test_divergence_watchdog() -> None:
    dog = safety.DivergenceWatchdog(grow_ticks=5, factor=3.0, floor=0.5)
    assert dog.update(10.0) is None
    for e in (9.0, 8.0, 7.0, 6.5, 6.0, 5.0):
        assert dog.update(e) is None
    reason = None
    for e in (5.1, 5.2, 5.3, 5.4, 5.5):
        reason = dog.update(e)
    assert reason is not None and "5 ticks" in reason
    dog.reset()
    dog.update(1.0)
    assert "more than 3 times" in (dog.update(3.5) or "")
    dog.reset()
    assert "not finite" in (dog.update(float("nan")) or "")


def test_divergence_floor_ignores_noise_at_convergence() -> None:
    dog = safety.DivergenceWatchdog(grow_ticks=3, factor=3.0, floor=1.0)
    dog.update(5.0)
    for e in (0.1, 0.2, 0.3, 0.4, 0.5):
        assert dog.update(e) is None


def test_overrun_watchdog_and_halt_latch() -> None:
    dog = safety.OverrunWatchdog(max_consecutive=3)
    assert [dog.update(x) for x in (True, True, False, True, True)] == [None] * 5
    assert dog.update(True) is not None and dog.total == 5
    latch = safety.HaltLatch()
    latch.set("operator stop")
    latch.set("second reason")
    assert latch.is_set and latch.reason == "operator stop"
    latch.reset()
    assert not latch.is_set


def test_stale_cameras() -> None:
    assert safety.stale_cameras({"left": 0.05, "right": 0.2, "top": None}, 0.15) == [
        "right",
        "top",
    ]
