"""Record a simulated session, replay it through the runtime, and hold the tracker to the
sidecar's truth; what each codec costs; a replay is measurement only.

Bound: on replayed MJPG frames (quality 95) of the default cell (640×480, the left camera
with 0.1 px of dot noise) every tracked dot lies within 1.0 px of the simulator's exact
dot position, and the median within 0.4 px. ``cell bench recording`` measures the codecs
on a noise-free cell: FFV1 (lossless) 0.02 px median, MJPG 0.26, mp4v 0.28 (4 s, 240
frames, max 0.07, 0.64 and 0.74 px).
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.config import parse_config
from cell.core.errors import MeasurementOnly
from cell.runtime.coordinator import CellRuntime, build_runtime
from drivers.camera.recording import Recording
from tools.bench.recording import codec_errors
from tools.cameras import record

pytestmark = pytest.mark.serial  # recordings replayed on the wall clock

ROOT = Path(__file__).resolve().parents[2]
SECONDS = 1.5
WIGGLE_DEG = 3.0
BOUND_MAX_PX = 1.0
BOUND_MEDIAN_PX = 0.4


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default simulated cell, recorded for 1.5 s with the arm moving (MJPG)."""
    out = tmp_path_factory.mktemp("rec") / "session"
    summary = record(parse_config({}), out, seconds=SECONDS, wiggle_deg=WIGGLE_DEG)
    assert summary.frames == {"left": 45, "right": 45}
    return out


def _replay_config(rec: Path, tmp: Path, time: str, **extra: Any) -> dict[str, Any]:
    cams = [
        {"name": n, "source": "replay", "path": str(rec), "time": time} for n in ("left", "right")
    ]
    return {"cameras": cams, "store": {"path": str(tmp / "cell.db")}, **extra}


def test_the_recording_holds_videos_and_a_sidecar_with_truth(recording: Path) -> None:
    manifest = json.loads((recording / "recording.json").read_text())
    assert manifest["codec"] == "MJPG"
    assert [c["name"] for c in manifest["cameras"]] == ["left", "right"]
    rec = Recording(recording)
    lines = rec.records("left")
    assert [r.seq for r in lines] == list(range(45))
    assert [r.index for r in lines] == list(range(45))
    times = [r.t_capture for r in lines]
    assert times == pytest.approx([k / 30 for k in range(45)])
    assert all(r.marker_px is not None and r.marker_px.shape == (4, 2) for r in lines)
    # the arm moved: the truth is not one still image
    spread = np.ptp(np.stack([r.marker_px for r in lines if r.marker_px is not None]), axis=0)
    assert spread.max() > 2.0
    assert sum(1 for _ in rec.frames("left")) == 45


def test_a_virtual_replay_tracks_every_frame_within_the_bound_of_the_truth(
    recording: Path, tmp_path: Path
) -> None:
    cfg = parse_config(_replay_config(recording, tmp_path, "virtual"))

    async def main() -> tuple[dict[str, list[Any]], Any, Any]:
        rt: CellRuntime = build_runtime(cfg).runtime
        await rt.start()
        try:
            await rt.clock.sleep(SECONDS + 0.2)
            seen = {n: rt.measurements.since(n, -1) for n in ("left", "right")}
            status = await rt.status()
            with pytest.raises(MeasurementOnly) as refused:
                rt.start_calibration()
            return seen, status, refused.value
        finally:
            await rt.close()

    seen, status, refused = asyncio.run(main())
    rec = Recording(recording)
    errors = []
    for name, ms in seen.items():
        truth = {r.seq: r.marker_px for r in rec.records(name)}
        assert [m.seq for m in ms] == list(range(45))  # frame by frame: each one, once
        for m in ms:
            assert m.raw is not None, f"{name} frame {m.seq}: marker not found"
            errors.append(np.linalg.norm(m.raw - truth[m.seq], axis=1))
    err = np.concatenate(errors)
    assert err.max() < BOUND_MAX_PX, err.max()
    assert np.median(err) < BOUND_MEDIAN_PX, np.median(err)
    # measurement only: the recorded joints are the state; motion is refused with a code
    assert status.joints_deg == pytest.approx(
        np.degrees(rec.records("left")[-1].truth["joints"]).tolist()  # type: ignore[index]
    )
    assert refused.code == "INVALID_STATE"
    assert refused.details == {"reason": "MEASUREMENT_ONLY"}
    assert "measurement only" in refused.message


