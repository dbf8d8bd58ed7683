"""``cell bench soak``: servo jobs repeated for a long time on virtual time; nothing grows.

The simulated cell is calibrated once and taught two poses a degree apart; then servo
moves alternate between them, one job each, until the time is up. After a warm-up the run
measures what an operator would worry about in a cell left running for a shift:

- memory: the process's resident set (RSS, from ``/proc/self/statm``) and the Python
  heap allocated since the warm-up and still alive (``tracemalloc``);
- ticks: every job ran one control tick per period of its cell time, no period of the
  loop was longer than ``1/rate_hz`` and no tick overran;
- the store: only the ``jobs`` table gains rows (one per job) and the database's used
  pages grow by about the bytes of those rows, nothing else.

Figures are printed, never asserted here; ``tests/test_soak.py`` runs a short soak and
asserts them. ``cell bench soak --minutes M`` (default 30, or ``CELL_BENCH_SOAK_MINUTES``)
sets the length of the measured part.
"""

from __future__ import annotations

import asyncio
import gc
import json
import os
import sqlite3
import tempfile
import time
import tracemalloc
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cell.config import parse_config
from cell.runtime.coordinator import CellRuntime
from tools.bench import env_number

#: The two taught poses: home, and these joint offsets (deg) from it.
OFFSET_DEG = (1.0, -0.5, 0.5, 1.0, 1.0, 1.0)
#: The tables whose contents a soak of servo jobs must not change.
FIXED_TABLES = ("meta", "calibrations", "targets", "target_objects")


@dataclass
class StoreSize:
    """What the store holds: rows per table, the bytes of the job rows, the used pages."""

    rows: dict[str, int]
    job_bytes: int  # sum of the job rows' column lengths (text as UTF-8 bytes)
    used_bytes: int  # (page_count - freelist_count) * page_size, the WAL's pages included


@dataclass
class SoakReport:
    """The figures of one soak run (memory in bytes, times in seconds)."""

    warmup_jobs: int
    jobs: int  # measured jobs, after the warm-up
    failed: list[str]  # "kind id: state error" of each job that did not succeed
    wall_s: float  # the measured part, wall time
    cell_s: float  # the measured part, on the cell clock
    rss_start: int
    rss_end: int
    rss_max: int
    heap_growth: int  # tracemalloc: the traced heap at the end minus after the warm-up
    heap_peak: int  # the traced heap's peak during the measured part
    heap_top: list[str]  # the sites that grew the most (file:line +bytes)
    ticks: int  # control ticks of the measured jobs
    ticks_expected: int  # sum over jobs of round(duration_s * rate_hz)
    overruns: int
    period_max_ms: float  # the longest loop period seen (after each job)
    period_ms: float  # 1000 / rate_hz
    store_start: StoreSize
    store_end: StoreSize
    samples: list[tuple[int, float, int]] = field(default_factory=list)  # (job, wall, RSS)

    @property
    def rss_growth(self) -> float:
        """RSS at the end over RSS after the warm-up, minus one (0.05: 5 % more)."""
        return self.rss_end / self.rss_start - 1.0

    @property
    def store_growth(self) -> int:
        """Used bytes the store gained during the measured part."""
        return self.store_end.used_bytes - self.store_start.used_bytes

    @property
    def job_bytes_added(self) -> int:
        """Bytes of the job rows written during the measured part."""
        return self.store_end.job_bytes - self.store_start.job_bytes

    def figures(self) -> dict[str, Any]:
        """The report as plain data (JSON-ready), with the derived figures."""
        out = asdict(self)
        out.update(
            rss_growth=self.rss_growth,
            store_growth=self.store_growth,
            job_bytes_added=self.job_bytes_added,
        )
        return out


def rss_bytes() -> int:
    """This process's resident set size (bytes), from ``/proc/self/statm`` (Linux)."""
    with open("/proc/self/statm", encoding="ascii") as f:
        resident_pages = int(f.read().split()[1])
    return resident_pages * os.sysconf("SC_PAGE_SIZE")


