"""``source: replay``: a recording (``cell record``) played back through the ``Camera`` interface.

Two paces. On wall time (``time: wall``) each frame is handed over at its recorded time
after the start, its capture, arrival and exposure times shifted by the same offset: the
recorded timing, jitter, drops and delivery delay included, is what the runtime sees. On
virtual time (``time: virtual``) the virtual clock asks for one frame per recorded frame
period and gets the next frame, every frame exactly once, stamped with the clock's time.

A recording cannot answer the robot's motion, so a replayed cell is measurement only: its
robot is :class:`ReplayRobot`, which reports the recorded joints (where the recording has
them) and refuses every motion with ``MeasurementOnly`` (code ``INVALID_STATE``). The
runtime refuses motion jobs before they reach it (``DriverCapabilities.motion``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np

from cell.core.errors import DriverUnavailable, MeasurementOnly
from cell.core.types import FloatArray, Frame, Image, JointState
from drivers.base import Camera, DriverCapabilities, GripperResult, RobotDriver
from drivers.camera.config import ReplayCameraConfig
from drivers.camera.recording import FrameRecord, Recording

__all__ = ["PlaybackStart", "ReplayCamera", "ReplayRobot", "ReplayTimeline"]


class ReplayTimeline:
    """The virtual time of a replay: nothing to simulate, the clock just moves (s)."""

    def __init__(self) -> None:
        self._t = 0.0

    @property
    def time(self) -> float:
        """The replay's clock (s)."""
        return self._t

    def advance_to(self, t: float) -> None:
        """Move the clock to ``t`` (s); it never goes back."""
        self._t = max(self._t, float(t))


class PlaybackStart:
    """The moment a wall-time replay starts (``time.monotonic()``), shared by the cameras of
    one recording so that they stay in step: the first camera's first capture sets it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._t: float | None = None

    def get(self) -> float:
        """The start, set now if nobody has yet."""
        with self._lock:
            if self._t is None:
                self._t = time.monotonic()
            return self._t


class ReplayCamera(Camera):
    """One recorded camera, played back.

    Args:
        config: the camera's config entry.
        recording: the recording it plays.
        timeline: virtual time: the replay's clock (frames are stamped with its time).
        origin: wall time: the ``time.monotonic()`` reading that is 0 on the cell clock;
            playback starts at the first ``capture``.
        t0: wall time: the recorded time (s) that plays at the start (default: this
            camera's first frame; give the earliest of all cameras to keep them in step).
        start: wall time: the playback's start, shared with the recording's other
            cameras (default: this camera's own, at its first capture).
    """

    def __init__(
        self,
        config: ReplayCameraConfig,
        recording: Recording,
        *,
        timeline: ReplayTimeline | None = None,
        origin: float = 0.0,
        t0: float | None = None,
        start: PlaybackStart | None = None,
    ) -> None:
        rec = recording.camera(config.recorded)
        self.config = config
        self.name = config.name
        self.rate_hz = rec.rate_hz
        self.resolution = rec.resolution
        self.recorded = rec
        self._recording = recording
        self._timeline = timeline
        self._origin = origin
        self._records = recording.records(config.recorded)
        self._t0 = t0 if t0 is not None else (self._records[0].t_capture if self._records else 0.0)
        self._frames: Iterator[tuple[FrameRecord, Image]] = recording.frames(config.recorded)
        self._playback = start or PlaybackStart()
        self._lock = threading.Lock()
        self._closed = False
        self.delivered = 0
        #: the sidecar line of the frame delivered last (None before the first)
        self.current: FrameRecord | None = None

    @property
    def virtual(self) -> bool:
        """Frame by frame on a virtual clock (else recorded speed on the wall clock)."""
        return self._timeline is not None

    def capture(self) -> Frame:
        """The next recorded frame (wall time: at its recorded moment).

        Raises:
            DriverUnavailable: the recording has ended, or the camera is closed.
        """
        with self._lock:
            if self._closed:
                raise DriverUnavailable(f"camera {self.name!r} has been closed")
            got = next(self._frames, None)
            if got is None:
                raise DriverUnavailable(
                    f"camera {self.name!r}: the replay of {self.recorded.video.name} ended "
                    f"after {self.delivered} frames",
                    camera=self.name,
                )
            rec, image = got
            if self._timeline is not None:
                t = self._timeline.time
                frame = Frame(self.name, rec.seq, t, image)
            else:
                start = self._playback.get()
                base = start - self._origin - self._t0  # recorded time -> cell clock
                due = start + (rec.t_capture - self._t0)
                # a frame arrives when it arrived: wait for the later of the two times
                if rec.t_arrival is not None:
                    due = max(due, start + (rec.t_arrival - self._t0))
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                frame = Frame(
                    self.name,
                    rec.seq,
                    rec.t_capture + base,
                    image,
                    t_exposure=None if rec.t_exposure is None else rec.t_exposure + base,
                    t_arrival=None if rec.t_arrival is None else rec.t_arrival + base,
                )
            self.current = rec
            self.delivered += 1
            return frame

    def close(self) -> None:
        """Stop playing; later captures raise ``DriverUnavailable``."""
        with self._lock:
            self._closed = True
            close = getattr(self._frames, "close", None)
            if close is not None:
                close()


_REFUSAL = "a replayed cell is measurement only: the recording cannot answer motion"


class ReplayRobot(RobotDriver):
    """The robot of a replayed cell: it reports the recorded joints and never moves.

    Args:
        camera: the replayed camera whose frames' recorded joints are the state (None,
            or a recording without joints: the state is all zeros, flagged in ``faults``).
        joint_limits: (lower, upper) rad, for the runtime's limits (never used to move).
    """

    def __init__(
        self, camera: ReplayCamera | None, joint_limits: tuple[FloatArray, FloatArray]
    ) -> None:
        self._camera = camera
        self._limits = joint_limits

    @property
    def capabilities(self) -> DriverCapabilities:
        virtual = self._camera is not None and self._camera.virtual
        return DriverCapabilities(
            streaming=False, max_rate_hz=0.0, gripper=False, virtual_time=virtual, motion=False
        )

    @property
    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        return self._limits

    @property
    def max_joint_speed(self) -> FloatArray:
        return np.full(6, 1e-9)

    async def connect(self) -> None:
        return None

    async def close(self) -> None:
        return None

    async def state(self) -> JointState:
        """The recorded joints of the frame played last (rad), where recorded."""
        rec = None if self._camera is None else self._camera.current
        joints = None if rec is None or rec.truth is None else rec.truth.get("joints")
        if rec is None or joints is None:
            return JointState(
                q=np.zeros(6),
                dq=np.zeros(6),
                t=0.0 if rec is None else rec.t_capture,
                faults=("measurement only: the recording holds no joint angles",),
            )
        return JointState(q=np.asarray(joints, dtype=float), dq=np.zeros(6), t=rec.t_capture)

    async def move_joints(self, q: FloatArray, duration: float) -> None:
        raise MeasurementOnly(_REFUSAL, reason="MEASUREMENT_ONLY")

    async def stream(self, q: FloatArray) -> None:
        raise MeasurementOnly(_REFUSAL, reason="MEASUREMENT_ONLY")

    async def stop(self) -> None:
        return None  # nothing moves: holding is what it always does

    async def set_gripper(self, closed: bool) -> GripperResult:
        raise MeasurementOnly(_REFUSAL, reason="MEASUREMENT_ONLY")
