"""Loop statistics: the rolling window, and the figures the status and benchmarks print."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cell.runtime.loopstats import LoopStats


@given(st.integers(1, 50), st.lists(st.floats(0.0, 1.0), max_size=200))
def test_a_stage_keeps_the_last_window_of_samples_oldest_first(
    window: int, values: list[float]
) -> None:
    stats = LoopStats(0.01, window=window)
    for v in values:
        stats.stage("track", v)
    assert stats.samples("track").tolist() == values[-window:]


def test_the_report_gives_period_percentiles_lateness_and_stage_medians() -> None:
    stats = LoopStats(0.01, window=1000)
    for i in range(500):
        deadline = 0.01 * i
        late = 0.002 if i % 50 == 25 else 0.0  # one tick in fifty starts 2 ms late
        stats.tick(deadline + late, deadline)
        stats.stage("control", 0.0001 * (1 + i % 3))
    stats.overrun()
    r = stats.report()
    assert r["ticks"] == 500 and r["overruns"] == 1 and r["rate_hz"] == pytest.approx(100.0)
    # each late tick makes one 12 ms and one 8 ms period: 20 of 499 periods are off by 2 ms
    assert r["period_p50_ms"] == pytest.approx(10.0)
    assert r["period_max_ms"] == pytest.approx(12.0)
    assert r["period_error_p99_ms"] == pytest.approx(2.0)
    assert r["lateness_p50_ms"] == pytest.approx(0.0, abs=1e-9)
    assert r["lateness_p99_ms"] == pytest.approx(2.0)
    assert r["stages_p50_ms"] == {"control": pytest.approx(0.2)}
    assert stats.samples("unknown").size == 0


def test_restart_forgets_the_gap_between_two_moves() -> None:
    stats = LoopStats(0.01)
    for t in (0.0, 0.01, 0.02):
        stats.tick(t, t)
    stats.restart()
    for t in (5.0, 5.01):
        stats.tick(t, t)
    r = stats.report()
    assert r["period_max_ms"] == pytest.approx(10.0)
    assert np.isclose(r["period_p99_ms"], 10.0)


def test_the_report_gives_both_latencies_arrival_first() -> None:
    stats = LoopStats(0.01)
    for i in range(100):
        render = 0.020 + 0.0001 * i  # the camera's delivery: exposure to arrival
        own = 0.002 if i < 99 else 0.012  # the controller's share: arrival to command
        stats.stage("arrival_to_command", own)
        stats.stage("exposure_to_command", render + own)
    r = stats.report()
    assert r["arrival_to_command_p50_ms"] == pytest.approx(2.0)
    assert 2.0 < r["arrival_to_command_p99_ms"] <= 12.0
    assert r["exposure_to_command_p50_ms"] == pytest.approx(2.0 + 20.0 + 0.1 * 49.5)
    assert r["exposure_to_command_p99_ms"] > r["arrival_to_command_p99_ms"] + 20.0
    assert "arrival_to_command_p50_ms" not in LoopStats(0.01).report()
