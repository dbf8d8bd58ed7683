"""What the camera commands do (their parsers: :mod:`tools.camera_commands`): record,
replay, list and snapshot.

``cell record --out DIR [--seconds N] [--config F]`` records every camera of a config,
the simulated ones included, to a recording (:mod:`drivers.camera.recording`): one
compressed video per camera and a sidecar with every frame's times and sequence number,
and for a simulated camera the simulator's truth. The recorder is a tool, so it reads the
truth; the controller never does.

``cell cameras`` lists what OpenCV opens on this machine (V4L2 devices) and which of the
common resolutions each accepts. Each device is probed in a thread of its own with a
deadline, so a wedged driver cannot hang the command; with no device it says so.

``cell cameras snapshot --out DIR [--config F]`` writes one PNG per configured camera:
the real-camera counterpart of ``cell sim snapshot``, for checking a set-up.
"""

from __future__ import annotations

import glob
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from cell.config import CellConfig
from cell.core.errors import CellError, ConfigError
from cell.core.types import Frame, Image
from cell.runtime.build import real_cameras
from drivers.base import Camera
from drivers.camera.config import OpenCVCameraConfig, ReplayCameraConfig
from drivers.camera.recording import Codec, Recording, RecordingWriter

__all__ = ["list_devices", "record", "replay_report", "snapshot"]

#: Resolutions ``cell cameras`` asks each device for (width, height), px.
PROBE_RESOLUTIONS = ((320, 240), (640, 480), (800, 600), (1280, 720), (1920, 1080))
PROBE_TIMEOUT_S = 4.0  # per device
SNAPSHOT_WARMUP_FRAMES = 5  # let automatic exposure settle before the saved frame


# --- recording ------------------------------------------------------------------------------


def _truth_of(world: Any, camera: str) -> dict[str, Any]:
    t = world.truth()
    return {
        "marker_px": np.asarray(t["marker_px"][camera], dtype=float).tolist(),
        "in_view": bool(t["marker_in_view"][camera]),
        "joints": np.asarray(t["joints"], dtype=float).tolist(),
    }


def _wiggle(home: np.ndarray, amplitude_deg: float, t: float) -> np.ndarray:
    """A slow joint motion about ``home`` (rad): J1, J4, J5, J6 on incommensurate periods."""
    a = math.radians(amplitude_deg)
    q = home.copy()
    for j, period in ((0, 4.0), (3, 3.1), (4, 2.3), (5, 5.3)):
        q[j] += a * math.sin(2 * math.pi * t / period)
    return q


@dataclass(frozen=True)
class RecordSummary:
    """What ``record`` wrote: the directory, and frames and capture faults per camera."""

    out: Path
    frames: dict[str, int]
    faults: dict[str, int]


def record(
    config: CellConfig,
    out: str | Path,
    *,
    seconds: float = 5.0,
    codec: Codec = "MJPG",
    quality: int = 95,
    wiggle_deg: float = 0.0,
) -> RecordSummary:
    """Record every camera of ``config`` for ``seconds`` (s of the cell's clock) into ``out``.

    On virtual time (the simulated cell's default) every camera is captured at each of its
    frame times, deterministically; on wall time each camera has a thread that records
    what it delivers. ``wiggle_deg`` moves a simulated arm slowly about home (J1, J4–J6,
    that amplitude in degrees), so that the recording is not of a still marker.

    Only the cameras are built, not the robot: real cameras record with any ``robot``
    section, and on the wall clock.

    Raises:
        ConfigError: a bad config or codec, or a replayed camera (play the recording's own
            files instead); DriverUnavailable: a camera that cannot open.
    """
    replayed = [c.name for c in config.cameras if isinstance(c, ReplayCameraConfig)]
    if replayed:
        raise ConfigError(
            f"camera {replayed[0]!r} is a replay: it is recorded already", key="cameras"
        )
    world: Any = None
    cameras: dict[str, Camera] = {}
    try:
        if any(c.source == "sim" for c in config.cameras):
            from drivers.sim.world import SimCell

            pacing: Literal["virtual", "realtime"] = (
                "virtual" if config.time_mode == "virtual" else "realtime"
            )
            world = SimCell(config.scene(), seed=config.seed, pacing=pacing)
        origin = world.wall_origin if world is not None else time.monotonic()
        real = real_cameras(config, origin=origin)
        cameras = {
            c.name: real[c.name] if c.name in real else world.cameras[c.name]
            for c in config.cameras
        }
        simulated = {c.name for c in config.cameras if c.source == "sim"}
        frames = dict.fromkeys(cameras, 0)
        faults = dict.fromkeys(cameras, 0)
        writer = RecordingWriter(Path(out), codec, quality)
        for name, cam in cameras.items():
            writer.add_camera(name, cam.resolution, cam.rate_hz, simulated=name in simulated)
        try:
            if world is not None and world.pacing == "virtual":
                _record_virtual(world, cameras, writer, seconds, wiggle_deg, frames)
            else:
                _record_wall(world, simulated, cameras, writer, seconds, frames, faults)
        finally:
            writer.close()
    finally:
        for cam in cameras.values():
            cam.close()
        if world is not None:
            world.close()
    return RecordSummary(Path(out), frames, faults)


