"""SQLite persistence: records survive a restart and a kill -9."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cell.runtime.store import Store, TargetRecord

ESTIMATE = {"J": [[1.0] * 6] * 12, "sigma": [0.1] * 12, "diagnostics": {"condition": 12.5}}


def test_calibration_roundtrip_and_active(tmp_path: Path) -> None:
    store = Store(tmp_path / "cell.db")
    first = store.save_calibration(["left", "right"], [0.0] * 6, ESTIMATE)
    second = store.save_calibration(["left"], [0.1] * 6, {"J": [[2.0] * 6] * 6})
    active = store.active_calibration()
    assert active is not None and active.id == second.id
    assert store.get_calibration(first.id) == first.__class__(**{**first.__dict__, "active": False})
    assert [c.id for c in store.list_calibrations()] == [second.id, first.id]


def test_survives_restart(tmp_path: Path) -> None:
    path = tmp_path / "cell.db"
    store = Store(path)
    cal = store.save_calibration(["left", "right"], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], ESTIMATE)
    store.save_target(
        TargetRecord("above_dice", 1.0, cal.id, ["left"], [1.0] * 6, [[[0.0, 0.0]] * 4], [0.0] * 6)
    )
    job = store.create_job("move", {"target": "above_dice"})
    store.update_job(job.id, "succeeded", result={"residual_px": 0.05})
    store.close()

    again = Store(path)
    restored = again.active_calibration()
    assert restored is not None
    assert restored.estimate == ESTIMATE and restored.joints == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    target = again.get_target("above_dice")
    assert target is not None and target.calibration == cal.id
    done = again.get_job(job.id)
    assert done is not None and done.state == "succeeded" and done.result == {"residual_px": 0.05}


def test_targets_replace_and_delete(tmp_path: Path) -> None:
    store = Store(tmp_path / "cell.db")
    t = TargetRecord("a", 1.0, None, ["left"], [0.0] * 6, [[[0.0, 0.0]] * 4], [0.0] * 6)
    store.save_target(t)
    store.save_target(TargetRecord("a", 2.0, None, ["left"], [1.0] * 6, t.points, t.joints))
    assert [x.affine for x in store.list_targets()] == [[1.0] * 6]
    assert store.delete_target("a") is True
    assert store.delete_target("a") is False
    assert store.get_target("a") is None


def test_interrupted_jobs_are_failed_not_resumed(tmp_path: Path) -> None:
    store = Store(tmp_path / "cell.db")
    running = store.create_job("move", {})
    store.update_job(running.id, "running")
    queued = store.create_job("calibrate", {})
    done = store.create_job("move", {})
    store.update_job(done.id, "succeeded", result={})
    assert sorted(store.fail_interrupted_jobs()) == sorted([running.id, queued.id])
    failed = store.get_job(running.id)
    assert failed is not None and failed.state == "failed"
    assert failed.error is not None and failed.error["code"] == "INTERRUPTED"
    still = store.get_job(done.id)
    assert still is not None and still.state == "succeeded"


def test_unknown_job_state_is_refused(tmp_path: Path) -> None:
    store = Store(tmp_path / "cell.db")
    job = store.create_job("move", {})
    with pytest.raises(ValueError, match="unknown job state"):
        store.update_job(job.id, "exploded")


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")
def test_survives_kill_9(tmp_path: Path) -> None:
    path = tmp_path / "cell.db"
    # The child saves one calibration, says so, then writes jobs until it is killed.
    child = textwrap.dedent(
        f"""
        import sys
        from cell.runtime.store import Store
        s = Store({str(path)!r})
        s.save_calibration(["left", "right"], [0.0] * 6, {{"J": [[3.0] * 6] * 12}})
        print("saved", flush=True)
        i = 0
        while True:
            s.create_job("move", {{"i": i}})
            i += 1
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "saved"
    time.sleep(0.3)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL

    store = Store(path)
    cal = store.active_calibration()
    assert cal is not None and cal.estimate == {"J": [[3.0] * 6] * 12}
    jobs = store.list_jobs(limit=1_000_000)
    assert jobs, "jobs committed before the kill are there"
    # Every job that made it to disk is whole: committed rows are never torn.
    assert all(j.request.keys() == {"i"} for j in jobs)
    assert sorted(j.request["i"] for j in jobs) == list(range(len(jobs)))
