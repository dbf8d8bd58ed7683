"""``source: opencv``: a USB (V4L2) camera, a video file or a network stream as a ``Camera``.

::

    reader thread (owns the VideoCapture) ─Frame─▶ one-slot hand-over ─▶ capture()
      grab → arrival time → retrieve            (a device overwrites; a file waits)

The reader thread reads the device all the time, so that the driver's buffers never fill
with stale frames, and stamps each frame with the monotonic clock the moment ``grab``
returns: the frame's arrival at the host (``Frame.t_arrival``), which latency is counted
from. Where the backend reports the exposure's own time (a V4L2 buffer timestamp, on the
same monotonic clock) it becomes ``Frame.t_exposure`` and the frame's ``t_capture``;
elsewhere ``t_capture`` is the arrival.

A failed read (the device unplugged, the stream cut) is a camera fault: ``capture`` raises
``DriverUnavailable`` naming it, which the runtime's capture thread reports, and the reader
reopens the device with exponential backoff until it is back. The reader thread catches
everything: it never dies while the camera is open. A video file that ends is a fault too
(cut short, when it holds fewer frames than its header says), and is not reopened unless
``loop`` is set.

Dropped frames are counted two ways: frames the device skipped (a gap in the arrival
times of more than 1.5 frame periods) and frames the reader overwrote before ``capture``
took them.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from cell.core.errors import DriverUnavailable
from cell.core.types import Frame, Image
from drivers.base import Camera
from drivers.camera.config import GIGE_UNSUPPORTED, OpenCVCameraConfig

__all__ = ["CameraStats", "OpenCVCamera", "Setting", "open_capture"]

log = logging.getLogger(__name__)

_BACKENDS = {
    "any": cv2.CAP_ANY,
    "v4l2": cv2.CAP_V4L2,
    "ffmpeg": cv2.CAP_FFMPEG,
    "gstreamer": cv2.CAP_GSTREAMER,
}
# V4L2's auto-exposure menu: 1 manual, 3 aperture priority (automatic); V4L2's absolute
# exposure is in units of 100 µs.
_V4L2_MANUAL, _V4L2_AUTO = 1.0, 3.0
_V4L2_EXPOSURE_PER_MS = 10.0
# A backend timestamp is taken for the exposure only when it lies this close before arrival.
_MAX_EXPOSURE_TO_ARRIVAL_S = 1.0


@dataclass(frozen=True)
class Setting:
    """One setting asked of a device, and what the device then reported.

    Attributes:
        name: the config key (``resolution``, ``rate_hz``, ``exposure``, ``gain``, ...).
        asked: the value asked for (None: left as the device has it).
        got: the value the device reports after the request (None: it reports nothing).
        accepted: the device took the value asked (True where nothing was asked).
    """

    name: str
    asked: Any
    got: Any
    accepted: bool

    def describe(self) -> str:
        """One line for an operator."""
        if self.asked is None:
            return f"{self.name}: {self.got} (device default)"
        verdict = "accepted" if self.accepted else "REFUSED"
        return f"{self.name}: asked {self.asked}, device reports {self.got} ({verdict})"


@dataclass(frozen=True)
class CameraStats:
    """Counters of one OpenCV camera since it was built.

    Attributes:
        frames: frames read from the device.
        delivered: frames handed to ``capture``.
        dropped_device: frames the device skipped (gaps in the arrival times).
        dropped_overwritten: frames read but replaced before ``capture`` took them.
        reconnects: times the device was reopened after a fault.
        fault: the current fault, or None while frames flow.
    """

    frames: int
    delivered: int
    dropped_device: int
    dropped_overwritten: int
    reconnects: int
    fault: str | None

    @property
    def dropped(self) -> int:
        """All dropped frames."""
        return self.dropped_device + self.dropped_overwritten


def _device_arg(device: int | str) -> int | str:
    if isinstance(device, str) and device.strip().isdigit():
        return int(device)
    return device


def _is_file(device: int | str) -> bool:
    return isinstance(device, str) and os.path.isfile(device)


def open_capture(config: OpenCVCameraConfig) -> cv2.VideoCapture:
    """Open ``config.device`` with ``cv2.VideoCapture``; raises ``DriverUnavailable``."""
    if config.backend == "gige":  # refused at load already; a hand-built config lands here
        raise DriverUnavailable(GIGE_UNSUPPORTED, camera=config.name)
    device = _device_arg(config.device)
    api = _BACKENDS[config.backend]
    params: list[int] = []
    if isinstance(device, str) and "://" in device:  # a network stream (FFmpeg's timeouts)
        # a stream that stalls must come back from grab(), so that its fault is seen
        ms = int(config.read_timeout_s * 1000)
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
    cap = cv2.VideoCapture(device, api, params) if params else cv2.VideoCapture(device, api)
    if not cap.isOpened():
        cap.release()
        raise DriverUnavailable(
            f"camera {config.name!r}: OpenCV cannot open {config.device!r}"
            + ("" if config.backend == "any" else f" with the {config.backend} backend"),
            camera=config.name,
            device=str(config.device),
        )
    return cap


def _close(a: float, b: float, rel: float = 0.02) -> bool:
    return abs(a - b) <= rel * max(abs(a), abs(b), 1e-9)


def apply_settings(cap: cv2.VideoCapture, config: OpenCVCameraConfig) -> list[Setting]:
    """Ask the device for the config's settings and read back what it took."""
    out: list[Setting] = []
    v4l2 = cap.getBackendName() == "V4L2"
    if _is_file(_device_arg(config.device)):
        w, h = cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)
        out.append(Setting("resolution", None, (int(w), int(h)), True))
        out.append(Setting("rate_hz", None, round(cap.get(cv2.CAP_PROP_FPS), 3), True))
        return out
    if config.fourcc is not None:
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*config.fourcc))
        code = int(cap.get(cv2.CAP_PROP_FOURCC))
        cc = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)) if code else None
        out.append(Setting("fourcc", config.fourcc, cc, cc == config.fourcc))
    if config.resolution is not None:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, config.resolution[0])
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, config.resolution[1])
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    asked_res = None if config.resolution is None else tuple(config.resolution)
    out.append(Setting("resolution", asked_res, (w, h), asked_res in (None, (w, h))))
    if config.rate_hz is not None:
        cap.set(cv2.CAP_PROP_FPS, config.rate_hz)
    fps = cap.get(cv2.CAP_PROP_FPS)
    out.append(
        Setting(
            "rate_hz",
            config.rate_hz,
            round(fps, 3) if fps > 0 else None,
            config.rate_hz is None or (fps > 0 and _close(fps, config.rate_hz)),
        )
    )
    manual, auto = (_V4L2_MANUAL, _V4L2_AUTO) if v4l2 else (0.25, 0.75)
    if config.exposure_ms is None:
        ok = cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, auto)
        out.append(Setting("exposure", "auto", "auto" if ok else "unknown", ok))
    else:
        cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, manual)
        raw = config.exposure_ms * (_V4L2_EXPOSURE_PER_MS if v4l2 else 1.0)
        ok = cap.set(cv2.CAP_PROP_EXPOSURE, raw)
        got_raw = cap.get(cv2.CAP_PROP_EXPOSURE)
        got_ms = got_raw / (_V4L2_EXPOSURE_PER_MS if v4l2 else 1.0)
        out.append(
            Setting(
                "exposure_ms", config.exposure_ms, round(got_ms, 3), ok and _close(got_raw, raw)
            )
        )
    if config.gain is not None:
        ok = cap.set(cv2.CAP_PROP_GAIN, config.gain)
        got_gain = cap.get(cv2.CAP_PROP_GAIN)
        out.append(Setting("gain", config.gain, got_gain, ok and _close(got_gain, config.gain)))
    else:
        out.append(Setting("gain", None, "auto (left to the device)", True))
    return out