def _record_virtual(
    world: Any,
    cameras: dict[str, Camera],
    writer: RecordingWriter,
    seconds: float,
    wiggle_deg: float,
    frames: dict[str, int],
) -> None:
    due = [
        (k / cam.rate_hz, name)
        for name, cam in cameras.items()
        for k in range(int(seconds * cam.rate_hz + 1e-9))
    ]
    due.sort()
    home = np.asarray(world.home_q, dtype=float)
    for t, name in due:
        if wiggle_deg > 0:
            world.command(_wiggle(home, wiggle_deg, t))
        world.advance_to(max(t, world.time))
        frame = cameras[name].capture()
        writer.write(frame, _truth_of(world, name))
        frames[name] += 1


def _record_wall(
    world: Any,
    simulated: set[str],
    cameras: dict[str, Camera],
    writer: RecordingWriter,
    seconds: float,
    frames: dict[str, int],
    faults: dict[str, int],
) -> None:
    deadline = time.monotonic() + seconds

    def run(name: str, cam: Camera) -> None:
        while time.monotonic() < deadline:
            try:
                frame = cam.capture()
                truth = _truth_of(world, name) if name in simulated else None
            except CellError:
                faults[name] += 1
                time.sleep(0.1)
                continue
            writer.write(frame, truth)
            frames[name] += 1

    threads = [
        threading.Thread(target=run, args=(n, c), name=f"record-{n}", daemon=True)
        for n, c in cameras.items()
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(seconds + 10.0)


# --- listing --------------------------------------------------------------------------------


@dataclass(frozen=True)
class DeviceInfo:
    """One device ``cell cameras`` found.

    Attributes:
        device: what to put in a config's ``device:`` key.
        opened: OpenCV opened it and read a frame.
        backend: OpenCV's backend name.
        resolutions: the probed (width, height) px it accepted.
        rate_hz: the frame rate it reports (Hz), or None.
        note: why it did not open, or what stopped the probe.
    """

    device: str
    opened: bool
    backend: str = ""
    resolutions: tuple[tuple[int, int], ...] = ()
    rate_hz: float | None = None
    note: str = ""


def _probe(device: str, out: list[DeviceInfo]) -> None:
    cap = cv2.VideoCapture(device, cv2.CAP_V4L2)
    try:
        if not cap.isOpened():
            out.append(DeviceInfo(device, False, note="OpenCV cannot open it"))
            return
        accepted = []
        for w, h in PROBE_RESOLUTIONS:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, w)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
            got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            if got == (w, h):
                accepted.append(got)
        ok, _ = cap.read()
        fps = cap.get(cv2.CAP_PROP_FPS)
        out.append(
            DeviceInfo(
                device,
                bool(ok),
                cap.getBackendName(),
                tuple(accepted),
                float(fps) if fps > 0 else None,
                "" if ok else "opened, but reading a frame failed (a metadata node?)",
            )
        )
    finally:
        cap.release()


def list_devices(
    pattern: str = "/dev/video*", timeout_s: float = PROBE_TIMEOUT_S
) -> list[DeviceInfo]:
    """Probe every V4L2 device node matching ``pattern``, each within ``timeout_s`` s."""
    found: list[DeviceInfo] = []
    for device in sorted(glob.glob(pattern)):
        got: list[DeviceInfo] = []
        t = threading.Thread(target=_probe, args=(device, got), daemon=True)
        t.start()
        t.join(timeout_s)
        if got:
            found.extend(got)
        else:
            found.append(DeviceInfo(device, False, note=f"no answer within {timeout_s:g} s"))
    return found


# --- snapshot -------------------------------------------------------------------------------


def _opencv_frame(cfg: OpenCVCameraConfig) -> tuple[Image, list[str]]:
    from drivers.camera.opencv import OpenCVCamera

    cam = OpenCVCamera(cfg, origin=time.monotonic())
    try:
        lines = [f"{cfg.name} ({cam.backend}): {s.describe()}" for s in cam.settings]
        frame: Frame | None = None
        for _ in range(SNAPSHOT_WARMUP_FRAMES):
            frame = cam.capture()
            if isinstance(cfg.device, str) and os.path.isfile(cfg.device):
                break  # a file: its first frame is the picture
        assert frame is not None
        return frame.image, lines
    finally:
        cam.close()


