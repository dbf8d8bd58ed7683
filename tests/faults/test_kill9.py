"""``cell serve`` killed with SIGKILL in the middle of a task job, as a real subprocess on a
calibrated store: after a restart the job is failed (``INTERRUPTED``), never resumed, and
the cell starts in ``recovery_needed``, and the calibration and the taught targets are as
they were (SQLite in WAL mode, ``synchronous=FULL``)."""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

pytestmark = pytest.mark.serial  # cell serve killed mid-move on the wall clock

ENV = {k: v for k, v in os.environ.items() if k != "CELL_API_TOKEN"}

_SEQUENCE = {
    "name": "visit",
    "summary": "Servo slowly to a taught target.",
    "params": {"goal": {"type": "target", "description": "where to go"}},
    "steps": [{"step": "move", "target": "${goal}", "duration_s": 6.0}],
}


def _serve(config: Path, log: Path) -> tuple[subprocess.Popen[bytes], str]:
    """Start ``cell serve`` and wait until it answers; returns it and its URL."""
    with log.open("wb") as out:  # the child keeps its own descriptor
        proc = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "serve", "--config", str(config)],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=ENV,
        )
    end = time.monotonic() + 120
    url = None
    while True:
        assert proc.poll() is None, log.read_text()
        assert time.monotonic() < end, "cell serve did not come up"
        if url is None:
            found = re.search(r"listening on (http://127\.0\.0\.1:\d+)", log.read_text())
            url = found.group(1) if found else None
        if url is not None:
            try:
                if httpx.get(url + "/health", timeout=2).status_code == 200:
                    return proc, url
            except httpx.TransportError:
                pass
        time.sleep(0.1)


def _rows(db: Path) -> dict[str, list[Any]]:
    """The calibrations and targets as stored, read-only."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
        return {
            "calibrations": con.execute("SELECT * FROM calibrations ORDER BY id").fetchall(),
            "targets": con.execute("SELECT * FROM targets ORDER BY name").fetchall(),
        }


def test_a_kill_9_mid_task_fails_the_job_and_keeps_calibration_and_targets(
    db: Path, tmp_path: Path
) -> None:
    seqs = tmp_path / "sequences"
    seqs.mkdir()
    (seqs / "visit.yaml").write_text(yaml.safe_dump(_SEQUENCE))
    token_file = tmp_path / "api-token"
    config = tmp_path / "cell.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "api": {"port": 0, "token_file": str(token_file)},
                "store": {"path": str(db)},
                "tasks": {"dirs": [str(seqs)]},
            }
        )
    )
    before = _rows(db)
    assert before["calibrations"] and before["targets"]
    proc, url = _serve(config, tmp_path / "serve-1.log")
    try:
        auth = {"Authorization": f"Bearer {token_file.read_text().strip()}"}
        cal_id = httpx.get(url + "/status", headers=auth).json()["calibration_id"]
        resp = httpx.post(
            url + "/jobs", json={"task": "visit", "params": {"goal": "a"}}, headers=auth
        )
        assert resp.status_code == 202, resp.text
        job_id = resp.json()["job_id"]
        start = httpx.get(url + "/status", headers=auth).json()["joints_deg"]
        end = time.monotonic() + 60
        while True:  # in the middle of the move: the arm is on its way
            st = httpx.get(url + "/status", headers=auth).json()
            moved = max(abs(a - b) for a, b in zip(st["joints_deg"], start, strict=True))
            moving = st["state"] == "running_task" and st["job"]["progress"]["step"] == "move"
            if moving and moved > 0.05:
                break
            assert time.monotonic() < end, f"the task did not start moving: {st['job']}"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)

    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    proc, url = _serve(config, tmp_path / "serve-2.log")
    try:
        job = httpx.get(url + f"/jobs/{job_id}", headers=auth).json()
        assert job["state"] == "failed"
        assert job["error"]["code"] == "INTERRUPTED"
        st = httpx.get(url + "/status", headers=auth).json()
        # an interrupted job: the operator checks the cell before anything moves again
        assert st["state"] == "recovery_needed" and st["calibration_id"] == cal_id
        assert httpx.get(url + "/health").json()["ready"] is False
        targets = httpx.get(url + "/targets", headers=auth).json()["targets"]
        assert [t["name"] for t in targets] == ["a"]
        assert _rows(db) == before  # the calibration and the target, byte for byte
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)
