"""``cell bench abb-faults``, quick: every fault is timed through both drivers."""

from __future__ import annotations

import pytest

from tools.bench import BENCHMARKS
from tools.bench.abb_faults import bench_abb_faults

pytestmark = pytest.mark.serial  # the emulated IRC5 over loopback sockets


def test_the_fault_benchmark_times_each_fault_through_both_drivers(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert BENCHMARKS["abb-faults"] == "tools.bench.abb_faults:bench_abb_faults"
    figures = bench_abb_faults(quick=True)
    assert figures["injections"] == 5
    keys = [
        "abb_estop",
        "abb_motors_off",
        "abb_manual",
        "abb_controller_error",
        "abb_egm_estop",
        "abb_egm_motors_off",
        "abb_egm_controller_error",
    ]
    for k in keys:  # no figure is timed here, only their order
        assert 0 < figures[f"{k}_p50_ms"] <= figures[f"{k}_p99_ms"] <= figures[f"{k}_max_ms"]
    out = capsys.readouterr().out
    assert "controller fault -> driver's decoded state" in out and "abb-egm" in out
