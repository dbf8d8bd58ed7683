"""``cell experiments --quick``, run as a user runs it: the report and the JSON are complete
and every plot is a PNG. Whether the results come out well is the full run's business."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tools.experiments.base import EXPERIMENTS, jsonable

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Every registered experiment is in this build and must have run (the runner would report
# a missing module as "not in this build").
OPTIONAL: set[str] = set()


def _strict(text: str) -> Any:
    def refuse(name: str) -> None:
        raise ValueError(f"results.json holds {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any, str]:
    out = tmp_path_factory.mktemp("experiments")
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "experiments", "--out", str(out), "--quick"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    doc = _strict((out / "results.json").read_text(encoding="utf-8"))
    return out, doc, (out / "report.md").read_text(encoding="utf-8")


def test_every_registered_experiment_is_in_the_json(quick_run: tuple[Path, Any, str]) -> None:
    _, doc, _ = quick_run
    assert doc["quick"] is True
    assert doc["wall_s"] > 0
    assert {"cpu", "cores", "python", "numpy"} <= set(doc["machine"])
    keys = [e["key"] for e in doc["experiments"]]
    assert keys == list(EXPERIMENTS)
    for e in doc["experiments"]:
        assert not e["measured_summary"].startswith("failed"), e["notes"]
        if e["key"] in OPTIONAL and e["measured_summary"] == "not in this build":
            continue
        for field in ("title", "thesis_ref", "thesis_claim", "measured_summary", "method"):
            assert isinstance(e[field], str) and e[field].strip() not in ("", "-"), field
        assert e["agrees"] in (True, False, None)
        assert e["columns"] and e["rows"], e["key"]
        assert all(len(row) == len(e["columns"]) for row in e["rows"]), e["key"]
        assert e["figures"] and isinstance(e["data"], dict) and e["data"], e["key"]
        assert e["wall_s"] > 0


def test_every_plot_is_a_png(quick_run: tuple[Path, Any, str]) -> None:
    out, doc, _ = quick_run
    figures = [f for e in doc["experiments"] for f in e["figures"]]
    assert figures and len(set(figures)) == len(figures)
    for f in figures:
        assert (out / f).read_bytes()[:8] == PNG_MAGIC, f


def test_the_report_shows_each_claim_result_table_and_plot(
    quick_run: tuple[Path, Any, str],
) -> None:
    _, doc, report = quick_run
    assert "| experiment | thesis | thesis's claim | measured here | agrees |" in report
    for e in doc["experiments"]:
        assert f"## {e['title']}" in report
        assert e["thesis_claim"] in report
        for f in e["figures"]:
            assert f"]({f})" in report
        if e["columns"]:
            assert "| " + " | ".join(e["columns"]) + " |" in report


def test_jsonable_leaves_strict_json() -> None:
    import numpy as np

    value = {"a": np.float64(1.5), "b": np.arange(3), "c": [math.nan, math.inf, 2.0], 3: (1,)}
    assert jsonable(value) == {"a": 1.5, "b": [0, 1, 2], "c": [None, None, 2.0], "3": [1]}
    _strict(json.dumps(jsonable(value), allow_nan=False))
