"""``cell bench safety``, shortened: every condition runs and reports its figures."""

from __future__ import annotations

import pytest

from tools.bench import BENCHMARKS
from tools.bench.safety import PARTS, bench_safety

pytestmark = pytest.mark.serial  # a wall-time cell and load generators: latency


def test_the_stop_benchmark_measures_every_condition(capsys: pytest.CaptureFixture[str]) -> None:
    assert BENCHMARKS["safety"] == "tools.bench.safety:bench_safety"
    assert PARTS[0][0] == "stop"
    figures = bench_safety(stops=2)
    stop = figures["stop"]
    assert set(stop) == {"idle", "status_load", "bad_token_flood", "bad_token_flood_same_client"}
    for key, got in stop.items():
        assert got["stops"] == 2, key
        # each stop's arrival precedes the driver's stop, which precedes the answer
        assert 0 < got["p50_ms"] <= got["p99_ms"] <= got["max_ms"], key
        assert got["max_ms"] < got["round_trip_max_ms"], key
    # the loads ran: /status answered 200 to its client, the flood was locked out
    assert int(stop["status_load"]["load"]["codes"].get("200", 0)) > 0
    flood = stop["bad_token_flood"]["load"]["codes"]
    assert int(flood.get("429", 0)) > 0 and "200" not in flood
    out = capsys.readouterr().out
    assert "POST /stop, request arrival at the server -> the driver's stop called" in out
