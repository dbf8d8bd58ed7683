"""Persistence in SQLite (WAL): calibrations, taught targets, job records, the cell's own
state (``holding``, ``interrupted_job``), idempotency keys and the audit trail.

Every write is its own committed transaction, so a record that a write returned is on disk
and survives a restart or a ``kill -9``. WAL mode lets reads go on while a write waits for
a lock. The event loop never writes: it hands each write to the store's one writer thread
(:meth:`Store.write`) and awaits its commit; a write attempted on a thread that runs an
event loop raises ``RuntimeError``. Reads use a second connection, so a read never queues
behind a write that waits for another program's lock. What ``/status`` shows (the active
calibration's id, the cell's state) is kept in memory, refreshed by the writers, so it
never waits on the database.

The schema is versioned (``meta.schema_version``, mirrored in ``PRAGMA user_version``):
opening an older store migrates it, step by step, in one transaction; a store written by a
newer cell refuses to open.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

from cell.core.errors import StoreUnavailable

SCHEMA_VERSION = 3

#: How long a write waits for another program's lock on the database (s), by default: a
#: locked store answers 503 within a second, and starts nothing.
BUSY_TIMEOUT_S = 0.5

# SQLite's primary result codes (the low byte of an extended one) that say why a write failed.
_SQLITE_BUSY, _SQLITE_LOCKED, _SQLITE_READONLY, _SQLITE_IOERR, _SQLITE_FULL = 5, 6, 8, 10, 13

_P = ParamSpec("_P")
_T = TypeVar("_T")

# Version 1: calibrations, targets, target objects, jobs (the tables as they were first
# shipped; a fresh store is built by running every step from here).
_V1 = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS calibrations (
    id          TEXT PRIMARY KEY,
    created_at  REAL NOT NULL,
    cameras     TEXT NOT NULL,      -- JSON list of camera names, in stacking order
    joints      TEXT NOT NULL,      -- JSON list, the joint pose (rad) where it was taken
    estimate    TEXT NOT NULL,      -- JSON: J, sigma, diagnostics, reference points
    active      INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS targets (
    name        TEXT PRIMARY KEY,
    created_at  REAL NOT NULL,
    calibration TEXT,               -- the calibration whose reference image it is relative to
    cameras     TEXT NOT NULL,      -- JSON list of camera names
    affine      TEXT NOT NULL,      -- JSON list, 6k algebra coordinates
    points      TEXT NOT NULL,      -- JSON: per camera 4x2 marker points (px)
    joints      TEXT NOT NULL       -- JSON list, joint pose (rad) when taught
);
CREATE TABLE IF NOT EXISTS target_objects (
    name        TEXT PRIMARY KEY,   -- the target taught at an object (a die)
    object      TEXT NOT NULL       -- JSON: the object's image per camera when taught
);
CREATE TABLE IF NOT EXISTS jobs (
    id          TEXT PRIMARY KEY,
    created_at  REAL NOT NULL,
    updated_at  REAL NOT NULL,
    kind        TEXT NOT NULL,
    request     TEXT NOT NULL,      -- JSON
    state       TEXT NOT NULL,      -- queued | running | succeeded | failed | cancelled
    result      TEXT,               -- JSON
    error       TEXT                -- JSON {code, message, details}
);
"""

# Version 2: the cell's own state across restarts, idempotency keys, the audit trail.
_V2 = """
CREATE TABLE IF NOT EXISTS cell_state (
    key         TEXT PRIMARY KEY,   -- holding | interrupted_job
    value       TEXT NOT NULL       -- JSON
);
CREATE TABLE IF NOT EXISTS idempotency (
    key           TEXT PRIMARY KEY,
    method        TEXT NOT NULL,
    path          TEXT NOT NULL,
    body_sha256   TEXT NOT NULL,    -- hex digest of the request body
    status_code   INTEGER,          -- the answer, once there is one
    response_json TEXT,
    job_id        TEXT,
    created_at    REAL NOT NULL,
    state         TEXT NOT NULL CHECK (state IN ('in_flight', 'done'))
);
CREATE TABLE IF NOT EXISTS audit (
    id              INTEGER PRIMARY KEY AUTOINCREMENT,
    t               REAL NOT NULL,  -- Unix time (s)
    who             TEXT NOT NULL,
    role            TEXT NOT NULL,
    action          TEXT NOT NULL,
    request_json    TEXT NOT NULL,
    outcome         TEXT NOT NULL,
    idempotency_key TEXT
);
"""

