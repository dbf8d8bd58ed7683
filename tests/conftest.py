"""Fixtures shared by the test packages.

One calibration per test session: the test movements take ~20 s of simulated time, so the
runtime, task and API tests share one calibrated store and each copies it. The tests whose
assertions do not depend on the image's resolution share a second one, made with the
cameras at 320×240 (``small_db``: a third of the rendering, which is most of a test's time).

``make test`` runs the suite in two passes, the tests marked ``serial`` (those that depend
on the wall clock) on their own after the others on two processes (pytest-xdist); both
passes and both processes share each calibration (``CELL_TEST_SHARED``, :func:`_shared`).
"""

from __future__ import annotations

import fcntl
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import settings

from cell.runtime.coordinator import CellRuntime
from tests.cell.runtime.simcell import RENDER_WORKERS, SMALL_CAMERAS, run, truth
from tools.bench.runtime import TEACH_DELTA_DEG

# Speed is measured by benchmarks, not by hypothesis's per-example deadline, which flakes
# on a shared 2-core machine.
settings.register_profile("cell", deadline=None)
settings.load_profile("cell")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """In a pytest-xdist worker (``make test``), the test files that hold a test marked
    ``slow`` first (a stable sort, the same in every worker): the workers are handed whole
    files in this order (``--dist loadfile --no-loadscope-reorder``), so the longest files
    start first instead of last, beside an idle worker. Other runs keep the usual order."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        slow = {item.path for item in items if item.get_closest_marker("slow")}
        items.sort(key=lambda item: item.path not in slow)


def _calibrated(db: Path, cameras: list[dict[str, Any]] | None) -> Path:
    """Calibrate the built-in cell (with ``cameras``, if given) at home into ``db``, and
    teach target 'a' ``TEACH_DELTA_DEG`` away, the arm back home; the taught tool pose is
    saved beside the store (``simcell.target_pose``)."""

    async def calibrate(rt: CellRuntime) -> dict[str, Any]:
        job = rt.start_calibration()
        rec = await rt.wait_job(job.id)
        assert rec.state == "succeeded", rec.error
        await rt.jog(delta_deg=list(TEACH_DELTA_DEG))
        seen = truth(rt)
        await rt.teach("a")
        await rt.jog(delta_deg=[-x for x in TEACH_DELTA_DEG])
        return {"pose": seen["tool_pose"].tolist(), "result": rec.result}

    out = run(calibrate, db, cameras, render_workers=RENDER_WORKERS)
    (db.parent / "target_pose.npy").write_bytes(np.asarray(out["pose"]).tobytes())
    return db


def _shared(
    tmp_path_factory: pytest.TempPathFactory, name: str, make: Callable[[Path], Path]
) -> Path:
    """``make(dir / name / "cell.db")``, made once for all the processes of this run: under
    ``CELL_TEST_SHARED`` when set (``make test``'s two passes), else beside the pytest-xdist
    workers' own temporary directories, else in this session's. The first process to ask
    makes it under a lock; the others wait for it and use what it made. The tests use
    copies (``db``, ``small_db``, ``copy_store``), never the store itself."""
    if os.environ.get("CELL_TEST_SHARED"):
        root = Path(os.environ["CELL_TEST_SHARED"])
    elif os.environ.get("PYTEST_XDIST_WORKER"):
        root = tmp_path_factory.getbasetemp().parent
    else:
        root = tmp_path_factory.getbasetemp()
    where = root / name
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (where / "done").exists():
            shutil.rmtree(where, ignore_errors=True)  # an earlier try that failed
            where.mkdir(parents=True)
            make(where / "cell.db")
            (where / "done").touch()
    return where / "cell.db"


@pytest.fixture(scope="session")
def calibrated_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store holding one calibration at home and a taught target 'a'."""
    return _shared(tmp_path_factory, "cal", lambda db: _calibrated(db, None))


@pytest.fixture(scope="session")
def small_calibrated_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """:func:`calibrated_db` with the cameras at 320×240 (``simcell.SMALL_CAMERAS``): run
    its copies with those cameras."""
    return _shared(tmp_path_factory, "cal-small", lambda db: _calibrated(db, SMALL_CAMERAS))


@pytest.fixture
def db(calibrated_db: Path, tmp_path: Path) -> Path:
    """A copy of the calibrated store for one test."""
    copy = tmp_path / "cell.db"
    shutil.copy(calibrated_db, copy)
    return copy


@pytest.fixture
def small_db(small_calibrated_db: Path, tmp_path: Path) -> Path:
    """A copy of the 320×240 calibrated store for one test (run it with ``SMALL_CAMERAS``)."""
    copy = tmp_path / "cell.db"
    shutil.copy(small_calibrated_db, copy)
    return copy
