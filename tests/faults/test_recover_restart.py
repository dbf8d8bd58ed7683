"""``cell serve`` stopped mid-job, as a real subprocess on the simulated cell (wall time,
small cameras, no calibration: nothing here servos): killed with -9 while a job holds a
die, and stopped with SIGTERM, systemd's stop, while a job moves the arm. Either way the
restarted cell is in ``recovery_needed`` until ``POST /recover``."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

from cell.runtime.store import Store
from tests.cell.runtime.simcell import SMALL_CAMERAS
from tests.faults.test_kill9 import _serve

pytestmark = pytest.mark.serial  # cell serve on the wall clock, killed mid-job


def _config(tmp: Path) -> tuple[Path, Path]:
    """The cell's config file and its token file."""
    token_file = tmp / "api-token"
    config = tmp / "cell.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "api": {"port": 0, "token_file": str(token_file)},
                "store": {"path": str(tmp / "cell.db")},
                "robot": {"time": "wall"},
                "cameras": SMALL_CAMERAS,
            }
        )
    )
    return config, token_file


def _auth(token_file: Path) -> dict[str, str]:
    return {"Authorization": f"Bearer {token_file.read_text().strip()}"}


def _wait_for(url: str, auth: dict[str, str], done: Any, what: str) -> dict[str, Any]:
    """Poll /status until ``done(status)``; returns that status."""
    end = time.monotonic() + 90
    while True:
        st: dict[str, Any] = httpx.get(url + "/status", headers=auth).json()
        if done(st):
            return st
        assert time.monotonic() < end, f"{what}: {st['state']}, {st['job']}"
        time.sleep(0.05)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)


def _stored(tmp: Path, job_id: str) -> tuple[Any, Any]:
    """The job's record and the cell's state as committed to the store file."""
    store = Store(tmp / "cell.db")
    try:
        return store.get_job(job_id), store.cell_state()
    finally:
        store.close()


def test_a_kill_9_while_holding_a_die_restarts_in_recovery_until_released(
    tmp_path: Path,
) -> None:
    config, token_file = _config(tmp_path)
    proc, url = _serve(config, tmp_path / "serve-1.log")
    try:
        auth = _auth(token_file)
        dice = httpx.get(url + "/sim/truth", headers=auth).json()["dice"]
        die = next(d for _, d in sorted(dice.items()) if d["grasp_joints_deg"] is not None)
        steps = [
            {"step": "jog", "joints_deg": die["approach_joints_deg"]},
            {"step": "jog", "joints_deg": die["grasp_joints_deg"]},
            {"step": "grip", "closed": True},
            {"step": "jog", "joints_deg": die["approach_joints_deg"]},
            {"step": "wait", "seconds": 600},
        ]
        resp = httpx.post(url + "/jobs", json={"steps": steps}, headers=auth)
        assert resp.status_code == 202, resp.text
        job_id = resp.json()["job_id"]
        st = _wait_for(
            url,
            auth,
            lambda st: st["job"] is not None and st["job"]["progress"].get("step") == 5,
            "the job did not lift the die",
        )
        assert st["holding"] is True
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    record, held = _stored(tmp_path, job_id)
    assert record.state == "running" and held.holding is True  # as the kill left them

    proc, url = _serve(config, tmp_path / "serve-2.log")
    try:
        health = httpx.get(url + "/health").json()
        assert health["ready"] is False and health["state"] == "recovery_needed"
        job = httpx.get(url + f"/jobs/{job_id}", headers=auth).json()
        assert job["state"] == "failed" and job["error"]["code"] == "INTERRUPTED"
        again = httpx.post(url + "/jobs", json={"steps": steps[:1]}, headers=auth)
        assert again.status_code == 409, again.text
        assert again.json()["error"]["code"] == "RECOVERY_NEEDED"
        assert job_id in again.json()["error"]["message"]
        jog = httpx.post(url + "/jog", json={"delta_deg": [0, -2, 0, 0, 0, 0]}, headers=auth)
        assert jog.status_code == 200, jog.text
        assert httpx.get(url + "/status", headers=auth).json()["state"] == "recovery_needed"
        # the restarted simulator's gripper: closed on the operator's word only
        assert httpx.post(url + "/grip", json={"closed": True}, headers=auth).status_code == 409
        resp = httpx.post(url + "/recover", json={"release": True}, headers=auth)
        assert resp.status_code == 200, resp.text
        assert resp.json() == {"state": "idle", "holding": False, "gripper_closed": False}
        assert httpx.get(url + "/health").json()["ready"] is True
    finally:
        _stop(proc)
    _, held = _stored(tmp_path, job_id)
    assert held.holding is False and held.interrupted_job is None


def test_sigterm_mid_job_holds_the_robot_fails_the_job_and_restarts_in_recovery(
    tmp_path: Path,
) -> None:
    config, token_file = _config(tmp_path)
    log = tmp_path / "serve-1.log"
    proc, url = _serve(config, log)
    turn = 60.0  # deg of the base joint: 3.75 s at the default 30 deg/s
    try:
        auth = _auth(token_file)
        start = httpx.get(url + "/status", headers=auth).json()["joints_deg"][0]
        steps = [{"step": "jog", "delta_deg": [turn, 0, 0, 0, 0, 0]}]
        resp = httpx.post(url + "/jobs", json={"steps": steps}, headers=auth)
        assert resp.status_code == 202, resp.text
        job_id = resp.json()["job_id"]
        _wait_for(
            url,
            auth,
            lambda st: st["state"] == "running_task" and st["joints_deg"][0] - start > 2.0,
            "the jog did not start moving",
        )
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == -signal.SIGTERM  # uvicorn re-raises it once it has stopped
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert "SIGTERM: holding the robot" in log.read_text()
    record, held = _stored(tmp_path, job_id)
    assert record.state == "failed"
    assert record.error["code"] == "SHUTDOWN"
    assert record.error["message"] == "the cell controller was stopped (SIGTERM) mid-job"
    at = record.error["details"]["joints_deg"][0] - start
    assert 2.0 < at < turn - 1.0, at  # held on the way: the jog never finished
    assert held.interrupted_job == job_id and held.holding is False

    proc, url = _serve(config, tmp_path / "serve-2.log")
    try:
        st = httpx.get(url + "/status", headers=auth).json()
        assert st["state"] == "recovery_needed"
        assert httpx.get(url + f"/jobs/{job_id}", headers=auth).json()["state"] == "failed"
        resp = httpx.post(url + "/recover", json={"release": False}, headers=auth)
        assert resp.status_code == 200, resp.text
        assert resp.json()["state"] == "idle"
    finally:
        _stop(proc)
