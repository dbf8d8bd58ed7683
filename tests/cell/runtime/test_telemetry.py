"""Telemetry goes through the real rerun-sdk into .rrd files and gRPC, and never blocks.

Recordings are read back with rerun's own reader (``rerun.chunk.RrdReader``).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

from cell.config import parse_config
from cell.core.lie import MODE_NAMES
from cell.runtime.coordinator import build_runtime
from cell.runtime.telemetry import Telemetry, TelemetryScene, TelemetrySettings, next_step
from drivers.sim.model import IRB2000, urdf

LIMITS = IRB2000.limits


def _rows(path: Path) -> collections.Counter[str]:
    """Rows per entity path in the recording of an .rrd file."""
    out: collections.Counter[str] = collections.Counter()
    for chunk in RrdReader(path).stream():
        out[chunk.entity_path.lstrip("/")] += chunk.num_rows
    return out


def _texts(path: Path, entity: str) -> list[tuple[str, str]]:
    """(level, text) of each TextLog row of ``entity``."""
    out: list[tuple[str, str]] = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path.lstrip("/") == entity:
            rb = chunk.to_record_batch()
            names = rb.schema.names
            levels = rb.column("TextLog:level").to_pylist() if "TextLog:level" in names else []
            levels += [[""]] * (rb.num_rows - len(levels))
            texts = rb.column("TextLog:text").to_pylist()
            out += [(lv[0], tx[0]) for lv, tx in zip(levels, texts, strict=True)]
    return out


def _blueprints(path: Path) -> int:
    return len(RrdReader(path).blueprints())


def _dead_port() -> int:
    """A loopback port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _feed(tel: Telemetry, n: int, cams: tuple[str, ...] = ("left",)) -> None:
    img = np.zeros((48, 64, 3), np.uint8)
    img[20:30, 40:50] = (0, 0, 220)  # a red die, seen from above
    pts = np.array([[10.0, 10.0], [30.0, 10.0], [28.0, 20.0], [12.0, 20.0]])
    k = len(cams)
    for i in range(n):
        q = np.full(6, 0.01 * i)
        tel.tick(i, i * 0.01, list(cams), np.zeros(6 * k), np.ones(6 * k), q, 0.5, 10.0, 0.1)
        for c in cams:
            tel.frame(c, i, i * 0.01, img, pts, pts + 1, pts - 1)


def test_records_reach_the_rrd_file_with_layout_and_robot(tmp_path: Path) -> None:
    path = tmp_path / "cell.rrd"
    scene = TelemetryScene(urdf=urdf())
    tel = Telemetry(TelemetrySettings(sinks=("save",), save=str(path), image_every=2), scene)
    tel.start(["left"], LIMITS)
    _feed(tel, 25)
    tel.event("FAULT DIVERGED: x", "ERROR")
    tel.job_step("j1", 1, 3, "move")
    tel.joints(1.0, np.full(6, 0.2))
    tel.close()
    assert tel.dropped == 0 and tel.problems == []
    rows = _rows(path)
    for mode in MODE_NAMES:
        assert rows[f"affine/left/{mode}"] >= 25 + 1  # the ticks and the static style
    for entity, least in {
        "cameras/left/image": 13,
        "cameras/left/image/detected": 13,
        "cameras/left/image/reference": 13,
        "cameras/left/image/target": 13,
        "cameras/left/image/dice": 3,
        "joints/j1/command": 25,
        "joints/j6/limits": 25,
        "control/error_norm": 25,
        "control/loop_period_ms": 25,
        "control/lateness_ms": 25,
        "world/robot/tf/j1": 25 + 1,
        "world/robot/tf/j6": 25 + 1,
        "joints/j2/position": 1 + 1,
        "world/robot/tf_static": 1,
        "events": 1,
        "job/progress": 1,
        "job/step": 2,
    }.items():
        assert rows[entity] >= least, (entity, rows[entity])
    # the URDF's geometry, and one blueprint sent with the recording
    assert any(e.startswith("world/irb2000_class/visual_geometries/link2") for e in rows)
    assert _blueprints(path) == 1


