"""A short soak (tools/bench/soak.py): repeated servo jobs on virtual time leak nothing.

The cell is the simulated one with smaller, slower cameras (320×240 at 15 Hz) and short
settles, so that a calibration and four jobs (one of warm-up) fit in the suite's budget
(about 25 s on a loaded 2-core machine); the runtime, the loop, the store and the tracker
are the real ones. So short a run shows no slow leak: it checks that the measurement and
its bounds hold. ``cell bench soak --minutes 30`` runs the long version on the default
cell, with the Python heap traced as well.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from tools.bench.runtime import stereo_cameras
from tools.bench.soak import FIXED_TABLES, SoakReport, soak

SMALL_CELL: dict[str, Any] = {
    "cameras": [dict(c, rate_hz=15.0) for c in stereo_cameras(320, 240)],
    "calibration": {"frames": 1, "teach_frames": 3, "mode": "forward"},
    "control": {"settle_s": 0.5},
}
JOBS = 3


def test_repeated_servo_jobs_keep_memory_ticks_and_store_flat(tmp_path: Path) -> None:
    lines: list[str] = []
    r: SoakReport = asyncio.run(
        soak(
            tmp_path,
            jobs=JOBS,
            warmup_jobs=1,
            move_s=0.3,
            overrides=SMALL_CELL,
            trace=False,  # tracemalloc doubles the run; the long soak traces
            say=lines.append,
        )
    )
    assert r.failed == []
    assert r.jobs == JOBS
    # memory: flat after the warm-up (the bound)
    assert r.rss_growth < 0.10, (r.rss_start, r.rss_end)
    # ticks: one per period of each job's cell time, none late, none overrun
    assert r.ticks == r.ticks_expected > 0
    assert r.overruns == 0
    assert abs(r.period_max_ms - r.period_ms) < 1e-6
    # the store: one row per job, nothing else, and about the rows' bytes
    start, end = r.store_start, r.store_end
    assert end.rows["jobs"] - start.rows["jobs"] == r.jobs
    assert {t: end.rows[t] for t in FIXED_TABLES} == {t: start.rows[t] for t in FIXED_TABLES}
    assert 0 < r.job_bytes_added <= r.store_growth + 4096
    assert r.store_growth <= 3 * r.job_bytes_added + 2 * 4096, (r.store_growth, r.job_bytes_added)
