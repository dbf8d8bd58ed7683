"""The database cannot be written: locked by another program (a second connection holding
an exclusive lock, through the real API server), or the disk full (a subprocess whose file
size limit, RLIMIT_FSIZE, stops SQLite's writes at the OS, and SQLite's own page limit).
Each answers ``STORE_UNAVAILABLE`` (503) with a sentence that says what to do, nothing
moves, and what was stored before is intact."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest

from cell.runtime.coordinator import CellRuntime
from cell.runtime.store import BUSY_TIMEOUT_S
from tests.api.conftest import cell_config, error_of, start_server

pytestmark = pytest.mark.serial  # a lock held against the store's busy timeout, on the wall clock

_CHILD = textwrap.dedent(
    """
    import dataclasses, json, resource, signal, sys
    from cell.core.errors import StoreUnavailable
    from cell.runtime.store import Store

    store = Store(sys.argv[1])
    a = store.get_target("a")
    out = {}

    def attempt(what, fn):
        try:
            fn()
        except StoreUnavailable as exc:
            out[what] = {"code": exc.code, "message": exc.message, "details": exc.details}
        else:
            out[what] = None

    # SQLite's page limit: the database may not grow (SQLITE_FULL).
    pages = store._db.execute("PRAGMA page_count").fetchone()[0]
    store._db.execute(f"PRAGMA max_page_count = {pages}")
    big = dataclasses.replace(a, name="big", affine=[0.5] * 20000)
    attempt("page_limit", lambda: store.save_target(big))
    store._db.execute("PRAGMA max_page_count = 1073741823")
    # The OS refuses to let the files grow: EFBIG, as a full disk gives ENOSPC.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write error instead of the signal
    resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
    attempt("file_size", lambda: store.save_target(dataclasses.replace(a, name="b")))
    attempt("job", lambda: store.create_job("move", {"target": "a"}))
    print(json.dumps(out))
    """
)


def _stored(db: Path) -> dict[str, Any]:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        return {
            table: con.execute(f"SELECT * FROM {table} ORDER BY 1").fetchall()
            for table in ("calibrations", "targets", "jobs")
        }


def test_a_locked_database_answers_503_with_what_to_do_and_loses_nothing(
    db: Path, tmp_path: Path
) -> None:
    assert db == tmp_path / "cell.db"  # where cell_config puts the store
    srv = start_server(
        cell_config(tmp_path, store={"busy_timeout_s": 0.2}, calibration={"teach_frames": 5})
    )
    locker = sqlite3.connect(db, isolation_level=None)
    try:
        target_a = srv.get("/targets/a").json()
        joints = srv.get("/sim/truth").json()["joints_deg"]
        before = _stored(db)
        locker.execute("BEGIN EXCLUSIVE")  # another program writing, and not letting go
        for path, body in (("/teach", {"name": "b"}), ("/move", {"target": "a"})):
            resp = srv.post(path, json=body)
            assert resp.status_code == 503, resp.text
            err = error_of(resp)
            assert err["code"] == "STORE_UNAVAILABLE", path
            assert "is locked by another program" in err["message"]
            assert "nothing was written" in err["message"] and "retry" in err["message"]
            assert err["details"]["path"] == str(db)
        st = srv.get("/status").json()  # reading still works (WAL)
        assert st["state"] == "idle" and st["job"] is None
        assert srv.get("/sim/truth").json()["joints_deg"] == joints  # nothing moved
        locker.execute("ROLLBACK")
        assert _stored(db) == before
        # The lock gone, the same request succeeds and the old target is as it was.
        assert srv.post("/teach", json={"name": "b"}).status_code == 200
        names = [t["name"] for t in srv.get("/targets").json()["targets"]]
        assert names == ["a", "b"]
        assert srv.get("/targets/a").json() == target_a
    finally:
        locker.close()
        srv.client.close()
        srv.thread.stop()


def test_a_locked_store_refuses_jobs_within_a_second_and_stop_status_health_answer(
    db: Path, tmp_path: Path
) -> None:
    srv = start_server(cell_config(tmp_path))  # the default busy timeout
    locker = sqlite3.connect(db, isolation_level=None)
    try:
        joints = srv.get("/sim/truth").json()["joints_deg"]
        jobs = srv.get("/jobs").json()["jobs"]
        calibration = srv.get("/status").json()["calibration_id"]
        assert calibration is not None
        locker.execute("BEGIN EXCLUSIVE")  # another program writing, and not letting go
        steps = {"steps": [{"step": "move", "target": "a", "duration_s": 1.0}]}
        for path, body in (("/calibrate", None), ("/jobs", steps)):
            t0 = time.monotonic()
            resp = srv.post(path, json=body)
            waited = time.monotonic() - t0
            assert resp.status_code == 503, resp.text
            err = error_of(resp)
            assert err["code"] == "STORE_UNAVAILABLE", path
            assert f"(waited {BUSY_TIMEOUT_S:g} s)" in err["message"]
            assert waited < 5.0  # the busy timeout is 0.5 s; loose against a loaded machine
            # /status, /health and the job list answer from memory or WAL reads
            st = srv.get("/status").json()
            assert st["state"] == "idle" and st["job"] is None, path
            assert st["calibration_id"] == calibration
            assert srv.get("/health").json()["ready"] is True
            assert srv.get("/jobs").json()["jobs"] == jobs  # the refused job was never made
        assert srv.get("/sim/truth").json()["joints_deg"] == joints  # nothing moved
        # /stop halts the cell while the store is still locked, and so does /reset clear it
        stop = srv.post("/stop", json={"reason": "store test"})
        assert stop.status_code == 200 and stop.json()["state"] == "halted"
        assert srv.get("/health").json()["ready"] is False
        assert srv.post("/reset").status_code == 200
    finally:
        locker.close()
        srv.client.close()
        srv.thread.stop()


def test_stop_status_and_health_answer_while_a_jobs_record_waits_on_the_store(
    db: Path, tmp_path: Path
) -> None:
    srv = start_server(cell_config(tmp_path))
    rt: CellRuntime = srv.thread.app.state.runtime
    # The store's writer thread held up, as by a disk that takes its time: every write
    # queued behind this waits until the test lets it go.
    gate = threading.Event()
    held = rt.store.submit(gate.wait, 60.0)
    pool = ThreadPoolExecutor(1)
    try:
        joints = srv.get("/sim/truth").json()["joints_deg"]
        pending = pool.submit(srv.post, "/calibrate")
        end = time.monotonic() + 60.0
        while (st := srv.get("/status").json())["job"] is None:  # /status answers meanwhile
            assert time.monotonic() < end, "the calibrate request never arrived"
            time.sleep(0.02)
        job_id = st["job"]["id"]
        assert st["state"] == "idle"  # the job does not start before its record commits
        assert srv.get("/health").status_code == 200
        busy = srv.post("/calibrate")  # the job holds the cell from its request on
        assert busy.status_code == 409 and error_of(busy)["code"] == "BUSY"
        assert not pending.done()  # no 202 before the record is committed
        stop = srv.post("/stop", json={"reason": "store test"})  # never waits on the store
        assert stop.status_code == 200 and stop.json()["state"] == "halted"
        assert not pending.done() and not held.done()
        gate.set()
        accepted = pending.result(timeout=60)
        assert accepted.status_code == 202, accepted.text
        assert accepted.json()["job_id"] == job_id
        job = srv.wait_job(job_id, timeout_s=60)
        assert job["state"] == "cancelled"  # halted before it could move
        assert srv.get("/sim/truth").json()["joints_deg"] == joints
        assert srv.post("/reset").status_code == 200
    finally:
        gate.set()
        pool.shutdown(wait=True)
        srv.client.close()
        srv.thread.stop()


def test_a_full_disk_fails_the_write_with_what_to_do_and_keeps_the_rows(
    db: Path, tmp_path: Path
) -> None:
    before = _stored(db)
    run = subprocess.run(
        [sys.executable, "-c", _CHILD, str(db)], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    full = out["page_limit"]
    assert full is not None and full["code"] == "STORE_UNAVAILABLE"
    assert full["message"].startswith(f"the disk holding the cell's database {db} is full")
    assert "Free space on it" in full["message"] and "nothing was written" in full["message"]
    for what in ("file_size", "job"):
        err = out[what]
        assert err is not None and err["code"] == "STORE_UNAVAILABLE", what
        assert err["details"]["sqlite_error"].startswith("SQLITE_IOERR")
        assert "the disk is full" in err["message"] and "Free space" in err["message"]
        assert "nothing was written" in err["message"]
    assert _stored(db) == before  # the rows that were there, and nothing half-written
    # With room again, the same write goes through.
    from cell.runtime.store import Store

    store = Store(db)
    try:
        a = store.get_target("a")
        assert a is not None
        store.create_job("move", {"target": "a"})
    finally:
        store.close()