def test_a_wall_replay_keeps_the_recorded_timing_and_its_end_is_a_camera_fault(
    recording: Path, tmp_path: Path
) -> None:
    raw = _replay_config(recording, tmp_path, "wall", control={"realtime_priority": False})
    cfg = parse_config(raw)

    async def main() -> tuple[list[Any], list[Any], Any, list[Any]]:
        rt: CellRuntime = build_runtime(cfg).runtime
        await rt.start()
        try:
            deadline = asyncio.get_running_loop().time() + SECONDS + 5.0
            while not rt.faults and asyncio.get_running_loop().time() < deadline:
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.1)
            left, right = (rt.measurements.since(n, -1) for n in ("left", "right"))
            return left, right, await rt.status(), list(rt.faults)
        finally:
            await rt.close()

    ms, right, status, faults = asyncio.run(main())
    # the recording's cameras play in step: one frame time, one cell time
    at = {m.seq: m.t_capture for m in right}
    assert all(m.t_capture == at[m.seq] for m in ms if m.seq in at)
    # every frame was tracked or, on a busy machine, dropped by the mailbox (and counted)
    assert len(ms) + status.cameras["left"].dropped_frames == 45 and len(ms) >= 2
    gaps = np.diff([m.t_capture for m in ms]) / np.diff([m.seq for m in ms])
    assert gaps == pytest.approx(1 / 30, abs=1e-6)  # recorded times, shifted, not re-stamped
    assert faults and faults[0].code == "DRIVER_UNAVAILABLE"
    assert "replay of" in faults[0].message and "ended after 45 frames" in faults[0].message
    assert status.state == "fault"
    assert status.cameras["left"].fault is not None and "ended" in status.cameras["left"].fault


def test_what_each_codec_costs_in_tracker_accuracy(tmp_path: Path) -> None:
    rows = {r.codec: r for r in codec_errors(seconds=1.0, workdir=tmp_path)}
    assert set(rows) == {"FFV1", "MJPG", "mp4v"}
    for r in rows.values():
        assert r.frames == 60 and r.found == 1.0
        assert r.max_px < BOUND_MAX_PX
    # lossless is the tracker's own error; the lossy codecs add theirs on top
    assert rows["FFV1"].max_px < 0.15
    assert rows["MJPG"].median_px > rows["FFV1"].median_px
    assert rows["mp4v"].median_px > rows["FFV1"].median_px


def _cell(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env=env,
    )


def test_cell_cameras_says_there_is_none_and_does_not_hang() -> None:
    if any(Path("/dev").glob("video*")):
        pytest.skip("this machine has video devices")
    out = _cell("cameras")
    assert out.returncode == 0, out.stderr
    assert "no camera that OpenCV can open on this machine" in out.stdout


def test_cell_cameras_snapshot_writes_one_png_per_configured_camera(
    recording: Path, tmp_path: Path
) -> None:
    import cv2

    video = recording / "right.avi"
    cfg = tmp_path / "cell.yaml"
    cfg.write_text(
        "robot: {time: wall}\n"
        "cameras:\n"
        f"  - {{name: file, source: opencv, device: '{video}'}}\n"
        f"  - {{name: again, source: replay, path: '{recording}', camera: left}}\n"
    )
    out = _cell("cameras", "snapshot", "--out", str(tmp_path / "snap"), "--config", str(cfg))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(tmp_path / "snap" / f"{n}.png") for n in ("file", "again")]
    assert "file (FFMPEG): resolution: (640, 480)" in out.stderr  # what the device reports
    first = next(Recording(recording).frames("right"))[1]
    png = cv2.imread(str(tmp_path / "snap" / "file.png"))
    assert png.shape == first.shape and np.abs(png.astype(int) - first).mean() < 1.0


def test_cell_replay_reports_tracking_and_the_error_against_the_truth(
    recording: Path, tmp_path: Path
) -> None:
    from tools.cameras import replay_report

    reports = replay_report(recording, time_mode="virtual", store=tmp_path / "r.db")
    assert [r.camera for r in reports] == ["left", "right"]
    for r in reports:
        assert (r.recorded, r.tracked, r.found) == (45, 45, 1.0)
        assert r.latency_ms is None  # virtual time: no delivery to measure
        assert r.error_px is not None
        median, p95, worst = r.error_px
        assert 0.0 < median <= p95 <= worst < BOUND_MAX_PX


def test_cell_record_records_a_real_camera_on_the_wall_clock(
    recording: Path, tmp_path: Path
) -> None:
    from drivers.camera.recording import CODECS
    from tools.camera_commands import CODEC_NAMES

    assert set(CODEC_NAMES) == set(CODECS)  # the parser offers what the writer writes
    cfg = tmp_path / "cell.yaml"
    video = recording / "left.avi"  # an opencv source, paced at its 30 Hz
    cfg.write_text(f"cameras:\n  - {{name: usb, source: opencv, device: '{video}'}}\n")
    out = _cell("record", "--out", str(tmp_path / "rec"), "--seconds", "0.5", "--config", str(cfg))
    assert out.returncode == 0, out.stderr
    n = int(out.stdout.split("usb: ")[1].split(" frames")[0])
    assert 8 <= n <= 16
    lines = Recording(tmp_path / "rec").records("usb")
    assert [r.seq for r in lines] == list(range(n)) and all(r.truth is None for r in lines)
    arrivals = [r.t_arrival for r in lines]
    assert all(a is not None for a in arrivals) and arrivals == sorted(arrivals)  # type: ignore[type-var]
