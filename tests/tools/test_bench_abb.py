"""``cell bench abb``, shortened: the EGM loop and its baseline run and report their figures."""

from __future__ import annotations

import pytest

from tools.bench import BENCHMARKS
from tools.bench.abb import bench_abb

pytestmark = pytest.mark.serial  # the link benchmarks measure latency


def test_the_egm_benchmark_runs_the_loop_and_its_baseline(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert BENCHMARKS["abb"] == "tools.bench.abb:bench_abb"
    figures = bench_abb(duration_s=1.0, baseline_s=0.5, loaded_s=0)
    # 250 cycles a second, each answered or counted as missed; no figure is timed here
    assert 200 <= figures["cycles"] <= 260
    assert 0 <= figures["missed_cycles"] < figures["cycles"]
    assert figures["stale_seqno"] == 0
    assert 0 < figures["reply_p50_us"] <= figures["reply_p99_us"] <= figures["reply_max_us"]
    assert figures["baseline_cycles"] == 125
    out = capsys.readouterr().out
    assert "reply latency p50 / p99" in out and "baseline: bare UDP echo" in out
