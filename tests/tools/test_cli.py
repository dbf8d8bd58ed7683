"""The ``cell`` command line, run as a user would run it."""

from __future__ import annotations

import subprocess
import sys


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
