"""`cell serve` as a user runs it: a generated token, and a job that a kill -9 interrupted."""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import stat
import subprocess
import sys
import time
from pathlib import Path

import httpx
import yaml

ENV = {k: v for k, v in os.environ.items() if k != "CELL_API_TOKEN"}


def _start(config: Path) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "serve", "--config", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    assert proc.stdout is not None
    match = None
    for _ in range(50):  # the simulator may print its own lines first
        line = proc.stdout.readline()
        match = re.search(r"listening on (http://127\.0\.0\.1:\d+)", line)
        if match or not line:
            break
    assert match, proc.stderr.read() if proc.poll() is not None else "no address printed"
    url = match.group(1)
    end = time.monotonic() + 120
    while True:
        try:
            if httpx.get(url + "/health", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        assert proc.poll() is None and time.monotonic() < end, "cell serve did not come up"
        time.sleep(0.1)


def _job_state(db: Path, job_id: str) -> str | None:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
        row = con.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()
    return None if row is None else str(row[0])


def test_serve_generates_a_token_and_a_killed_job_is_failed_on_restart(tmp_path: Path) -> None:
    db = tmp_path / "cell.db"
    token_file = tmp_path / "secret" / "api-token"
    config = tmp_path / "cell.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "api": {"port": 0, "token_file": str(token_file)},
                "store": {"path": str(db)},
            }
        )
    )
    proc, url = _start(config)
    try:
        token = token_file.read_text().strip()
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
        auth = {"Authorization": f"Bearer {token}"}
        assert httpx.get(url + "/status").status_code == 401
        assert httpx.get(url + "/status", headers=auth).json()["state"] == "idle"
        # A long job: the store says "running" while the controller works on it.
        resp = httpx.post(
            url + "/jobs", json={"steps": [{"step": "wait", "seconds": 3600}]}, headers=auth
        )
        assert resp.status_code == 202, resp.text
        job_id = resp.json()["job_id"]
        end = time.monotonic() + 60
        while _job_state(db, job_id) != "running":
            assert time.monotonic() < end
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        _, err = proc.communicate()
        assert token not in err, "the generated token is never printed"
        assert f"generated an API token into {token_file}" in err, "only where it is"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)

    proc, url = _start(config)
    try:
        job = httpx.get(url + f"/jobs/{job_id}", headers=auth).json()
        assert job["state"] == "failed"
        assert job["error"]["code"] == "INTERRUPTED"
        # the operator checks the cell first: POST /recover before anything moves again
        assert httpx.get(url + "/status", headers=auth).json()["state"] == "recovery_needed"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)
        _, err = proc.communicate()
        assert token not in err, "a token read from its file is not printed again"


def test_serve_refuses_a_bad_config_by_its_key(tmp_path: Path) -> None:
    config = tmp_path / "cell.yaml"
    config.write_text("api: {port: 99999}\n")
    out = subprocess.run(
        [sys.executable, "-m", "tools.cli", "serve", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
    )
    assert out.returncode == 2
    assert "api.port" in out.stderr


def test_accepted_connections_have_nagle_off() -> None:
    """The listening socket says TCP, so asyncio sets TCP_NODELAY on each connection.

    Otherwise a kept-alive client waits ~40 ms per answer (Nagle against delayed ACK).
    """
    import asyncio
    import socket

    from api.server import bind

    async def scenario() -> int:
        sock = bind("127.0.0.1", 0)
        seen: asyncio.Future[int] = asyncio.get_running_loop().create_future()

        def connected(_r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            s = w.get_extra_info("socket")
            seen.set_result(s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
            w.close()

        server = await asyncio.start_server(connected, sock=sock)
        _r, w = await asyncio.open_connection(*sock.getsockname()[:2])
        try:
            return await asyncio.wait_for(seen, 10.0)
        finally:
            w.close()
            server.close()
            await server.wait_closed()

    assert asyncio.run(scenario()) != 0