#: The migration chain: (the version a step reaches, its DDL), in order. A store at version
#: v runs every step above v; add a step here (never edit one) to change the schema.
_CAMERA_SCHEMA = """
CREATE TABLE IF NOT EXISTS camera_reference (
    calibration_id TEXT NOT NULL,
    camera         TEXT NOT NULL,
    width          INTEGER NOT NULL,  -- the camera's full resolution (px)
    height         INTEGER NOT NULL,
    image          BLOB NOT NULL,     -- PNG, gray, at most 640 px wide
    created_at     REAL NOT NULL,
    PRIMARY KEY (calibration_id, camera)
);
CREATE TABLE IF NOT EXISTS camera_moved (
    camera         TEXT PRIMARY KEY,
    calibration_id TEXT NOT NULL,     -- the calibration it invalidated
    dx_px          REAL,              -- NULL: the background no longer matched at all
    dy_px          REAL,
    detected_at    REAL NOT NULL      -- Unix time (s); older targets of it are invalid
);
"""

MIGRATIONS: tuple[tuple[int, str], ...] = ((1, _V1), (2, _V2), (3, _CAMERA_SCHEMA))
assert MIGRATIONS[-1][0] == SCHEMA_VERSION

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")

# The cameras' background references (grayscale PNG) taken at calibration, and the cameras
# found moved since (cell.runtime.camera_guard). Tables of their own, created idempotently:
# a store of any schema version gains them on open, and nothing else reads them.


@dataclass(frozen=True)
class CalibrationRecord:
    """A stored Jacobian calibration.

    Attributes:
        id: unique id.
        created_at: Unix time (s).
        cameras: camera names in the order their rows are stacked in J.
        joints: joint pose (rad) where the test movements started.
        estimate: the serialised Jacobian estimate (J, σ, diagnostics, reference points).
        active: this is the calibration the controller uses.
    """

    id: str
    created_at: float
    cameras: list[str]
    joints: list[float]
    estimate: dict[str, Any]
    active: bool


@dataclass(frozen=True)
class TargetRecord:
    """A taught target: the marker's affine pose per camera, relative to the reference.

    Attributes:
        name: the operator's name for it.
        created_at: Unix time (s).
        calibration: id of the calibration whose reference image it is relative to.
        cameras: camera names, in stacking order.
        affine: 6k algebra coordinates (px for translations, rad or ln-scale otherwise).
        points: per camera, the 4×2 marker points (px) seen when it was taught.
        joints: the joint pose (rad) when it was taught (for the record, never for control).
        object: for a target taught by showing at an object (thesis §3.2), that object's
            image per camera (a die: ``{"kind": "dice", "label", "color", "views": {camera:
            {"center", "corners", "edge", "top_area_px"}}}``, px); None for a pose.
    """

    name: str
    created_at: float
    calibration: str | None
    cameras: list[str]
    affine: list[float]
    points: list[list[list[float]]]
    joints: list[float]
    object: dict[str, Any] | None = None


@dataclass(frozen=True)
class JobRecord:
    """A job: what was asked, where it stands and how it ended.

    Attributes:
        id: unique id.
        created_at, updated_at: Unix times (s).
        kind: ``calibrate``, ``move``, ``steps`` or a task name.
        request: the request as received.
        state: one of ``queued``, ``running``, ``succeeded``, ``failed``, ``cancelled``.
        result: the outcome, when it succeeded.
        error: ``{code, message, details}``, when it failed or was cancelled.
    """

    id: str
    created_at: float
    updated_at: float
    kind: str
    request: dict[str, Any]
    state: str
    result: dict[str, Any] | None
    error: dict[str, Any] | None