def test_rotation_by_size_starts_new_files_each_complete(tmp_path: Path) -> None:
    base = tmp_path / "shift.rrd"
    settings = TelemetrySettings(
        sinks=("save",), save=str(base), image_every=1, rotate_mb=0.5, dice=False
    )
    tel = Telemetry(settings, TelemetryScene(urdf=urdf()))
    tel.start(["left"], LIMITS)
    rng = np.random.default_rng(0)
    for i in range(30):  # noise: about 47 kB a JPEG, so 0.5 MB every 11 frames
        tel.frame("left", i, i * 0.1, rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), None)
    tel.close()
    assert len(tel.files) == 3 and tel.dropped == 0
    assert all(f.parent == tmp_path and f.name.startswith("shift-") for f in tel.files)
    images = 0
    for f in tel.files:  # each file opens on its own: layout, styles and robot included
        rows = _rows(f)
        assert _blueprints(f) == 1
        assert rows["world/robot/tf_static"] >= 1 and rows["affine/left/tx"] >= 1
        images += rows["cameras/left/image"]
    assert images == 30


def test_full_queue_drops_and_counts_instead_of_blocking() -> None:
    # Not started: nothing drains the queue, so the third record must be dropped.
    tel = Telemetry(TelemetrySettings(sinks=("save",), save="unused.rrd", queue_size=2))
    for _ in range(3):
        tel.event("x")
    assert tel.dropped == 1


def test_off_does_nothing() -> None:
    tel = Telemetry(TelemetrySettings())
    tel.start(["left"], LIMITS)
    tel.event("x")
    _feed(tel, 3)
    assert not tel.enabled and tel.dropped == 0 and tel.logged == 0
    tel.close()


def test_a_viewer_that_is_not_there_is_reported_once(caplog: pytest.LogCaptureFixture) -> None:
    url = f"rerun+http://127.0.0.1:{_dead_port()}/proxy"
    tel = Telemetry(TelemetrySettings(sinks=("connect",), url=url))
    with caplog.at_level(logging.WARNING, logger="cell.runtime.telemetry"):
        tel.start(["left"], LIMITS)
        _feed(tel, 5)
        tel.close()
    assert len(tel.problems) == 1 and url in tel.problems[0]
    assert [r.getMessage() for r in caplog.records].count(
        f"telemetry: {tel.problems[0]}; the cell runs on without it"
    ) == 1
    assert not tel.enabled and tel.logged == 0


def test_serve_binds_loopback_and_a_viewer_can_connect() -> None:
    port = _dead_port()
    tel = Telemetry(TelemetrySettings(sinks=("serve",), serve_port=port))
    tel.start(["left"], LIMITS)
    try:
        assert tel.problems == [] and tel.serve_uri is not None
        assert str(port) in tel.serve_uri
        with socket.create_connection(("127.0.0.1", port), timeout=2.0):
            pass  # something listens on loopback
        _feed(tel, 5)
    finally:
        tel.close()


def test_every_fault_code_says_what_to_do_next() -> None:
    from cell.core import errors

    codes = {
        getattr(errors, n).code
        for n in dir(errors)
        if isinstance(getattr(errors, n), type)
        and issubclass(getattr(errors, n), Exception)
        and hasattr(getattr(errors, n), "code")
    }
    for code in codes | {"CAMERA_DROPPED"}:
        assert len(next_step(code)) > 20


@pytest.mark.parametrize(
    ("rerun", "sinks", "save", "url"),
    [
        ("off", (), None, None),
        ("spawn", ("spawn",), None, None),
        ("serve", ("serve",), None, None),
        ({"save": "runs/x.rrd"}, ("save",), "runs/x.rrd", None),
        (
            {"connect": "rerun+http://127.0.0.1:9876/proxy"},
            ("connect",),
            None,
            "rerun+http://127.0.0.1:9876/proxy",
        ),
        ({"mode": "save"}, ("save",), "runs/cell.rrd", None),
        (
            {"spawn": True, "serve": 9000, "save": "a.rrd", "connect": "rerun+http://h:1/proxy"},
            ("spawn", "connect", "serve", "save"),
            "a.rrd",
            "rerun+http://h:1/proxy",
        ),
        ({"mode": "off", "save": "a.rrd", "spawn": True}, (), "a.rrd", None),
    ],
)
def test_config_forms(
    rerun: object, sinks: tuple[str, ...], save: str | None, url: str | None
) -> None:
    cfg = parse_config({"telemetry": {"rerun": rerun}}).telemetry.rerun
    assert (cfg.sinks, cfg.save, cfg.url) == (sinks, save, url)


