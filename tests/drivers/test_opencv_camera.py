"""``source: opencv`` on video files (there is no camera device on CI): every frame, honest
times, and a file cut short survived by the reader thread."""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from cell.config import parse_config
from cell.core.errors import ConfigError, DriverUnavailable
from cell.core.types import Frame
from drivers.camera.config import GIGE_UNSUPPORTED, OpenCVCameraConfig
from drivers.camera.opencv import OpenCVCamera

pytestmark = pytest.mark.serial  # the camera's reader thread, with deadlines on the wall clock

N_FRAMES = 24


def _grey(i: int) -> int:
    return 10 * i  # frame i is a flat grey of this level: its content tells its index


def _video(path: Path, n: int = N_FRAMES, size: tuple[int, int] = (64, 48)) -> Path:
    w = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter.fourcc(*"MJPG"), 30, size)
    assert w.isOpened()
    for i in range(n):
        w.write(np.full((size[1], size[0], 3), _grey(i), np.uint8))
    w.release()
    return path


def _drain(cam: OpenCVCamera, limit_s: float = 5.0) -> tuple[list[Frame], DriverUnavailable]:
    frames: list[Frame] = []
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            frames.append(cam.capture())
        except DriverUnavailable as exc:
            return frames, exc
    raise AssertionError("the camera never reported the end of its file")


def test_a_video_file_delivers_every_frame_with_increasing_timestamps(tmp_path: Path) -> None:
    path = _video(tmp_path / "v.avi")
    origin = time.monotonic()
    cam = OpenCVCamera(OpenCVCameraConfig(name="f", device=str(path), pace=False), origin=origin)
    try:
        assert cam.resolution == (64, 48) and cam.rate_hz == pytest.approx(30.0)
        assert {s.name for s in cam.settings} == {"resolution", "rate_hz"}
        frames, end = _drain(cam)
        assert [f.seq for f in frames] == list(range(N_FRAMES))
        # every frame, in order: each one's content is its index
        levels = [round(float(f.image.mean())) for f in frames]
        assert all(abs(lv - _grey(i)) <= 2 for i, lv in enumerate(levels)), levels
        arrivals = [f.t_arrival for f in frames if f.t_arrival is not None]
        assert len(arrivals) == N_FRAMES
        assert all(b > a for a, b in itertools.pairwise(arrivals))
        assert all(f.t_capture == f.t_arrival and f.t_exposure is None for f in frames)
        assert 0.0 <= frames[0].t_capture <= time.monotonic() - origin  # the cell clock
        assert "ended after 24 frames" in end.message
        stats = cam.stats()
        assert (stats.frames, stats.delivered, stats.dropped) == (N_FRAMES, N_FRAMES, 0)
    finally:
        cam.close()


def test_a_paced_file_plays_at_its_frame_rate(tmp_path: Path) -> None:
    cam = OpenCVCamera(OpenCVCameraConfig(name="f", device=str(_video(tmp_path / "v.avi", 9))))
    try:
        frames, _ = _drain(cam)
        span = frames[-1].t_capture - frames[0].t_capture
        assert len(frames) == 9
        assert span >= 8 / 30 * 0.9  # 8 periods of 30 Hz, not as fast as the disk reads
    finally:
        cam.close()


def _cut(path: Path, keep: float) -> Path:
    data = path.read_bytes()
    out = path.with_name("cut.avi")
    out.write_bytes(data[: int(len(data) * keep)])
    return out


def test_a_file_cut_short_is_a_fault_and_the_reader_thread_lives_on(tmp_path: Path) -> None:
    cut = _cut(_video(tmp_path / "v.avi"), 0.5)
    threads_before = {t.name for t in threading.enumerate()}
    cam = OpenCVCamera(OpenCVCameraConfig(name="c", device=str(cut), pace=False))
    try:
        frames, fault = _drain(cam)
        assert 0 < len(frames) < N_FRAMES
        assert "is cut short" in fault.message and f"of its {N_FRAMES} frames" in fault.message
        assert cam.fault == fault.message  # the runtime reads it
        with pytest.raises(DriverUnavailable):  # and keeps reading it: no crash, no hang
            cam.capture()
        assert "opencv-c" in {t.name for t in threading.enumerate()} - threads_before
    finally:
        cam.close()
    assert "opencv-c" not in {t.name for t in threading.enumerate()}