class OpenCVCamera(Camera):
    """A camera that ``cv2.VideoCapture`` opens, read by a thread of its own.

    The device is opened when the camera is built; a device that cannot be opened then
    raises ``DriverUnavailable`` at once (a cell does not start on a camera it lacks).
    Later faults are survived: see the module docstring.

    Args:
        config: the camera's config entry.
        origin: the ``time.monotonic()`` reading that is 0 on the cell's clock, so that
            frame times and the control loop share one time base.
    """

    def __init__(self, config: OpenCVCameraConfig, *, origin: float = 0.0) -> None:
        self.config = config
        self.name = config.name
        self._origin = origin
        self._is_file = _is_file(_device_arg(config.device))
        cap = open_capture(config)
        self.backend = cap.getBackendName()
        self.settings: list[Setting] = apply_settings(cap, config)
        self._set_shape(cap)
        self._expected = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if self._is_file else 0
        self._cond = threading.Condition()
        self._slot: Frame | None = None
        self._stop = threading.Event()
        self._seq = 0
        self._frames = self._delivered = self._dropped_device = self._overwritten = 0
        self._reconnects = 0
        self._fault: str | None = None
        for s in self.settings:
            log.info("camera %s (%s): %s", self.name, self.backend, s.describe())
        self._thread = threading.Thread(
            target=self._read_loop, args=(cap,), name=f"opencv-{self.name}", daemon=True
        )
        self._thread.start()

    def _set_shape(self, cap: cv2.VideoCapture) -> None:
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.resolution = (w, h)
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.rate_hz = float(fps) if math.isfinite(fps) and fps > 0 else 30.0

    # --- what the runtime reads -----------------------------------------------------------

    @property
    def fault(self) -> str | None:
        """The current fault (one sentence), or None while frames flow."""
        with self._cond:
            return self._fault

    @property
    def dropped_frames(self) -> int:
        """Frames the device skipped plus frames overwritten before ``capture`` took them."""
        return self.stats().dropped

    def stats(self) -> CameraStats:
        """Frame, drop and reconnection counters."""
        with self._cond:
            return CameraStats(
                self._frames,
                self._delivered,
                self._dropped_device,
                self._overwritten,
                self._reconnects,
                self._fault,
            )

    def capture(self) -> Frame:
        """The next frame; waits up to ``read_timeout_s``.

        Raises:
            DriverUnavailable: the camera has a fault (named in the message), gives no
                frame within ``read_timeout_s``, or is closed.
        """
        deadline = time.monotonic() + self.config.read_timeout_s
        with self._cond:
            while self._slot is None:
                if self._stop.is_set():
                    raise DriverUnavailable(f"camera {self.name!r} has been closed")
                if self._fault is not None:
                    raise DriverUnavailable(self._fault, camera=self.name)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DriverUnavailable(
                        f"camera {self.name!r}: no frame for {self.config.read_timeout_s:g} s",
                        camera=self.name,
                    )
                self._cond.wait(min(left, 0.1))
            frame, self._slot = self._slot, None
            self._delivered += 1
            self._cond.notify_all()
            return frame

    def close(self) -> None:
        """Stop the reader thread and release the device."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout=5.0)

    # --- the reader thread ----------------------------------------------------------------

    def _set_fault(self, message: str | None) -> None:
        with self._cond:
            if message != self._fault and message is not None:
                log.warning("camera %s: %s", self.name, message)
            self._fault = message
            self._cond.notify_all()

    def _hand_over(self, frame: Frame) -> None:
        with self._cond:
            if self._is_file:
                # a file loses nothing: wait until the previous frame was taken
                while self._slot is not None and not self._stop.is_set():
                    self._cond.wait(0.1)
            elif self._slot is not None:
                self._overwritten += 1
            self._slot = frame
            self._cond.notify_all()

    def _read_one(self, cap: cv2.VideoCapture, last_arrival: float | None) -> Frame | None:
        ok = cap.grab()
        mono = time.monotonic()
        image: Image | None = None
        if ok:
            ok, got = cap.retrieve()
            image = None if got is None else np.asarray(got, dtype=np.uint8)
        if not ok or image is None:
            return None
        t_arrival = mono - self._origin
        t_exposure = None
        if self.backend == "V4L2":
            stamp = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if 0.0 <= mono - stamp <= _MAX_EXPOSURE_TO_ARRIVAL_S:
                t_exposure = stamp - self._origin
        if last_arrival is not None and not self._is_file:
            gap = t_arrival - last_arrival
            period = 1.0 / self.rate_hz
            if gap > 1.5 * period:
                with self._cond:
                    self._dropped_device += round(gap / period) - 1
        frame = Frame(
            camera=self.name,
            seq=self._seq,
            t_capture=t_exposure if t_exposure is not None else t_arrival,
            image=image,
            t_exposure=t_exposure,
            t_arrival=t_arrival,
        )
        self._seq += 1
        with self._cond:
            self._frames += 1
        return frame

    def _ended(self, read_in_this_open: int) -> str:
        where = f"camera {self.name!r}: video file {self.config.device}"
        if self._expected > 0 and read_in_this_open < self._expected:
            return (
                f"{where} is cut short: read failed after {read_in_this_open} of its "
                f"{self._expected} frames"
            )
        return f"{where} ended after {read_in_this_open} frames"

    def _read_loop(self, cap: cv2.VideoCapture | None) -> None:
        """Read, hand over, and on a failed read reopen with backoff; never raises."""
        first, longest = self.config.reconnect_s
        backoff = first
        last_arrival: float | None = None
        read_here = 0
        next_due = time.monotonic()
        while not self._stop.is_set():
            try:
                if cap is None:
                    if self._stop.wait(backoff):
                        break
                    try:
                        cap = open_capture(self.config)
                    except DriverUnavailable as exc:
                        backoff = min(2.0 * backoff, longest)
                        self._set_fault(f"{exc.message}; retrying in {backoff:g} s")
                        continue
                    self.settings = apply_settings(cap, self.config)
                    with self._cond:
                        self._reconnects += 1
                    last_arrival, read_here = None, 0
                    log.info("camera %s: reopened %s", self.name, self.config.device)
                if self._is_file and self.config.pace:
                    delay = next_due - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        break
                    next_due = max(next_due + 1.0 / self.rate_hz, time.monotonic() - 0.1)
                frame = self._read_one(cap, last_arrival)
                if frame is None:
                    cap.release()
                    cap = None
                    if self._is_file:
                        self._set_fault(self._ended(read_here))
                        if not self.config.loop:
                            self._stop.wait()  # a file does not come back by itself
                            break
                    else:
                        self._set_fault(
                            f"camera {self.name!r}: reading {self.config.device!r} failed "
                            "(unplugged or stream cut); reconnecting"
                        )
                    continue
                read_here += 1
                last_arrival = frame.t_arrival
                backoff = first
                if self._fault is not None:
                    self._set_fault(None)
                self._hand_over(frame)
            except Exception as exc:  # the reader must outlive any backend surprise
                log.exception("camera %s: reader error", self.name)
                self._set_fault(f"camera {self.name!r}: {exc}")
                if cap is not None:
                    cap.release()
                    cap = None
        if cap is not None:
            cap.release()