@dataclass(frozen=True)
class CellStateRecord:
    """What the cell must remember across a restart (item 8's recovery reads it).

    Attributes:
        holding: the gripper holds a part (persisted before the lift that depends on it).
        interrupted_job: id of the job a stop or a crash interrupted while it ran, until the
            operator has recovered the cell; None when there is none.
    """

    holding: bool = False
    interrupted_job: str | None = None


@dataclass(frozen=True)
class IdempotencyRecord:
    """A request's idempotency key and, once answered, its answer.

    Attributes:
        key: the client's key.
        method, path: the request it came with.
        body_sha256: hex SHA-256 of that request's body (a reuse with another body differs).
        status_code, response: the answer (HTTP status, JSON body), None while in flight.
        job_id: the job it started, if any.
        created_at: Unix time (s).
        state: ``in_flight`` or ``done``.
    """

    key: str
    method: str
    path: str
    body_sha256: str
    status_code: int | None
    response: Any
    job_id: str | None
    created_at: float
    state: str


@dataclass(frozen=True)
class AuditRecord:
    """One entry of the audit trail: who asked for what, and how it ended.

    Attributes:
        id: increasing with time.
        t: Unix time (s).
        who, role: the client and its role.
        action: what was asked (a route, a command).
        request: the request as received (JSON).
        outcome: how it ended (a status, an error code).
        idempotency_key: the request's key, if it had one.
    """

    id: int
    t: float
    who: str
    role: str
    action: str
    request: Any
    outcome: str
    idempotency_key: str | None