def store_size(path: Path) -> StoreSize:
    """Measure the store at ``path`` through a second, read-only connection.

    The used pages are counted as SQLite sees them, the WAL's committed pages included, so
    the figure does not depend on when SQLite last checkpointed.
    """
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        rows = {
            t: int(db.execute(f"SELECT count(*) FROM {t}").fetchone()[0])
            for t in (*FIXED_TABLES, "jobs")
        }
        (job_bytes,) = db.execute(
            "SELECT coalesce(sum(length(CAST(id AS BLOB)) + 16 + length(CAST(kind AS BLOB))"
            " + length(CAST(request AS BLOB)) + length(CAST(state AS BLOB))"
            " + coalesce(length(CAST(result AS BLOB)), 0)"
            " + coalesce(length(CAST(error AS BLOB)), 0)), 0) FROM jobs"
        ).fetchone()
        pages = int(db.execute("PRAGMA page_count").fetchone()[0])
        free = int(db.execute("PRAGMA freelist_count").fetchone()[0])
        page = int(db.execute("PRAGMA page_size").fetchone()[0])
    finally:
        db.close()
    return StoreSize(rows=rows, job_bytes=int(job_bytes), used_bytes=(pages - free) * page)


def soak_config(workdir: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The raw config of a soak: the simulated cell on virtual time, its store in ``workdir``."""
    raw: dict[str, Any] = {
        "store": {"path": str(workdir / "cell.db")},
        "api": {"token_file": str(workdir / "api-token")},
        "robot": {"time": "virtual"},
        "telemetry": {"rerun": "off"},
    }
    raw.update(overrides or {})
    return raw


async def soak(
    workdir: Path,
    *,
    seconds: float | None = None,
    jobs: int | None = None,
    warmup_jobs: int = 4,
    move_s: float = 0.5,
    overrides: dict[str, Any] | None = None,
    trace: bool = True,
    say: Any = print,
) -> SoakReport:
    """Calibrate, teach two poses, then alternate servo jobs between them.

    Args:
        workdir: a folder for the store (``cell.db``).
        seconds: wall time of the measured part (after the warm-up); or
        jobs: the number of measured jobs (whichever is given; both: the first reached).
        warmup_jobs: jobs run before the measurement starts (caches, arenas, rings fill).
        move_s: the servo trajectory's duration (s, cell time); settling comes on top.
        overrides: top-level config sections replacing the soak's defaults (e.g. cameras).
        trace: follow the Python heap with ``tracemalloc`` too (it slows the run about 2×;
            without it ``heap_growth`` and ``heap_peak`` are 0).
        say: where progress lines go.
    """
    if seconds is None and jobs is None:
        raise ValueError("give seconds or jobs")
    db = workdir / "cell.db"
    rt = CellRuntime.from_config(parse_config(soak_config(workdir, overrides)))
    await rt.start()
    try:
        cal = await rt.wait_job(rt.start_calibration().id)
        if cal.state != "succeeded":
            raise RuntimeError(f"the soak's calibration {cal.state}: {cal.error}")
        await rt.jog(delta_deg=list(OFFSET_DEG))
        await rt.teach("soak-a")
        await rt.jog(delta_deg=[-x for x in OFFSET_DEG])
        await rt.teach("soak-b")
        rate_hz = rt.config.control.rate_hz
        failed: list[str] = []
        n = 0

        async def one_job() -> tuple[int, int, float]:
            nonlocal n
            rec = await rt.wait_job(
                rt.start_move(target=("soak-a", "soak-b")[n % 2], duration_s=move_s).id
            )
            n += 1
            if rec.state != "succeeded":
                failed.append(f"{rec.kind} {rec.id}: {rec.state} {rec.error}")
                return 0, 0, 0.0
            res = rec.result or {}
            loop = rt.stats.report()
            expected = round(float(res["duration_s"]) * rate_hz)
            return int(res["ticks"]), expected, float(loop.get("period_max_ms", 0.0))

        # Tracing starts before the warm-up, so that its own tables are part of the
        # baseline RSS rather than of the growth.
        if trace:
            tracemalloc.start(1)
        for _ in range(warmup_jobs):
            await one_job()
        say(f"soak: warm-up of {warmup_jobs} jobs done; measuring")
        gc.collect()
        failed.clear()
        overruns0 = rt.stats.overruns
        store0 = store_size(db)
        heap0 = tracemalloc.take_snapshot() if trace else None
        traced0 = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        rss0 = rss_max = rss_bytes()
        t0, c0 = time.perf_counter(), rt.clock.now()
        ticks = expected = measured = 0
        period_max = 0.0
        samples: list[tuple[int, float, int]] = [(0, 0.0, rss0)]
        next_line = t0 + 60.0
        while True:
            k, e, p = await one_job()
            measured += 1
            ticks, expected, period_max = ticks + k, expected + e, max(period_max, p)
            now = time.perf_counter()
            rss = rss_bytes()
            rss_max = max(rss_max, rss)
            if now >= next_line or measured % 50 == 0:
                samples.append((measured, now - t0, rss))
                say(
                    f"soak: {measured} jobs, {now - t0:6.0f} s wall, "
                    f"RSS {rss / 1e6:.1f} MB ({rss / rss0 - 1:+.1%})"
                )
                next_line = now + 60.0
            if (jobs is not None and measured >= jobs) or (
                seconds is not None and now - t0 >= seconds
            ):
                break
        wall, cell = time.perf_counter() - t0, rt.clock.now() - c0
        gc.collect()
        rss1 = rss_bytes()
        traced1, heap_peak = tracemalloc.get_traced_memory()
        top = [] if heap0 is None else tracemalloc.take_snapshot().compare_to(heap0, "lineno")[:5]
        tracemalloc.stop()
        samples.append((measured, wall, rss1))
        return SoakReport(
            warmup_jobs=warmup_jobs,
            jobs=measured,
            failed=failed,
            wall_s=wall,
            cell_s=cell,
            rss_start=rss0,
            rss_end=rss1,
            rss_max=max(rss_max, rss1),
            heap_growth=traced1 - traced0,
            heap_peak=heap_peak,
            heap_top=[f"{s.traceback[0]} {s.size_diff:+d} B" for s in top],
            ticks=ticks,
            ticks_expected=expected,
            overruns=rt.stats.overruns - overruns0,
            period_max_ms=period_max,
            period_ms=1e3 / rate_hz,
            store_start=store0,
            store_end=store_size(db),
            samples=samples,
        )
    finally:
        if tracemalloc.is_tracing():
            tracemalloc.stop()
        await rt.close()


def print_report(r: SoakReport) -> None:
    """The soak's figures, one per line, with what each should be."""
    mb = 1e6
    print(
        f"jobs           {r.jobs} measured after {r.warmup_jobs} warm-up, "
        f"{len(r.failed)} failed; {r.wall_s:.0f} s wall, {r.cell_s:.0f} s cell time"
    )
    for f in r.failed[:5]:
        print(f"  failed: {f}")
    print(
        f"RSS            {r.rss_start / mb:.1f} -> {r.rss_end / mb:.1f} MB "
        f"({r.rss_growth:+.1%}, max {r.rss_max / mb:.1f} MB)   (target < +10 %)"
    )
    per_job = r.heap_growth / max(1, r.jobs)
    print(
        f"Python heap    {r.heap_growth / 1e3:+.1f} kB still allocated since the warm-up "
        f"({per_job:+.0f} B/job), peak {r.heap_peak / 1e3:.0f} kB"
    )
    for line in r.heap_top[:3]:
        print(f"  {line}")
    print(
        f"ticks          {r.ticks} run of {r.ticks_expected} periods, {r.overruns} overruns, "
        f"longest period {r.period_max_ms:.3f} ms of {r.period_ms:.3f}   (target: none missed)"
    )
    other = {t: (r.store_start.rows[t], r.store_end.rows[t]) for t in FIXED_TABLES}
    changed = {t: v for t, v in other.items() if v[0] != v[1]} or "none"
    print(
        f"store          +{r.store_growth / 1e3:.1f} kB used for "
        f"+{r.store_end.rows['jobs'] - r.store_start.rows['jobs']} job rows of "
        f"{r.job_bytes_added / 1e3:.1f} kB; other tables changed: {changed}"
    )


def bench_soak(quick: bool = False) -> dict[str, Any]:
    """Servo jobs for ``CELL_BENCH_SOAK_MINUTES`` (default 30; 1 when ``quick``) of wall
    time after the warm-up, on the default cell (on virtual time)."""
    minutes = env_number("CELL_BENCH_SOAK_MINUTES", 1.0 if quick else 30.0)
    print(f"soak: {minutes:g} min of servo jobs on the default simulated cell, virtual time")
    with tempfile.TemporaryDirectory(prefix="cell-soak-") as tmp:
        report = asyncio.run(soak(Path(tmp), seconds=minutes * 60.0))
    print_report(report)
    figures = report.figures()
    print(json.dumps({k: figures[k] for k in ("rss_growth", "store_growth", "ticks")}))
    return figures