def test_serve_is_loopback_unless_the_config_says_otherwise() -> None:
    cfg = parse_config({"telemetry": {"rerun": {"serve": 9000}}}).telemetry.rerun
    s = TelemetrySettings.from_config(cfg)
    assert (s.serve_host, s.serve_port) == ("127.0.0.1", 9000)
    cfg = parse_config({"telemetry": {"rerun": {"serve": {"host": "0.0.0.0"}}}}).telemetry.rerun
    assert TelemetrySettings.from_config(cfg).serve_host == "0.0.0.0"


# --- the cell, recording a short servo -------------------------------------------------


def test_a_short_servo_is_recorded_and_a_dead_viewer_is_said_once(
    db: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rrd = tmp_path / "servo.rrd"
    url = f"rerun+http://127.0.0.1:{_dead_port()}/proxy"
    raw: dict[str, Any] = {
        "store": {"path": str(db)},
        "telemetry": {"rerun": {"save": str(rrd), "connect": url, "image_every": 10}},
    }

    async def main() -> tuple[str, list[str], list[Any]]:
        cell = build_runtime(parse_config(raw))
        rt = cell.runtime
        await rt.start()
        try:
            # a job of steps whose move runs 50 ticks, then a camera goes dark: a fault
            # with a next step
            job = rt.start_steps(
                [{"step": "wait", "seconds": 0.02}, {"step": "move", "target": "a"}]
            )
            while rt.stats.ticks < 50:
                await asyncio.sleep(0)
            cell.world.set_covered("left", True)
            rec = await rt.wait_job(job.id)
            return rec.state, list(rt.telemetry.problems), [e.data for e in rt.events.recent()]
        finally:
            await rt.close()

    with caplog.at_level(logging.WARNING, logger="cell.runtime.telemetry"):
        state, problems, events = asyncio.run(main())
    assert state == "failed"
    assert len(problems) == 1 and url in problems[0]
    warned = [r for r in caplog.records if url in r.getMessage()]
    assert len(warned) == 1
    assert sum(url in str(e.get("message", "")) for e in events) == 1
    rows = _rows(rrd)
    for entity, least in {
        "affine/left/tx": 50,
        "affine/right/dilation": 50,
        "joints/j3/command": 50,
        "control/error_norm": 50,
        "world/robot/tf/j2": 50,
        "cameras/left/image": 2,
        "cameras/right/image/detected": 2,
        "world/cameras/left": 1,
        "world/cameras/right": 1,
        "world/dice/dice1": 1,
        "jacobian/singular_values": 2,
        "jacobian/condition_number": 2,
        "jacobian/diagnostics": 1,
        "events": 3,
    }.items():
        assert rows[entity] >= least, (entity, rows[entity])
    assert any("/irb2000_class/visual_geometries/" in e for e in rows)
    assert _blueprints(rrd) == 1
    log = _texts(rrd, "events")
    steps = [t for _, t in _texts(rrd, "job/progress")]
    assert len(steps) == 2 and steps[1].endswith("step 2 of 2: move"), steps
    assert rows["job/step"] >= 1 + 2
    faults = [(lvl, t) for lvl, t in log if t.startswith("FAULT MARKER_NOT_VISIBLE")]
    assert faults and faults[0][0] == "ERROR" and "Next: check that the marker" in faults[0][1]


def test_telemetry_off_leaves_the_cell_running(db: Path) -> None:
    async def main() -> tuple[bool, str]:
        rt = build_runtime(parse_config({"store": {"path": str(db)}})).runtime
        await rt.start()
        try:
            await rt.jog(delta_deg=[1.0, 0, 0, 0, 0, 0])
            return rt.telemetry.enabled, rt.state.value
        finally:
            await rt.close()

    enabled, state = asyncio.run(main())
    assert not enabled and state == "idle"
