"""The ``cell`` command line, run as a user would run it."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from cell.config import parse_config
from tests.api.conftest import TOKEN, Server, small_cell_config, start_server
from tools.local import DEFAULT_TOKEN_FILE


def _cell(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_bench_lie_prints_figures() -> None:
    out = _cell("bench", "lie")
    assert out.returncode == 0, out.stderr
    assert "fit + log, 4 points" in out.stdout and "µs/call" in out.stdout


def test_unknown_command_is_refused() -> None:
    out = _cell("bench", "nonsense")
    assert out.returncode == 2
    assert "invalid choice" in out.stderr


# --- the client commands, against a real server ---------------------------------------------


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A real API server (uvicorn in a thread) on the simulated cell, on virtual time: its
    cameras at 320×240 and a short teach, as the commands' precision is not under test."""
    config = small_cell_config(tmp_path_factory.mktemp("cli"), calibration={"teach_frames": 30})
    server = start_server(config)
    yield server
    server.client.close()
    server.thread.stop()


def _client(
    srv: Server | None, *args: str, env: dict[str, str] | None = None, cwd: Path | None = None
) -> subprocess.CompletedProcess[str]:
    """`cell ARGS` with --url and --token for ``srv`` (none when ``srv`` is None), and
    CELL_URL / CELL_API_TOKEN only from ``env``."""
    base = {k: v for k, v in os.environ.items() if k not in ("CELL_URL", "CELL_API_TOKEN")}
    flags = [] if srv is None else ["--url", srv.url, "--token", TOKEN]
    root = str(Path(__file__).resolve().parents[2])
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args, *flags],
        capture_output=True,
        text=True,
        timeout=300,
        env={**base, "PYTHONPATH": root, **(env or {})},
        cwd=cwd,
    )


def _joints(srv: Server) -> list[float]:
    joints: list[float] = srv.get("/status").json()["joints_deg"]
    return joints


def test_a_jog_lasts_between_invocations(srv: Server) -> None:
    before = _joints(srv)
    for _ in range(2):
        out = _client(srv, "jog", "--delta", "2,0,0,0,0,-3")
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout)["joints_deg"][0] == pytest.approx(_joints(srv)[0], abs=1e-9)
    status = _client(srv, "status")
    assert status.returncode == 0, status.stderr
    after = json.loads(status.stdout)["joints_deg"]
    assert after[0] == pytest.approx(before[0] + 4.0, abs=0.05)
    assert after[5] == pytest.approx(before[5] - 6.0, abs=0.05)
    assert after[1:5] == pytest.approx(before[1:5], abs=0.05)
    back = _client(srv, "jog", "--joints", ",".join(f"{x:.6f}" for x in before))
    assert back.returncode == 0, back.stderr
    assert _joints(srv) == pytest.approx(before, abs=0.05)


def test_url_and_token_from_the_environment(srv: Server) -> None:
    out = _client(None, "status", env={"CELL_URL": srv.url, "CELL_API_TOKEN": TOKEN})
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["state"] == "idle"


def test_the_token_from_the_servers_token_file(srv: Server, tmp_path: Path) -> None:
    assert parse_config({}).api.token_file == DEFAULT_TOKEN_FILE
    (tmp_path / "var").mkdir()
    (tmp_path / DEFAULT_TOKEN_FILE).write_text(TOKEN + "\n")
    out = _client(None, "status", env={"CELL_URL": srv.url}, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    missing = _client(None, "status", env={"CELL_URL": srv.url}, cwd=tmp_path / "var")
    assert missing.returncode == 2
    assert missing.stderr.startswith("cell status: no API token: give --token")


def test_no_server_is_one_line_and_exit_2(tmp_path: Path) -> None:
    with socket.socket() as s:  # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    out = _client(None, "status", env={"CELL_URL": url, "CELL_API_TOKEN": TOKEN}, cwd=tmp_path)
    assert out.returncode == 2
    assert out.stdout == ""
    assert out.stderr.splitlines() == [
        f"cell status: no cell server answers at {url} (connection refused); start one "
        "with `cell serve`, or give --url / CELL_URL"
    ]


def test_refusals_print_the_api_code_and_message(srv: Server) -> None:
    wrong = _client(None, "status", env={"CELL_URL": srv.url, "CELL_API_TOKEN": "x" * 20})
    assert wrong.returncode == 1
    assert wrong.stderr.splitlines() == [
        "cell status: UNAUTHORIZED: the bearer token is not valid "
        "(the token came from CELL_API_TOKEN)"
    ]
    far = _client(srv, "jog", "--joints", "0,0,170,0,0,0")
    assert far.returncode == 1 and far.stdout == ""
    assert far.stderr.startswith("cell jog: LIMIT_VIOLATION: the jog target puts J3")
    assert len(far.stderr.splitlines()) == 1


def test_calibrate_teach_and_move_back_over_the_api(srv: Server) -> None:
    home = _joints(srv)
    cal = _client(srv, "calibrate")
    assert cal.returncode == 0, cal.stderr
    assert json.loads(cal.stdout)["state"] == "succeeded"
    taught = _client(srv, "teach", "cli_target", "--delta", "4,2,-2,0,3,5")
    assert taught.returncode == 0, taught.stderr
    assert json.loads(taught.stdout)["name"] == "cli_target"
    target_q = _joints(srv)
    assert _client(srv, "jog", "--joints", ",".join(map(str, home))).returncode == 0
    moved = _client(srv, "move", "cli_target", "--duration", "2")
    assert moved.returncode == 0, moved.stderr
    job = json.loads(moved.stdout)
    assert job["kind"] == "move" and job["state"] == "succeeded"
    # The servo brought the arm back to the taught pose (joints within a few tenths of a °).
    assert _joints(srv) == pytest.approx(target_q, abs=0.5)
    unknown = _client(srv, "move", "nowhere")
    assert unknown.returncode == 1
    assert unknown.stderr.startswith("cell move: TARGET_UNKNOWN: ")
