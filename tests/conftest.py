"""Fixtures shared by the test packages.

One calibration per test session: the test movements take ~20 s of simulated time, so the
runtime, task and API tests share one calibrated store and each copies it. The tests whose
assertions do not depend on the image's resolution share a second one, made with the
cameras at 320×240 (``small_db``: a third of the rendering, which is most of a test's time).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import settings

from cell.runtime.coordinator import CellRuntime
from tests.cell.runtime.simcell import SMALL_CAMERAS, run, truth
from tools.bench.runtime import TEACH_DELTA_DEG

# Speed is measured by benchmarks, not by hypothesis's per-example deadline, which flakes
# on a shared 2-core machine.
settings.register_profile("cell", deadline=None)
settings.load_profile("cell")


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

    out = run(calibrate, db, cameras, render_workers=True)
    (db.parent / "target_pose.npy").write_bytes(np.asarray(out["pose"]).tobytes())
    return db


@pytest.fixture(scope="session")
def calibrated_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store holding one calibration at home and a taught target 'a'."""
    return _calibrated(tmp_path_factory.mktemp("cal") / "cell.db", None)


@pytest.fixture(scope="session")
def small_calibrated_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """:func:`calibrated_db` with the cameras at 320×240 (``simcell.SMALL_CAMERAS``): run
    its copies with those cameras."""
    return _calibrated(tmp_path_factory.mktemp("cal-small") / "cell.db", SMALL_CAMERAS)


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