class Store:
    """The cell's SQLite database. Open with a path, or ``":memory:"`` for a throwaway.

    A read or write that SQLite cannot do (another program holds the lock beyond
    ``busy_timeout_s`` seconds, the disk is full or read-only, a write fails) raises
    ``StoreUnavailable`` with a sentence saying what to do; the transaction is rolled back,
    so nothing is half-written and what was stored before stays as it was. Opening a store
    older than :data:`SCHEMA_VERSION` migrates it; a newer one raises ``StoreUnavailable``.

    The methods are synchronous (for tools, tests and threads). Code on an event loop calls
    the writing ones through :meth:`write`, which runs them on the store's writer thread.
    """

    def __init__(self, path: str | Path, *, busy_timeout_s: float = BUSY_TIMEOUT_S) -> None:
        self.path = str(path)
        self.busy_timeout_s = busy_timeout_s
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()  # the writing connection's
        self._db = self._connect()
        self._db.execute("PRAGMA journal_mode=WAL")
        # FULL: a committed row reaches the disk before the call returns (kill -9 safe).
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._migrate()
        if self.path == ":memory:":
            # a second connection would open another, empty database
            self._rdb, self._rlock = self._db, self._lock
        else:
            self._rdb, self._rlock = self._connect(), threading.Lock()
            self._rdb.execute("PRAGMA query_only=ON")
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cell-store-writer")
        # What /status reads, kept here by the writers (never read from the file then).
        self._active: sqlite3.Row | None = None
        self._state = CellStateRecord()
        self._load_caches()

    def _connect(self) -> sqlite3.Connection:
        db = sqlite3.connect(
            self.path, timeout=self.busy_timeout_s, check_same_thread=False, isolation_level=None
        )
        db.row_factory = sqlite3.Row
        return db

    def _version(self) -> int:
        """The schema version stored in the file; 0 for a new (empty) one."""
        has_meta = self._db.execute(
            "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'meta'"
        ).fetchone()
        if has_meta is None:
            return 0
        row = self._db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        return 0 if row is None else int(row[0])

    def _migrate(self) -> None:
        """Bring the file to :data:`SCHEMA_VERSION`, every step in one transaction (so a
        failed migration leaves the store as it was). An up-to-date store takes no write
        lock here, so it opens while another program holds one."""
        try:
            version = self._version()
        except sqlite3.OperationalError as exc:
            raise self._unavailable(exc) from exc
        if version > SCHEMA_VERSION:
            raise self._too_new(version)
        if version == SCHEMA_VERSION:
            return
        with self._tx(opening=True) as db:  # at start-up, before any request is served
            version = self._version()  # another process may have migrated it meanwhile
            if version > SCHEMA_VERSION:
                raise self._too_new(version)
            for reaches, ddl in MIGRATIONS:
                if reaches > version:
                    # execute(), not executescript(): that would commit half-way
                    for statement in _statements(ddl):
                        db.execute(statement)
            db.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES ('schema_version', ?)",
                (str(SCHEMA_VERSION),),
            )
            db.execute(f"PRAGMA user_version = {SCHEMA_VERSION:d}")

    def _too_new(self, version: int) -> StoreUnavailable:
        return StoreUnavailable(
            f"the cell's database {self.path} has schema version {version}, written by a "
            f"newer cell; this one knows versions up to {SCHEMA_VERSION} and does not open "
            "it. Run the newer cell, or set store.path to another file",
            path=self.path,
            schema_version=version,
            supported=SCHEMA_VERSION,
        )

    def _load_caches(self) -> None:
        rows = self._query("SELECT * FROM calibrations WHERE active = 1")
        self._active = rows[0] if rows else None
        values = {r["key"]: json.loads(r["value"]) for r in self._query("SELECT * FROM cell_state")}
        self._state = CellStateRecord(
            holding=bool(values.get("holding", False)),
            interrupted_job=values.get("interrupted_job"),
        )

    def close(self) -> None:
        """Finish the writes handed to the writer thread, then close the database."""
        self._writer.shutdown(wait=True)
        with self._lock:
            self._db.close()
        if self._rdb is not self._db:
            with self._rlock:
                self._rdb.close()

    # --- off the event loop ----------------------------------------------------------------

    def submit(self, fn: Callable[_P, _T], *args: _P.args, **kwargs: _P.kwargs) -> Future[_T]:
        """Run ``fn`` (a method of this store) on the store's writer thread; writes run
        there one after another, in the order submitted."""
        return self._writer.submit(fn, *args, **kwargs)

    async def write(self, fn: Callable[_P, _T], *args: _P.args, **kwargs: _P.kwargs) -> _T:
        """Run ``fn`` on the writer thread and wait, without blocking the event loop, until
        it has returned (its transaction committed) or raised (``StoreUnavailable``).

        Example: ``job = await store.write(store.insert_job, job)``.
        """
        loop = asyncio.get_running_loop()
        return await asyncio.wrap_future(self.submit(fn, *args, **kwargs), loop=loop)

    async def drain(self) -> None:
        """Wait until every write submitted so far has ended."""
        await self.write(_nothing)

    @contextmanager
    def _tx(self, *, opening: bool = False) -> Iterator[sqlite3.Connection]:
        if not opening and _on_event_loop():
            # a write here would block every request for up to busy_timeout_s
            raise RuntimeError(
                "a store write on an event loop's thread; use `await store.write(...)`"
            )
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
            except sqlite3.OperationalError as exc:
                raise self._unavailable(exc) from exc
            try:
                yield self._db
                self._db.execute("COMMIT")
            except BaseException as exc:
                # SQLite may have rolled back itself (an I/O error does): a failing ROLLBACK
                # must not hide the error that made it necessary.
                with contextlib.suppress(sqlite3.Error):
                    self._db.execute("ROLLBACK")
                if isinstance(exc, sqlite3.OperationalError):
                    raise self._unavailable(exc) from exc
                raise

    def _query(self, sql: str, args: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        with self._rlock:
            try:
                return list(self._rdb.execute(sql, args).fetchall())
            except sqlite3.OperationalError as exc:
                raise self._unavailable(exc) from exc

    def _unavailable(self, exc: sqlite3.OperationalError) -> StoreUnavailable:
        """The operator's sentence for what SQLite refused."""
        code = (getattr(exc, "sqlite_errorcode", None) or 0) & 0xFF
        where = f"the cell's database {self.path}"
        if code in (_SQLITE_BUSY, _SQLITE_LOCKED):
            what = (
                f"{where} is locked by another program (waited {self.busy_timeout_s:g} s); "
                "nothing was written. Close whatever holds it open for writing (an sqlite3 "
                "shell, a backup, a second cell serve on the same store.path) and retry"
            )
        elif code == _SQLITE_FULL:
            what = (
                f"the disk holding {where} is full; nothing was written. Free space on it "
                "(or move store.path to a disk with room) and retry"
            )
        elif code == _SQLITE_IOERR:
            what = (
                f"writing {where} failed ({exc}): the disk is full, a file-size limit was "
                "reached or the disk is failing; nothing was written. Free space or check "
                "the disk, then retry"
            )
        elif code == _SQLITE_READONLY:
            what = (
                f"{where} is read-only; nothing was written. Make the file and its folder "
                "writable for the user that runs the cell, then restart it"
            )
        else:
            what = f"{where} failed: {exc}; nothing was written. Check the file and its disk"
        return StoreUnavailable(
            what, path=self.path, sqlite_error=getattr(exc, "sqlite_errorname", str(exc))
        )

    # --- calibrations ----------------------------------------------------------------------

    def save_calibration(
        self, cameras: list[str], joints: list[float], estimate: dict[str, Any]
    ) -> CalibrationRecord:
        """Store a new calibration and make it the active one."""
        rec = CalibrationRecord(
            id=uuid.uuid4().hex[:12],
            created_at=time.time(),
            cameras=list(cameras),
            joints=[float(x) for x in joints],
            estimate=estimate,
            active=True,
        )
        with self._tx() as db:
            db.execute("UPDATE calibrations SET active = 0 WHERE active = 1")
            db.execute(
                "INSERT INTO calibrations (id, created_at, cameras, joints, estimate, active)"
                " VALUES (?, ?, ?, ?, ?, 1)",
                (
                    rec.id,
                    rec.created_at,
                    json.dumps(rec.cameras),
                    json.dumps(rec.joints),
                    json.dumps(estimate),
                ),
            )
            row = db.execute("SELECT * FROM calibrations WHERE id = ?", (rec.id,)).fetchone()
        self._active = row  # committed: what readers of the cache see from now on
        return rec

    def active_calibration(self) -> CalibrationRecord | None:
        """The calibration in use, or None before the first one: from memory (the last one
        this store saved, or the file's at opening), so reading it never waits on the
        database. Each call returns a fresh copy."""
        row = self._active
        return None if row is None else _calibration(row)

    def active_calibration_id(self) -> str | None:
        """The id of the calibration in use (from memory, as :meth:`active_calibration`)."""
        row = self._active
        return None if row is None else str(row["id"])

    def get_calibration(self, cal_id: str) -> CalibrationRecord | None:
        """A calibration by id."""
        rows = self._query("SELECT * FROM calibrations WHERE id = ?", (cal_id,))
        return _calibration(rows[0]) if rows else None

    def list_calibrations(self) -> list[CalibrationRecord]:
        """All calibrations, newest first."""
        rows = self._query("SELECT * FROM calibrations ORDER BY created_at DESC")
        return [_calibration(r) for r in rows]

    # --- taught targets --------------------------------------------------------------------

    def save_target(self, target: TargetRecord) -> TargetRecord:
        """Store a taught target, replacing one of the same name."""
        with self._tx() as db:
            db.execute(
                "INSERT OR REPLACE INTO targets"
                " (name, created_at, calibration, cameras, affine, points, joints)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    target.name,
                    target.created_at,
                    target.calibration,
                    json.dumps(target.cameras),
                    json.dumps(target.affine),
                    json.dumps(target.points),
                    json.dumps(target.joints),
                ),
            )
            db.execute("DELETE FROM target_objects WHERE name = ?", (target.name,))
            if target.object is not None:
                db.execute(
                    "INSERT INTO target_objects (name, object) VALUES (?, ?)",
                    (target.name, json.dumps(target.object)),
                )
        return target

    def get_target(self, name: str) -> TargetRecord | None:
        """A taught target by name."""
        rows = self._query(_TARGETS + " WHERE t.name = ?", (name,))
        return _target(rows[0]) if rows else None

    def list_targets(self) -> list[TargetRecord]:
        """All taught targets, by name."""
        return [_target(r) for r in self._query(_TARGETS + " ORDER BY t.name")]

    def delete_target(self, name: str) -> bool:
        """Delete a taught target; False when there was none of that name."""
        with self._tx() as db:
            cur = db.execute("DELETE FROM targets WHERE name = ?", (name,))
            db.execute("DELETE FROM target_objects WHERE name = ?", (name,))
            return cur.rowcount > 0

    # --- jobs ------------------------------------------------------------------------------

    @staticmethod
    def new_job(kind: str, request: dict[str, Any]) -> JobRecord:
        """A new job record in state ``queued``, not yet stored (see :meth:`insert_job`)."""
        now = time.time()
        return JobRecord(uuid.uuid4().hex[:12], now, now, kind, request, "queued", None, None)

    def insert_job(self, job: JobRecord) -> JobRecord:
        """Store a record made by :meth:`new_job`; committed when this returns."""
        with self._tx() as db:
            db.execute(
                "INSERT INTO jobs (id, created_at, updated_at, kind, request, state)"
                " VALUES (?, ?, ?, ?, ?, 'queued')",
                (job.id, job.created_at, job.updated_at, job.kind, json.dumps(job.request)),
            )
        return job

    def create_job(self, kind: str, request: dict[str, Any]) -> JobRecord:
        """Record a new job in state ``queued``."""
        return self.insert_job(self.new_job(kind, request))

    def update_job(
        self,
        job_id: str,
        state: str,
        result: dict[str, Any] | None = None,
        error: dict[str, Any] | None = None,
    ) -> JobRecord:
        """Move a job to ``state``, recording its result or error."""
        if state not in JOB_STATES:
            raise ValueError(f"unknown job state {state!r}")
        with self._tx() as db:
            db.execute(
                "UPDATE jobs SET state = ?, updated_at = ?, result = ?, error = ? WHERE id = ?",
                (
                    state,
                    time.time(),
                    None if result is None else json.dumps(result),
                    None if error is None else json.dumps(error),
                    job_id,
                ),
            )
        job = self.get_job(job_id)
        if job is None:
            raise KeyError(job_id)
        return job

    def get_job(self, job_id: str) -> JobRecord | None:
        """A job by id."""
        rows = self._query("SELECT * FROM jobs WHERE id = ?", (job_id,))
        return _job(rows[0]) if rows else None

    def list_jobs(self, limit: int = 100) -> list[JobRecord]:
        """The newest jobs first, at most ``limit``."""
        rows = self._query(
            "SELECT * FROM jobs ORDER BY created_at DESC, rowid DESC LIMIT ?", (limit,)
        )
        return [_job(r) for r in rows]

    # --- camera references and moves (cell.runtime.camera_guard) -------------------------

    def save_camera_reference(
        self, calibration_id: str, camera: str, width: int, height: int, png: bytes
    ) -> None:
        """Store a camera's background reference (PNG bytes) for a calibration."""
        with self._tx() as db:
            db.execute(
                "INSERT OR REPLACE INTO camera_reference"
                " (calibration_id, camera, width, height, image, created_at)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                (calibration_id, camera, int(width), int(height), png, time.time()),
            )

    def camera_reference(self, camera: str) -> tuple[str, int, int, bytes] | None:
        """The newest background reference of a camera: (calibration id, width, height,
        PNG bytes), or None."""
        rows = self._query(
            "SELECT * FROM camera_reference WHERE camera = ? ORDER BY created_at DESC LIMIT 1",
            (camera,),
        )
        if not rows:
            return None
        r = rows[0]
        return r["calibration_id"], r["width"], r["height"], bytes(r["image"])

    def mark_camera_moved(
        self, camera: str, calibration_id: str, dx_px: float | None, dy_px: float | None
    ) -> float:
        """Record that ``camera`` moved (by (dx, dy) px, None: unknown); returns the time
        (Unix, s) it was recorded at."""
        t = time.time()
        with self._tx() as db:
            db.execute(
                "INSERT OR REPLACE INTO camera_moved"
                " (camera, calibration_id, dx_px, dy_px, detected_at) VALUES (?, ?, ?, ?, ?)",
                (camera, calibration_id, dx_px, dy_px, t),
            )
        return t

    def camera_moves(self) -> dict[str, tuple[str, float | None, float | None, float]]:
        """Every camera recorded moved: camera -> (calibration id, dx, dy, detected at)."""
        rows = self._query("SELECT * FROM camera_moved")
        return {
            r["camera"]: (r["calibration_id"], r["dx_px"], r["dy_px"], r["detected_at"])
            for r in rows
        }

    def fail_interrupted_jobs(self) -> list[str]:
        """Mark jobs left queued or running by a crash as failed; returns their ids.

        Called at start-up: an interrupted job is never resumed silently.
        """
        error = json.dumps(
            {
                "code": "INTERRUPTED",
                "message": "the controller stopped while this job was active; it was not resumed",
                "details": {},
            }
        )
        with self._tx() as db:
            ids = [
                r["id"]
                for r in db.execute("SELECT id FROM jobs WHERE state IN ('queued', 'running')")
            ]
            db.execute(
                "UPDATE jobs SET state = 'failed', error = ?, updated_at = ?"
                " WHERE state IN ('queued', 'running')",
                (error, time.time()),
            )
        return ids

    # --- the cell's own state --------------------------------------------------------------

    def cell_state(self) -> CellStateRecord:
        """``holding`` and ``interrupted_job``, from memory (kept by :meth:`set_holding` and
        :meth:`set_interrupted_job`, read from the file at opening): never waits."""
        return self._state

    def set_holding(self, holding: bool) -> CellStateRecord:
        """Record whether the gripper holds a part; committed when this returns."""
        self._put_state("holding", bool(holding))
        self._state = CellStateRecord(bool(holding), self._state.interrupted_job)
        return self._state

    def set_interrupted_job(self, job_id: str | None) -> CellStateRecord:
        """Record the job a stop or a crash interrupted (None: recovered); committed when
        this returns."""
        self._put_state("interrupted_job", job_id)
        self._state = CellStateRecord(self._state.holding, job_id)
        return self._state

    def _put_state(self, key: str, value: Any) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT OR REPLACE INTO cell_state (key, value) VALUES (?, ?)",
                (key, json.dumps(value)),
            )

    # --- idempotency keys ------------------------------------------------------------------

    def begin_idempotent(
        self, key: str, method: str, path: str, body_sha256: str
    ) -> IdempotencyRecord | None:
        """Claim ``key`` for a request (state ``in_flight``); None when it was new. When the
        key was used before, nothing is written and its record is returned: the caller
        answers from it (or refuses a reuse with another request)."""
        now = time.time()
        with self._tx() as db:
            row = db.execute("SELECT * FROM idempotency WHERE key = ?", (key,)).fetchone()
            if row is not None:
                return _idempotency(row)
            db.execute(
                "INSERT INTO idempotency (key, method, path, body_sha256, created_at, state)"
                " VALUES (?, ?, ?, ?, ?, 'in_flight')",
                (key, method, path, body_sha256, now),
            )
        return None

    def finish_idempotent(
        self, key: str, status_code: int, response: Any, job_id: str | None = None
    ) -> IdempotencyRecord:
        """Record the answer to the request that claimed ``key`` (state ``done``).

        Raises:
            KeyError: no request claimed ``key``.
        """
        with self._tx() as db:
            cur = db.execute(
                "UPDATE idempotency SET status_code = ?, response_json = ?, job_id = ?,"
                " state = 'done' WHERE key = ?",
                (int(status_code), json.dumps(response), job_id, key),
            )
            if cur.rowcount == 0:
                raise KeyError(key)
            row = db.execute("SELECT * FROM idempotency WHERE key = ?", (key,)).fetchone()
        return _idempotency(row)

    def get_idempotent(self, key: str) -> IdempotencyRecord | None:
        """The record of an idempotency key, or None."""
        rows = self._query("SELECT * FROM idempotency WHERE key = ?", (key,))
        return _idempotency(rows[0]) if rows else None

    # --- audit trail -----------------------------------------------------------------------

    def append_audit(
        self,
        who: str,
        role: str,
        action: str,
        request: Any,
        outcome: str,
        idempotency_key: str | None = None,
    ) -> AuditRecord:
        """Append an entry to the audit trail (entries are never changed or removed)."""
        t = time.time()
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO audit (t, who, role, action, request_json, outcome,"
                " idempotency_key) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (t, who, role, action, json.dumps(request), outcome, idempotency_key),
            )
            entry_id = cur.lastrowid
        assert entry_id is not None  # an INSERT into a rowid table always gives one
        return AuditRecord(entry_id, t, who, role, action, request, outcome, idempotency_key)

    def list_audit(self, limit: int = 100) -> list[AuditRecord]:
        """The newest audit entries first, at most ``limit``."""
        rows = self._query("SELECT * FROM audit ORDER BY id DESC LIMIT ?", (limit,))
        return [_audit(r) for r in rows]