def test_a_looping_source_cut_short_reconnects_and_goes_on(tmp_path: Path) -> None:
    cut = _cut(_video(tmp_path / "v.avi"), 0.5)
    cfg = OpenCVCameraConfig(
        name="c", device=str(cut), pace=False, loop=True, reconnect_s=(0.02, 0.05)
    )
    cam = OpenCVCamera(cfg)
    try:
        seqs: list[int] = []
        faults = 0
        deadline = time.monotonic() + 5.0
        while (cam.stats().reconnects < 3 or len(seqs) < 20) and time.monotonic() < deadline:
            try:
                seqs.append(cam.capture().seq)
            except DriverUnavailable as exc:
                faults += 1
                assert "cut short" in exc.message
                time.sleep(0.01)
        assert cam.stats().reconnects >= 3 and faults >= 1
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # seq goes on, never back
    finally:
        cam.close()


def test_a_device_that_does_not_open_is_refused_at_once(tmp_path: Path) -> None:
    with pytest.raises(DriverUnavailable) as info:
        OpenCVCamera(OpenCVCameraConfig(name="x", device=str(tmp_path / "none.avi")))
    assert "OpenCV cannot open" in info.value.message


@pytest.mark.parametrize(
    "camera",
    [
        {"name": "g", "source": "opencv", "backend": "gige"},
        {"name": "g", "source": "opencv", "device": "gige://192.168.1.20"},
    ],
)
def test_gige_vision_is_refused_with_the_one_sentence(camera: dict[str, object]) -> None:
    raw = {"robot": {"time": "wall"}, "cameras": [camera]}
    with pytest.raises(ConfigError) as info:
        parse_config(raw)
    assert GIGE_UNSUPPORTED in info.value.message


def test_an_opencv_camera_on_virtual_time_is_refused_when_built(tmp_path: Path) -> None:
    from cell.runtime.build import build_cell

    sim = {"name": "s", "distance": 2.5, "azimuth": 0, "elevation": 10, "resolution": [160, 120]}
    cfg = parse_config(
        {"cameras": [sim, {"name": "f", "source": "opencv", "device": str(tmp_path / "v.avi")}]}
    )
    with pytest.raises(ConfigError) as info:
        build_cell(cfg)
    assert info.value.details["key"] == "cameras[1].source"
    assert "runs on the wall clock" in info.value.message


def test_a_stream_read_faster_than_taken_counts_what_it_overwrote(tmp_path: Path) -> None:
    # through FFmpeg's file: protocol the video is a stream, as a device or a URL is:
    # the reader never waits for capture(), and a frame not taken in time is dropped
    url = f"file:{_video(tmp_path / 'v.avi')}"
    cfg = OpenCVCameraConfig(name="s", device=url, read_timeout_s=0.5, reconnect_s=(3.0, 5.0))
    cam = OpenCVCamera(cfg)
    try:
        deadline = time.monotonic() + 5.0
        while cam.fault is None and time.monotonic() < deadline:
            time.sleep(0.02)  # let the reader run through the whole stream untaken
        last = cam.capture()  # the newest frame is still there to take
        stats = cam.stats()
        assert last.seq == N_FRAMES - 1
        assert stats.frames == N_FRAMES and stats.delivered == 1
        assert stats.dropped_overwritten == N_FRAMES - 1 == cam.dropped_frames
        with pytest.raises(DriverUnavailable) as info:
            cam.capture()
        assert "reconnecting" in info.value.message  # a stream that stops is reopened
    finally:
        cam.close()