def snapshot(config: CellConfig, out: str | Path) -> list[tuple[Path, list[str]]]:
    """One PNG per configured camera in ``out/<camera>.png``, with the settings each real
    camera accepted (lines for the operator).

    Simulated cameras render the home pose; an opencv camera saves its
    ``SNAPSHOT_WARMUP_FRAMES``-th frame (automatic exposure settles over the first);
    a replayed camera its recording's first frame.

    Raises:
        CellError: a camera that cannot be opened (``DriverUnavailable``) or a bad config.
    """
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    images: dict[str, tuple[Image, list[str]]] = {}
    if any(c.source == "sim" for c in config.cameras):
        from drivers.sim.world import SimCell

        with SimCell(config.scene(), seed=config.seed) as cell:
            for name in cell.camera_names:
                images[name] = (cell.render(name), [])
    for c in config.cameras:
        if isinstance(c, OpenCVCameraConfig):
            images[c.name] = _opencv_frame(c)
        elif isinstance(c, ReplayCameraConfig):
            first = next(Recording(c.path).frames(c.recorded), None)
            if first is None:
                raise ConfigError(f"camera {c.name!r}: the recording holds no frame")
            images[c.name] = (first[1], [])
    written = []
    for c in config.cameras:
        image, lines = images[c.name]
        path = out_dir / f"{c.name}.png"
        if not cv2.imwrite(str(path), image):
            raise OSError(f"could not write {path}")
        written.append((path, lines))
    return written


# --- analysing a recording ------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayReport:
    """One replayed camera, analysed.

    Attributes:
        camera: the camera's name.
        recorded: frames in the recording.
        tracked: frames the runtime tracked (wall time may drop some; virtual time none).
        found: fraction of the tracked frames with the marker.
        latency_ms: (median, p95) from arrival at the host to the tracked measurement, ms,
            on wall time (None on virtual time, where it is 0 by construction).
        error_px: (median, p95, max) distance of the tracked dots from the recorded truth,
            px, where the recording has truth; else None.
    """

    camera: str
    recorded: int
    tracked: int
    found: float
    latency_ms: tuple[float, float] | None
    error_px: tuple[float, float, float] | None


def replay_report(
    path: str | Path, *, time_mode: str = "virtual", store: str | Path | None = None
) -> list[ReplayReport]:
    """Replay every camera of the recording at ``path`` through the runtime, measurement
    only, and report tracking, latency and (for a simulation) the error against truth."""
    import asyncio

    from cell.config import parse_config
    from cell.runtime.coordinator import build_runtime
    from cell.runtime.pipeline import Measurement
    from drivers.camera.replay import ReplayCamera

    rec = Recording(path)
    raw = {
        "cameras": [
            {"name": n, "source": "replay", "path": str(path), "time": time_mode}
            for n in rec.cameras
        ],
        "store": {"path": str(store or Path(path) / "replay.db")},
        "control": {"realtime_priority": False},
    }
    config = parse_config(raw)
    span = max((c.frames / c.rate_hz for c in rec.cameras.values()), default=0.0)

    async def run() -> dict[str, list[Measurement]]:
        rt = build_runtime(config).runtime
        got: dict[str, list[Measurement]] = {n: [] for n in rec.cameras}
        await rt.start()
        try:
            t_end = rt.clock.now() + span + 2.0
            while rt.clock.now() < t_end:
                await rt.clock.sleep(0.1)
                for n in got:
                    last = got[n][-1].seq if got[n] else -1
                    got[n].extend(rt.measurements.since(n, last))
                cams = [c for c in rt.cameras.values() if isinstance(c, ReplayCamera)]
                if all(c.delivered >= c.recorded.frames for c in cams):
                    await rt.clock.sleep(0.2)  # the last frames' tracking
                    for n in got:
                        last = got[n][-1].seq if got[n] else -1
                        got[n].extend(rt.measurements.since(n, last))
                    break
        finally:
            await rt.close()
        return got

    measured = asyncio.run(run())
    out = []
    for name, ms in measured.items():
        truth = {r.seq: r.marker_px for r in rec.records(name)}
        errs = [
            np.linalg.norm(m.raw - t, axis=1)
            for m in ms
            if m.raw is not None and (t := truth.get(m.seq)) is not None
        ]
        err = np.concatenate(errs) if errs else None
        lat = [(m.t_done - m.t_received) * 1e3 for m in ms if m.t_received is not None]
        out.append(
            ReplayReport(
                name,
                rec.cameras[name].frames,
                len(ms),
                sum(m.raw is not None for m in ms) / max(len(ms), 1),
                None
                if time_mode == "virtual" or not lat
                else (float(np.median(lat)), float(np.quantile(lat, 0.95))),
                None
                if err is None
                else (float(np.median(err)), float(np.quantile(err, 0.95)), float(err.max())),
            )
        )
    return out
