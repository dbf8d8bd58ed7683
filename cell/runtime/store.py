"""Persistence in SQLite (WAL): calibrations, taught targets and job records.

Every write is its own committed transaction, so a record that ``save_*`` returned is on disk
and survives a restart or a ``kill -9``. WAL mode lets the API read while the runtime writes.
The store is used from one thread at a time per connection; the runtime owns one ``Store``.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cell.core.errors import StoreUnavailable

SCHEMA_VERSION = 1

#: How long a write waits for another program's lock on the database (s), by default.
BUSY_TIMEOUT_S = 5.0

# SQLite's primary result codes (the low byte of an extended one) that say why a write failed.
_SQLITE_BUSY, _SQLITE_LOCKED, _SQLITE_READONLY, _SQLITE_IOERR, _SQLITE_FULL = 5, 6, 8, 10, 13

_SCHEMA = """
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

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")

# The cameras' background references (grayscale PNG) taken at calibration, and the cameras
# found moved since (cell.runtime.camera_guard). Tables of their own, created idempotently:
# a store of any schema version gains them on open, and nothing else reads them.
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


class Store:
    """The cell's SQLite database. Open with a path, or ``":memory:"`` for a throwaway.

    A read or write that SQLite cannot do (another program holds the lock beyond
    ``busy_timeout_s`` seconds, the disk is full or read-only, a write fails) raises
    ``StoreUnavailable`` with a sentence saying what to do; the transaction is rolled back,
    so nothing is half-written and what was stored before stays as it was.
    """

    def __init__(self, path: str | Path, *, busy_timeout_s: float = BUSY_TIMEOUT_S) -> None:
        self.path = str(path)
        self.busy_timeout_s = busy_timeout_s
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(
            self.path, timeout=busy_timeout_s, check_same_thread=False, isolation_level=None
        )
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        # FULL: a committed row reaches the disk before the call returns (kill -9 safe).
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)  # idempotent; executescript commits on its own
        self._db.executescript(_CAMERA_SCHEMA)
        with self._tx() as db:
            db.execute(
                "INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', ?)",
                (str(SCHEMA_VERSION),),
            )

    def close(self) -> None:
        """Close the database."""
        with self._lock:
            self._db.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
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
        with self._lock:
            try:
                return list(self._db.execute(sql, args).fetchall())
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
        return rec

    def active_calibration(self) -> CalibrationRecord | None:
        """The calibration in use, or None before the first one."""
        rows = self._query("SELECT * FROM calibrations WHERE active = 1")
        return _calibration(rows[0]) if rows else None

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

    def create_job(self, kind: str, request: dict[str, Any]) -> JobRecord:
        """Record a new job in state ``queued``."""
        now = time.time()
        job = JobRecord(uuid.uuid4().hex[:12], now, now, kind, request, "queued", None, None)
        with self._tx() as db:
            db.execute(
                "INSERT INTO jobs (id, created_at, updated_at, kind, request, state)"
                " VALUES (?, ?, ?, ?, ?, 'queued')",
                (job.id, now, now, kind, json.dumps(request)),
            )
        return job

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
