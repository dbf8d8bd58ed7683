"""The store's schema versions and what version 2 added: a v1 file (made with the v1 DDL,
as the cell shipped it) migrates with its calibrations and targets intact; a newer file
refuses to open; the cell's state, idempotency keys and the audit trail round-trip; writes
run on the writer thread, never on an event loop."""

from __future__ import annotations

import asyncio
import json
import sqlite3
import threading
from pathlib import Path

import pytest

from cell.core.errors import StoreUnavailable
from cell.runtime.store import SCHEMA_VERSION, Store, TargetRecord

# The schema of version 1, as cell/runtime/store.py created it (git history, before v2).
_V1_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS calibrations (
    id          TEXT PRIMARY KEY,
    created_at  REAL NOT NULL,
    cameras     TEXT NOT NULL,
    joints      TEXT NOT NULL,
    estimate    TEXT NOT NULL,
    active      INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS targets (
    name        TEXT PRIMARY KEY,
    created_at  REAL NOT NULL,
    calibration TEXT,
    cameras     TEXT NOT NULL,
    affine      TEXT NOT NULL,
    points      TEXT NOT NULL,
    joints      TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS target_objects (
    name        TEXT PRIMARY KEY,
    object      TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS jobs (
    id          TEXT PRIMARY KEY,
    created_at  REAL NOT NULL,
    updated_at  REAL NOT NULL,
    kind        TEXT NOT NULL,
    request     TEXT NOT NULL,
    state       TEXT NOT NULL,
    result      TEXT,
    error       TEXT
);
INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', '1');
"""

ESTIMATE = {"estimate": {"jacobian": [[1.5] * 6] * 12}, "reference_points": [[[1.0, 2.0]] * 4]}
POINTS = [[[10.0, 20.0], [30.0, 20.0], [30.0, 40.0], [10.0, 40.0]]]
DIE = {"kind": "dice", "label": 3, "views": {"left": {"center": [5.0, 6.0]}}}


def _v1_file(path: Path) -> None:
    """A store as version 1 left it: one active calibration, a pose target, a die target
    and a finished job."""
    con = sqlite3.connect(path, isolation_level=None)
    con.execute("PRAGMA journal_mode=WAL")
    con.executescript(_V1_SCHEMA)
    con.execute(
        "INSERT INTO calibrations VALUES ('cal1', 100.0, ?, ?, ?, 1)",
        (json.dumps(["left", "right"]), json.dumps([0.1] * 6), json.dumps(ESTIMATE)),
    )
    for name in ("pose", "at_die"):
        con.execute(
            "INSERT INTO targets VALUES (?, 101.0, 'cal1', ?, ?, ?, ?)",
            (name, json.dumps(["left"]), json.dumps([0.5] * 6), json.dumps(POINTS), "[0.2]"),
        )
    con.execute("INSERT INTO target_objects VALUES ('at_die', ?)", (json.dumps(DIE),))
    con.execute(
        "INSERT INTO jobs VALUES ('job1', 102.0, 103.0, 'move', '{}', 'succeeded', '{}', NULL)"
    )
    con.close()


def _version(path: Path) -> tuple[str, int]:
    with sqlite3.connect(path) as con:
        meta = con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0]
        return meta, con.execute("PRAGMA user_version").fetchone()[0]


def test_a_v1_store_migrates_to_the_current_version_with_its_calibrations_and_targets(
    tmp_path: Path,
) -> None:
    path = tmp_path / "v1.db"
    _v1_file(path)
    assert _version(path) == ("1", 0)
    store = Store(path)
    try:
        assert _version(path) == (str(SCHEMA_VERSION), SCHEMA_VERSION)
        cal = store.active_calibration()
        assert cal is not None and cal.id == "cal1" and cal.estimate == ESTIMATE
        assert cal.cameras == ["left", "right"] and cal.joints == [0.1] * 6
        pose, at_die = store.get_target("pose"), store.get_target("at_die")
        assert pose is not None and pose.object is None and pose.points == POINTS
        assert pose.calibration == "cal1" and pose.affine == [0.5] * 6
        assert at_die is not None and at_die.object == DIE
        job = store.get_job("job1")
        assert job is not None and job.state == "succeeded"
        # the new tables are there and usable
        assert store.cell_state().holding is False
        store.set_holding(True)
        assert store.begin_idempotent("k", "POST", "/move", "ab" * 32) is None
        store.append_audit("plc", "operator", "POST /move", {}, "202")
    finally:
        store.close()
    # Opening again migrates nothing more and keeps what v2 stored.
    again = Store(path)
    try:
        assert _version(path) == (str(SCHEMA_VERSION), SCHEMA_VERSION)
        assert again.cell_state().holding is True
        assert [t.name for t in again.list_targets()] == ["at_die", "pose"]
    finally:
        again.close()


def test_a_fresh_store_is_built_by_the_same_chain(tmp_path: Path) -> None:
    Store(tmp_path / "new.db").close()
    assert _version(tmp_path / "new.db") == (str(SCHEMA_VERSION), SCHEMA_VERSION)
    with sqlite3.connect(tmp_path / "new.db") as con:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"calibrations", "targets", "jobs", "cell_state", "idempotency", "audit"} <= tables


def test_a_store_from_a_newer_cell_refuses_to_open_and_is_left_alone(tmp_path: Path) -> None:
    path = tmp_path / "future.db"
    Store(path).close()
    with sqlite3.connect(path) as con:
        con.execute("UPDATE meta SET value = '7' WHERE key = 'schema_version'")
    with pytest.raises(StoreUnavailable) as err:
        Store(path)
    assert "has schema version 7, written by a newer cell" in err.value.message
    assert f"knows versions up to {SCHEMA_VERSION}" in err.value.message
    assert err.value.details["schema_version"] == 7
    assert _version(path) == ("7", SCHEMA_VERSION)  # not touched


@pytest.mark.serial  # a lock held against the busy timeout, on the wall clock
def test_a_failed_migration_leaves_the_v1_store_as_it_was(tmp_path: Path) -> None:
    path = tmp_path / "v1.db"
    _v1_file(path)
    locker = sqlite3.connect(path, isolation_level=None)
    locker.execute("BEGIN EXCLUSIVE")  # another program writing: the migration cannot
    try:
        with pytest.raises(StoreUnavailable, match="is locked by another program"):
            Store(path, busy_timeout_s=0.1)
    finally:
        locker.execute("ROLLBACK")
        locker.close()
    assert _version(path) == ("1", 0)
    store = Store(path)  # and it migrates once the lock is gone
    try:
        assert (
            _version(path) == (str(SCHEMA_VERSION), SCHEMA_VERSION)
            and store.active_calibration_id() == "cal1"
        )
    finally:
        store.close()


@pytest.mark.serial  # a lock held against the busy timeout, on the wall clock
def test_an_up_to_date_store_opens_while_another_program_writes(tmp_path: Path) -> None:
    path = tmp_path / "cell.db"
    Store(path).close()
    locker = sqlite3.connect(path, isolation_level=None)
    locker.execute("BEGIN EXCLUSIVE")
    try:
        store = Store(path, busy_timeout_s=0.1)
        assert store.cell_state().interrupted_job is None
        with pytest.raises(StoreUnavailable, match="is locked by another program"):
            store.set_holding(True)
        assert store.cell_state().holding is False  # the memory follows only commits
        store.close()
    finally:
        locker.execute("ROLLBACK")
        locker.close()


def test_cell_state_is_typed_remembered_and_served_from_memory(tmp_path: Path) -> None:
    path = tmp_path / "cell.db"
    store = Store(path)
    assert store.cell_state().holding is False and store.cell_state().interrupted_job is None
    assert store.set_holding(True).holding is True
    state = store.set_interrupted_job("job42")
    assert state.holding is True and state.interrupted_job == "job42"
    store.close()
    again = Store(path)
    assert again.cell_state() == state
    assert again.set_interrupted_job(None).interrupted_job is None
    assert again.set_holding(False).holding is False
    again.close()
    assert Store(path).cell_state() == type(state)(holding=False, interrupted_job=None)


def test_an_idempotency_key_is_claimed_once_and_answers_after(tmp_path: Path) -> None:
    store = Store(tmp_path / "cell.db")
    sha = "0" * 64
    assert store.begin_idempotent("key-1", "POST", "/jobs", sha) is None
    again = store.begin_idempotent("key-1", "POST", "/jobs", "f" * 64)
    assert again is not None and again.state == "in_flight" and again.body_sha256 == sha
    assert again.status_code is None and again.response is None
    done = store.finish_idempotent("key-1", 202, {"job_id": "j1"}, job_id="j1")
    assert done.state == "done" and done.status_code == 202 and done.job_id == "j1"
    assert store.get_idempotent("key-1") == done
    assert store.begin_idempotent("key-1", "POST", "/jobs", sha) == done
    assert store.get_idempotent("other") is None
    with pytest.raises(KeyError):
        store.finish_idempotent("other", 200, {})


def test_the_audit_trail_appends_newest_first(tmp_path: Path) -> None:
    store = Store(tmp_path / "cell.db")
    first = store.append_audit("plc-1", "operator", "POST /move", {"target": "a"}, "202", "k1")
    second = store.append_audit("mes", "viewer", "POST /stop", {}, "200")
    assert second.id > first.id and second.t >= first.t
    assert store.list_audit() == [second, first]
    assert store.list_audit(limit=1) == [second]
    assert first.request == {"target": "a"} and first.idempotency_key == "k1"


def test_writes_run_on_the_writer_thread_and_never_on_the_loop(tmp_path: Path) -> None:
    store = Store(tmp_path / "cell.db")
    target = TargetRecord("a", 1.0, None, ["left"], [0.0] * 6, POINTS, [0.0] * 6)

    async def scenario() -> None:
        loop_thread = threading.get_ident()
        assert await store.write(threading.get_ident) != loop_thread
        with pytest.raises(RuntimeError, match="store write on an event loop"):
            store.save_target(target)  # a write on the loop's thread is refused
        assert await store.write(store.save_target, target) == target
        assert store.get_target("a") == target  # committed when write() returned
        job = await store.write(store.insert_job, store.new_job("move", {"target": "a"}))
        assert store.get_job(job.id) == job

    asyncio.run(scenario())
    store.close()


@pytest.mark.serial  # a lock held against the busy timeout, on the wall clock
def test_the_loop_runs_on_while_a_write_waits_for_a_lock(tmp_path: Path) -> None:
    path = tmp_path / "cell.db"
    store = Store(path, busy_timeout_s=0.5)
    locker = sqlite3.connect(path, isolation_level=None)
    locker.execute("BEGIN EXCLUSIVE")

    async def scenario() -> int:
        ticks = 0

        async def tick() -> None:
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0.001)

        ticker = asyncio.get_running_loop().create_task(tick())
        await asyncio.sleep(0)  # the ticker has run once
        before = ticks
        with pytest.raises(StoreUnavailable, match="is locked by another program"):
            await store.write(store.set_holding, True)
        during = ticks - before
        ticker.cancel()
        return during

    try:
        # A write that blocked the loop would let the ticker run not once while it waited.
        assert asyncio.run(scenario()) > 0
    finally:
        locker.execute("ROLLBACK")
        locker.close()
        store.close()
