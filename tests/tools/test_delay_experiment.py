"""The delay experiment of ``cell experiments`` (tools/experiments/delay.py), quick run."""

from __future__ import annotations

import json
from pathlib import Path

from tools.experiments.base import EXPERIMENTS, Context, jsonable
from tools.experiments.delay import run


def test_the_quick_delay_experiment_writes_its_table_and_plots(tmp_path: Path) -> None:
    assert EXPERIMENTS["delay"] == "tools.experiments.delay:run"
    res = run(Context(out_dir=tmp_path, quick=True))
    assert res.key == "delay" and res.agrees is None
    assert len(res.rows) == 2 and all(len(r) == len(res.columns) for r in res.rows)
    assert [(r[0], r[2]) for r in res.rows] == [("geometry", 0), ("geometry", 3)]
    for name in res.figures:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    runs = json.loads(json.dumps(jsonable(res.data)))
    assert {(r["delay_frames"], r["compensated"]) for r in runs["runs"]} == {
        (0, False),
        (0, True),
        (3, False),
        (3, True),
    }
    assert all(len(r["errors_px"]) == 150 for r in runs["runs"])  # every tick of the ramp
    assert runs["runtime_runs"] == []  # the end-to-end rows are the full run's
