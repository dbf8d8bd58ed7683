"""Telemetry goes through the real rerun-sdk into an .rrd file, and never blocks."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cell.config import parse_config
from cell.runtime.telemetry import Telemetry, TelemetrySettings


def _rerun_cli() -> str:
    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def test_records_reach_the_rrd_file(tmp_path: Path) -> None:
    path = tmp_path / "cell.rrd"
    tel = Telemetry(TelemetrySettings(mode="save", save=str(path), image_every=1))
    tel.start()
    img = np.zeros((48, 64, 3), np.uint8)
    pts = np.array([[10.0, 10.0], [50.0, 10.0], [45.0, 40.0], [15.0, 40.0]])
    for i in range(5):
        tel.tick(i, i * 0.02, ["left"], np.zeros(6), np.ones(6), np.zeros(6), 0.5, 20.0)
        tel.frame("left", i, i * 0.033, img, pts, pts + 1)
    tel.singular_values(np.array([3.0, 2.0, 1.0]))
    tel.event("state: idle -> moving")
    tel.close()
    assert tel.dropped == 0 and tel.logged == 12
    out = subprocess.run(
        [_rerun_cli(), "rrd", "print", str(path)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    for entity in (
        "affine/left/rotation/measured",
        "cameras/left/image",
        "joints/q",
        "control/error_norm",
        "jacobian/singular_values",
        "events",
    ):
        assert entity in out.stdout, entity


def test_full_queue_drops_and_counts_instead_of_blocking() -> None:
    # Not started: nothing drains the queue, so the third record must be dropped.
    tel = Telemetry(TelemetrySettings(mode="save", save="unused.rrd", queue_size=2))
    for _ in range(3):
        tel.event("x")
    assert tel.dropped == 1


def test_off_does_nothing_and_says_so() -> None:
    tel = Telemetry(TelemetrySettings(mode="off"))
    tel.start()
    tel.event("x")
    assert not tel.enabled and tel.dropped == 0 and tel.logged == 0
    tel.close()


@pytest.mark.parametrize(
    ("rerun", "mode", "save", "url"),
    [
        ("off", "off", None, None),
        ("spawn", "spawn", None, None),
        ({"save": "runs/x.rrd"}, "save", "runs/x.rrd", None),
        (
            {"connect": "rerun+http://127.0.0.1:9876/proxy"},
            "connect",
            None,
            "rerun+http://127.0.0.1:9876/proxy",
        ),
        ({"mode": "save"}, "save", "runs/cell.rrd", None),
    ],
)
def test_config_short_forms(rerun: object, mode: str, save: str | None, url: str | None) -> None:
    cfg = parse_config({"telemetry": {"rerun": rerun}}).telemetry.rerun
    assert (cfg.mode, cfg.save, cfg.url) == (mode, save, url)