def _nothing() -> None:
    """A write that writes nothing (:meth:`Store.drain` waits for it)."""


def _on_event_loop() -> bool:
    """Whether this thread is running an asyncio event loop now."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return False
    return True


def _statements(ddl: str) -> list[str]:
    """The statements of a DDL script (no triggers, so ``;`` ends each one)."""
    lines = [line.split("--", 1)[0] for line in ddl.splitlines()]
    return [st.strip() for st in "\n".join(lines).split(";") if st.strip()]


def _idempotency(r: sqlite3.Row) -> IdempotencyRecord:
    return IdempotencyRecord(
        key=r["key"],
        method=r["method"],
        path=r["path"],
        body_sha256=r["body_sha256"],
        status_code=r["status_code"],
        response=None if r["response_json"] is None else json.loads(r["response_json"]),
        job_id=r["job_id"],
        created_at=r["created_at"],
        state=r["state"],
    )


def _audit(r: sqlite3.Row) -> AuditRecord:
    return AuditRecord(
        id=r["id"],
        t=r["t"],
        who=r["who"],
        role=r["role"],
        action=r["action"],
        request=json.loads(r["request_json"]),
        outcome=r["outcome"],
        idempotency_key=r["idempotency_key"],
    )


def _calibration(r: sqlite3.Row) -> CalibrationRecord:
    return CalibrationRecord(
        id=r["id"],
        created_at=r["created_at"],
        cameras=json.loads(r["cameras"]),
        joints=json.loads(r["joints"]),
        estimate=json.loads(r["estimate"]),
        active=bool(r["active"]),
    )


_TARGETS = "SELECT t.*, o.object FROM targets t LEFT JOIN target_objects o ON o.name = t.name"


def _target(r: sqlite3.Row) -> TargetRecord:
    return TargetRecord(
        name=r["name"],
        created_at=r["created_at"],
        calibration=r["calibration"],
        cameras=json.loads(r["cameras"]),
        affine=json.loads(r["affine"]),
        points=json.loads(r["points"]),
        joints=json.loads(r["joints"]),
        object=None if r["object"] is None else json.loads(r["object"]),
    )


def _job(r: sqlite3.Row) -> JobRecord:
    return JobRecord(
        id=r["id"],
        created_at=r["created_at"],
        updated_at=r["updated_at"],
        kind=r["kind"],
        request=json.loads(r["request"]),
        state=r["state"],
        result=None if r["result"] is None else json.loads(r["result"]),
        error=None if r["error"] is None else json.loads(r["error"]),
    )
