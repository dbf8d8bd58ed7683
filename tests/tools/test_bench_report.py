"""``cell bench``'s report: every figure and the machine in one JSON document.

The benchmarks run for real, in their quick mode; nothing here asserts on time.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

import tools.bench as bench

# The benchmarks that take minutes at full length; each must have a quick mode.
SLOW = (
    "runtime",
    "tracker",
    "api",
    "abb",
    "noisy",
    "telemetry",
    "dice-elevation",
    "dice-scenes",
    "tasks",
    "safety",
)


def broken_benchmark() -> dict[str, Any]:
    """A benchmark that fails, to show the report records it and carries on."""
    raise RuntimeError("the camera is unplugged")


def nan_benchmark(quick: bool = False) -> dict[str, Any]:
    """A benchmark whose figures hold what JSON cannot: NaN, infinity, numpy values."""
    import numpy as np

    return {"nan": math.nan, "inf": math.inf, "arr": np.arange(3), "n": np.float64(2.5), "q": quick}


def _finite_positive(x: object) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def test_report_holds_the_machine_and_each_benchmarks_figures(tmp_path: Path) -> None:
    out = tmp_path / "bench" / "report.json"
    report = bench.run_all(["lie", "control"], quick=True, json_path=out)
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert doc["quick"] is True
    m = doc["machine"]
    assert m["cpu_model"] and m["cpu_cores_logical"] >= 1 and m["python"].count(".") == 2
    assert {"numpy", "scipy", "pybullet", "fastapi", "rerun-sdk"} <= set(m["libraries"])
    assert m["libraries"]["numpy"] == __import__("numpy").__version__
    assert m["date_utc"].endswith("+00:00")
    assert set(doc["benchmarks"]) == {"lie", "control"}
    for entry in doc["benchmarks"].values():
        assert "error" not in entry and entry["quick"] is True and entry["wall_s"] >= 0
    ctl = doc["benchmarks"]["control"]["figures"]
    for key in ("tick_us", "baseline_bare_numpy_tick_us", "ratio", "tick_cpu_us"):
        assert _finite_positive(ctl[key]), key
    assert ctl["cameras"] == 2
    for key in ("measure_us", "trajectory_sample_us", "law_step_us", "limit_command_us"):
        assert _finite_positive(ctl[key]), key
    assert math.isclose(ctl["ratio"], ctl["tick_us"] / ctl["baseline_bare_numpy_tick_us"])
    lie = doc["benchmarks"]["lie"]["figures"]
    assert _finite_positive(lie["fit_log_us"]) and _finite_positive(lie["baseline_matmul_3x3_us"])
    assert report["benchmarks"]["lie"]["figures"]["fit_log_us"] == lie["fit_log_us"]


def test_a_failing_benchmark_is_recorded_and_the_rest_still_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    here = "tests.tools.test_bench_report"
    monkeypatch.setitem(bench.BENCHMARKS, "broken", f"{here}:broken_benchmark")
    monkeypatch.setitem(bench.BENCHMARKS, "odd", f"{here}:nan_benchmark")
    out = tmp_path / "r.json"
    report = bench.run_all(["broken", "odd", "lie"], quick=True, json_path=out)
    text = out.read_text(encoding="utf-8")
    doc = json.loads(text)  # strict JSON: no NaN or Infinity tokens
    assert "NaN" not in text and "Infinity" not in text
    broken = doc["benchmarks"]["broken"]
    assert broken["error"] == "RuntimeError: the camera is unplugged"
    assert "figures" not in broken and broken["quick"] is False  # it has no quick mode
    odd = doc["benchmarks"]["odd"]["figures"]
    assert odd == {"nan": None, "inf": None, "arr": [0, 1, 2], "n": 2.5, "q": True}
    assert "figures" in doc["benchmarks"]["lie"]
    assert "error" in report["benchmarks"]["broken"]


def test_run_exits_nonzero_when_a_benchmark_fails(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    broken = "tests.tools.test_bench_report:broken_benchmark"
    monkeypatch.setitem(bench.BENCHMARKS, "broken", broken)
    assert bench.run("broken", json_path=tmp_path / "r.json") == 1
    assert bench.run("nonsense") == 2
    assert bench.run("lie", quick=True) == 0


def test_every_benchmark_resolves_and_the_slow_ones_have_a_quick_mode() -> None:
    for name in bench.BENCHMARKS:
        fn = bench.benchmark(name)
        assert callable(fn) and (fn.__doc__ or "").strip(), name
    for name in SLOW:
        assert bench.has_quick_mode(bench.benchmark(name)), name


def test_cell_bench_writes_the_json_from_the_command_line(tmp_path: Path) -> None:
    out = tmp_path / "lie.json"
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "bench", "lie", "--quick", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "fit + log, 4 points" in proc.stdout and f"wrote {out}" in proc.stdout
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert list(doc["benchmarks"]) == ["lie"] and doc["machine"]["python"]


@pytest.mark.parametrize("argv", [["lie", "--minutes", "5"], ["soak", "--minutes", "0"]])
def test_minutes_is_refused_where_it_would_do_nothing(argv: list[str]) -> None:
    # --minutes sets only the soak's length: elsewhere (or M <= 0) it is refused, not ignored
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "bench", *argv],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "--minutes M (M > 0) is for `cell bench soak` only" in proc.stderr
    assert "== bench" not in proc.stdout


def test_a_bench_knob_that_is_not_a_number_is_named_with_its_value(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("CELL_BENCH_SECONDS", "15s")
    with pytest.raises(bench.BenchSettingError, match=r"CELL_BENCH_SECONDS='15s'.*one number"):
        bench.env_number("CELL_BENCH_SECONDS", 5.0)
    monkeypatch.setenv("CELL_BENCH_SETTLE", "1, 3,nan")
    with pytest.raises(bench.BenchSettingError, match=r"CELL_BENCH_SETTLE='1, 3,nan': 'nan'"):
        bench.env_numbers("CELL_BENCH_SETTLE", "")
    monkeypatch.setenv("CELL_BENCH_SETTLE", "1, 3,6")
    assert bench.env_numbers("CELL_BENCH_SETTLE", "") == [1.0, 3.0, 6.0]
    monkeypatch.setenv("CELL_BENCH_SECONDS", " ")
    assert bench.env_number("CELL_BENCH_SECONDS", 5.0) == 5.0
    monkeypatch.delenv("CELL_BENCH_SETTLE")
    assert bench.env_numbers("CELL_BENCH_SETTLE", "") == []
    from tools.bench.runtime import _resolutions

    assert _resolutions(" 640x480, 320X240 ") == [(640, 480), (320, 240)]
    with pytest.raises(bench.BenchSettingError, match=r"'640x48o' is not a size"):
        _resolutions("640x48o")
