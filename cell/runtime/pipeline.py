"""From camera frames to the latest marker measurement of each camera.

::

    capture thread ─Frame─▶ one-slot mailbox ─▶ tracker thread ─▶ MeasurementStore
      (per camera)           (drops counted)     (detect + filter)   (latest + history)

On wall time each camera has a capture thread and a tracker thread (OpenCV releases the
GIL, so trackers of several cameras run in parallel). On virtual time the clock calls
``TrackerStage.process`` directly at each frame's capture time: the same stage, another
scheduler.

A camera that can be triggered (``Camera.triggerable``) is not left free-running on wall
time: :class:`TickAlignedTrigger` exposes each frame just early enough that it is tracked
right before a control tick (its exposure-to-tracked time, delivery delay included, is
learnt from the recent frames), so the loop uses most frames within a millisecond or so
instead of waiting half a period on average for the next tick. The camera goes on
exposing at the trigger's times while frames are in flight (``capture_triggered``).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cell.core.types import FloatArray, Frame, MarkerDetection
from cell.runtime.rtthread import set_fifo
from cell.vision.image import ImageError, check_image
from drivers.base import ExposureSchedule

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Measurement:
    """One processed frame of one camera.

    Attributes:
        camera: camera name.
        seq: the frame's sequence number.
        t_capture: capture time (s, cell clock).
        t_done: when tracking finished (s, cell clock).
        t_received: when the frame reached the host, before tracking (s, cell clock).
        raw: the tracker's 4×2 points (px), or None when the marker was not found.
        points: the filtered 4×2 points (px) the controller uses, or None.
        detection: the tracker's full detection, or None.
        rejected: the filter rejected this frame (outlier or inconsistent).
    """

    camera: str
    seq: int
    t_capture: float
    t_done: float
    raw: FloatArray | None
    points: FloatArray | None
    detection: MarkerDetection | None
    rejected: bool = False
    t_received: float | None = None


class MeasurementStore:
    """The latest measurement per camera, plus a short history, safe across threads."""

    def __init__(self, cameras: list[str], history: int = 256) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, Measurement | None] = {c: None for c in cameras}
        self._last_seen: dict[str, Measurement | None] = {c: None for c in cameras}
        self._history: dict[str, collections.deque[Measurement]] = {
            c: collections.deque(maxlen=history) for c in cameras
        }
        self._changed = threading.Condition(self._lock)

    @property
    def cameras(self) -> list[str]:
        """Camera names, in configuration order."""
        return list(self._latest)

    def put(self, m: Measurement) -> None:
        """Record a processed frame."""
        with self._lock:
            self._latest[m.camera] = m
            if m.points is not None:
                self._last_seen[m.camera] = m
            self._history[m.camera].append(m)
            self._changed.notify_all()

    def latest(self, camera: str) -> Measurement | None:
        """The newest processed frame of ``camera``, found or not."""
        with self._lock:
            return self._latest[camera]

    def last_seen(self, camera: str) -> Measurement | None:
        """The newest frame of ``camera`` in which the marker was found."""
        with self._lock:
            return self._last_seen[camera]

    def since(self, camera: str, seq: int) -> list[Measurement]:
        """Frames of ``camera`` with a sequence number above ``seq``, oldest first."""
        with self._lock:
            return [m for m in self._history[camera] if m.seq > seq]

    def newest_seq(self, camera: str) -> int:
        """Sequence number of the newest frame of ``camera`` (−1 before the first)."""
        with self._lock:
            m = self._latest[camera]
            return -1 if m is None else m.seq


Detector = Callable[[Frame], tuple[MarkerDetection | None, FloatArray | None, bool]]


class TrackerStage:
    """Runs one camera's tracker and filter on a frame and records the measurement.

    ``detect_and_filter(frame)`` returns (detection, filtered points, rejected). It must
    not raise; any exception is counted (``errors``), kept in ``last_error`` until a frame
    is tracked again, and treated as "not found", so a bad frame never kills a camera
    thread. The first failure of a run is logged with its traceback, the others are only
    counted (a tracker failing on every frame would otherwise log 30 tracebacks a second).

    A frame that is not an H×W×3 BGR uint8 image of the camera's ``resolution`` (width,
    height in px) never reaches the tracker: it is counted in ``bad_frames``, its reason
    kept in ``last_bad_frame`` (logged when it changes), and it measures "not found", so the
    staleness check holds the robot as for a lost marker.
    """

    def __init__(
        self,
        camera: str,
        detect_and_filter: Detector,
        store: MeasurementStore,
        now: Callable[[], float],
        observer: Callable[[Frame, Measurement], None] | None = None,
        resolution: tuple[int, int] | None = None,
    ) -> None:
        self.camera = camera
        self.resolution = None if resolution is None else (int(resolution[0]), int(resolution[1]))
        self.bad_frames = 0
        self.last_bad_frame: str | None = None
        self._observer = observer
        self._detect = detect_and_filter
        self._store = store
        self._now = now
        self.errors = 0
        self.last_error: str | None = None  # the tracker's exception, until it tracks again
        self.processed = 0
        self.busy_s = 0.0
        # The newest frame and its measurement, for looking at what else is in view (the
        # dice) while the robot stands still.
        self.last: tuple[Frame, Measurement] | None = None

    def process(self, frame: Frame, t_received: float | None = None) -> Measurement:
        """Track one frame and store the result.

        ``t_received`` (s, cell clock) is when the frame reached the host; it defaults to
        the capture time (a virtual camera delivers instantly).
        """
        t0 = time.perf_counter()
        problem = self._refuse(frame)
        if problem is not None:
            detection, points, rejected = None, None, False
        else:
            try:
                detection, points, rejected = self._detect(frame)
            except Exception as exc:  # a tracker bug must not stop the camera
                self.errors += 1
                if self.last_error is None:
                    log.exception(
                        "tracker failed on %s frame %d (counted in /status; later failures are "
                        "not logged until it tracks again)",
                        self.camera,
                        frame.seq,
                    )
                self.last_error = f"{type(exc).__name__}: {exc}"
                detection, points, rejected = None, None, False
            else:
                if self.last_error is not None:
                    log.warning(
                        "tracker on %s works again after %d errors", self.camera, self.errors
                    )
                    self.last_error = None
        m = Measurement(
            camera=self.camera,
            seq=frame.seq,
            t_capture=frame.t_capture,
            t_done=self._now(),
            raw=None if detection is None else np.asarray(detection.points, dtype=float),
            points=points,
            detection=detection,
            rejected=rejected,
            t_received=frame.t_capture if t_received is None else t_received,
        )
        self._store.put(m)
        self.last = (frame, m)
        if self._observer is not None:
            try:
                self._observer(frame, m)
            except Exception:  # telemetry must never stop a camera
                log.exception("frame observer failed on %s", self.camera)
        self.processed += 1
        self.busy_s += time.perf_counter() - t0
        return m

    def _refuse(self, frame: Frame) -> str | None:
        """Why ``frame`` cannot be tracked (counted and logged), or None."""
        try:
            image = check_image(frame.image)
            problem = None
            if self.resolution is not None:
                h, w = image.shape[:2]
                if (w, h) != self.resolution:
                    problem = (
                        f"the image is {w}×{h} px, the camera's resolution is "
                        f"{self.resolution[0]}×{self.resolution[1]} px"
                    )
        except ImageError as exc:
            problem = str(exc)
        if problem is None:
            return None
        self.bad_frames += 1
        if problem != self.last_bad_frame:  # once per kind of problem, not every frame
            log.warning("camera %s: frame %d not tracked: %s", self.camera, frame.seq, problem)
        self.last_bad_frame = problem
        return problem


@dataclass(frozen=True)
class _Received:
    frame: Frame
    t_received: float


class Mailbox:
    """A one-slot 'latest frame' hand-over: a new frame replaces an unread one (a drop)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: _Received | None = None
        self._closed = False
        self.dropped = 0
        self.delivered = 0

    def put(self, frame: _Received) -> None:
        """Offer a frame; replaces (and counts as dropped) one not yet taken."""
        with self._cond:
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self._cond.notify()

    def take(self, timeout: float | None = None) -> _Received | None:
        """The newest frame, waiting up to ``timeout`` s; None on timeout or close."""
        with self._cond:
            if self._frame is None and not self._closed:
                self._cond.wait(timeout)
            frame, self._frame = self._frame, None
            if frame is not None:
                self.delivered += 1
            return frame

    def close(self) -> None:
        """Wake the reader for shutdown."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


def best_lead(
    delays: FloatArray,
    tick_s: float,
    margin_s: float = 0.0005,
    max_wait_s: float = math.inf,
    tracking: FloatArray | None = None,
) -> float:
    """The exposure lead (s) that gets frames tracked soonest before a tick, on average.

    A frame exposed ``lead`` before a tick of the grid ``k * tick_s`` and tracked ``d``
    later waits for the first tick at least ``margin_s`` after it: ``margin_s +
    (lead - margin_s - d) mod tick_s``. Only the lead's phase on the grid matters, and a
    frame that misses one tick waits for the next, not for "its own". Over the observed
    exposure-to-tracked times ``delays`` (s) this picks the phase with the least mean
    wait, among those that put one observed frame exactly ``margin_s`` before a tick (the
    mean only falls at those).

    Delays that vary by a fraction of a period get a lead just beyond nearly all of them;
    the mean then trades a frame that misses its tick (a period more) against a longer
    wait for all, so a spread of a few milliseconds at 100 Hz leaves the slowest tenth or
    so a tick later and the bulk just before its tick. A high quantile of the delays as
    the lead would instead put the bulk at an arbitrary point of the period once the
    slowest frames are a period behind the others, and a lead capped at a frame period
    would lose the phase of a delay longer than that. Delays spread over more than a
    period leave every phase about equally good.

    ``max_wait_s`` bounds the median over the frames of each one's time from its arrival
    at the host to its tick (s): its tracking time (``tracking``, s for each delay, the
    part of it after the frame arrived; 0 where not given) plus its wait once tracked.
    That is the latency the loop adds (the targets' arrival → command, less the tick's own
    work). Among the phases that keep the median within it, the least mean wait; where
    none does, the same among those of the least median. Without the bound, tracking
    times with a long tail (a busy 2-core machine: p99 6–8 ms for a 1 ms tracker) put
    every frame about 5 ms before its tick to save the slow ones a period, so the median
    waited that long and a frame that still missed waited 15 ms. A frame that misses its
    tick waits a period more than the median one: bounding the median bounds that tail.

    Returns the lead of that phase closest above the median delay (the frame's
    exposure-to-measurement allowance; every lead of one phase times frames alike).

    Raises ``ValueError`` for no delays, a non-positive period, or ``tracking`` of
    another length than ``delays``.
    """
    d = np.asarray(delays, dtype=float)
    if d.size == 0 or tick_s <= 0:
        raise ValueError("best_lead needs delays and a positive tick period")
    track = np.zeros_like(d) if tracking is None else np.asarray(tracking, dtype=float)
    if track.shape != d.shape:
        raise ValueError("best_lead needs one tracking time per delay")
    p = np.mod(d, tick_s)
    order = np.argsort(p, kind="stable")
    phase, track = p[order], track[order]
    # With e = lead − margin_s a candidate phase, the mean over frames of (e − p) mod h
    # is e − mean(p) + h·P(p > e), p the delays' phases.
    later = 1.0 - np.searchsorted(phase, phase, side="right") / phase.size
    mean_wait = phase - phase.mean() + tick_s * later
    # each frame's arrival-to-tick at each candidate: its tracking plus its wait (a frame
    # within 1e-12 s of the edge counts as on time: rounding)
    waits = np.mod(phase[:, None] - phase[None, :] + 1e-12, tick_s) + margin_s + track[None, :]
    median_wait = np.median(waits, axis=1)
    bounded = median_wait <= max_wait_s + 1e-9
    if not bounded.any():  # the least median then, and the least mean wait among those
        bounded = median_wait <= float(median_wait.min()) + 1e-9
    pick = int(np.argmin(np.where(bounded, mean_wait, np.inf)))
    best = float(np.mod(phase[pick] + margin_s, tick_s))
    return best + tick_s * math.ceil((float(np.median(d)) - best) / tick_s - 1e-9)


class TickAlignedTrigger:
    """When to expose a triggered camera so that its frame is ready just before a tick.

    Control ticks fall on the grid ``k * tick_s`` of the cell clock. The camera's frames
    are nominally ``1 / rate_hz`` apart, from ``phase_s``; frame n is assigned the first
    tick at least ``lead`` after its nominal time, and is exposed ``lead`` before that
    tick. ``lead`` is the time from exposure to a tracked measurement (render or readout,
    the delivery delay, then tracking), chosen from the recent frames' times so that a
    frame waits least for a tick on average (:func:`best_lead`): just beyond nearly all
    of them when they vary by a fraction of a period. The frame period then alternates between
    neighbouring multiples of the tick (30 and 40 ms for 30 Hz at 100 Hz) while averaging
    exactly ``rate_hz``; a camera faster than the loop gets at most one frame per tick.

    Pure arithmetic on the times it is given; the capture thread does the waiting.

    Args:
        rate_hz: the camera's frame rate (Hz).
        tick_s: the control loop's period (s).
        phase_s: the nominal time of frame 0 (s, cell clock); stagger cameras with it.
        lead_s: the initial exposure-to-measurement time (s), until frames are observed.
        margin_s: how long before its tick a frame is meant to be tracked (s).
        window: how many recent frames the lead is chosen from.
        max_wait_s: the longest the median frame may take from its arrival at the host
            to its tick (s): a frame tracked later misses it and waits a period more, not
            every frame this long.
    """

    def __init__(
        self,
        rate_hz: float,
        tick_s: float,
        phase_s: float = 0.0,
        lead_s: float = 0.02,
        margin_s: float = 0.0005,
        window: int = 60,
        max_wait_s: float = 0.003,
    ) -> None:
        if rate_hz <= 0 or tick_s <= 0:
            raise ValueError("rate_hz and tick_s must be positive")
        self.frame_s = 1.0 / rate_hz
        self.tick_s = tick_s
        self.phase_s = phase_s
        self.margin_s = margin_s
        self.max_wait_s = max_wait_s
        self._lead = lead_s
        # (exposure to tracked, arrival to tracked) of the recent frames (s)
        self._observed: collections.deque[tuple[float, float]] = collections.deque(maxlen=window)
        self._lock = threading.Lock()  # the tracker thread observes, the capture thread reads
        self._n: int | None = None

    @property
    def lead_s(self) -> float:
        """Exposure-to-measurement allowance (s) now used (:func:`best_lead` of the recent
        frames, once 10 are observed)."""
        with self._lock:
            seen = np.array(self._observed) if len(self._observed) >= 10 else None
        if seen is None:
            return self._lead
        return best_lead(seen[:, 0], self.tick_s, self.margin_s, self.max_wait_s, seen[:, 1])

    def observe(self, seconds: float, tracking_s: float = 0.0) -> None:
        """Record one frame's time from exposure to tracked measurement (s), and the part of
        it after the frame arrived at the host (s: tracking, and the hand-over to it)."""
        if math.isfinite(seconds) and seconds >= 0:
            track = tracking_s if math.isfinite(tracking_s) and tracking_s >= 0 else 0.0
            with self._lock:
                self._observed.append((seconds, min(track, seconds)))

    def next_exposure(self, now: float) -> float:
        """The next exposure time (s, cell clock) at or after ``now``.

        Nominal frames missed (a slow frame, a pause) are skipped, never made up in a burst.
        """
        lead = self.lead_s
        n_now = math.ceil((now - self.phase_s) / self.frame_s - 1e-9)
        n = n_now if self._n is None else max(self._n + 1, n_now - 1)
        while True:
            nominal = self.phase_s + n * self.frame_s
            tick = math.ceil((nominal + lead) / self.tick_s - 1e-9) * self.tick_s
            t = tick - lead
            if t >= now:
                self._n = n
                return t
            n += 1


class TriggerSchedule:
    """A :class:`TickAlignedTrigger`'s exposures as a camera's ``ExposureSchedule``: the
    next one is planned when first asked for and holds until the camera takes it.

    Args:
        trigger: the trigger that plans each exposure.
        now: the cell clock (s).
    """

    def __init__(self, trigger: TickAlignedTrigger, now: Callable[[], float]) -> None:
        self._trigger = trigger
        self._now = now
        self._next: float | None = None

    def peek(self) -> float:
        """The next exposure (s, cell clock), planned at the first call after a take."""
        if self._next is None:
            self._next = self._trigger.next_exposure(self._now())
        return self._next

    def take(self) -> float:
        """The next exposure, taken: the following one is planned afresh."""
        t = self.peek()
        self._next = None
        return t

    def reset(self) -> None:
        """Forget the planned exposure (the camera failed: plan from the time it is back)."""
        self._next = None


class CameraWorker:
    """Wall time: a capture thread and a tracker thread for one camera.

    With a ``trigger`` the capture thread has the camera expose at the trigger's times
    (``capture_triggered``), while earlier frames may still be on their way to the host;
    without one it takes whatever ``capture`` delivers. A frame's
    arrival is the camera's own ``Frame.t_arrival`` where it gives one, else the moment
    ``capture`` returned. ``on_fault(message)`` is called from the capture thread when
    ``capture`` starts failing (the message) and when frames flow again (None).

    With ``fifo_priority`` both threads ask for SCHED_FIFO at that priority (below the
    control loop's): a frame's path from arrival to measurement is then not queued behind
    the host's other work. On 2 cores with two 640×480 simulated cameras that took
    tracking's p99 from 8.5 to 3.8 ms for a tracker of about 1 ms. ``priority`` says what
    the threads got (``SCHED_FIFO n``, ``normal (why)``, or ``normal``).
    """

    def __init__(
        self,
        capture: Callable[[], Frame],
        stage: TrackerStage,
        *,
        now: Callable[[], float] | None = None,
        trigger: TickAlignedTrigger | None = None,
        capture_triggered: Callable[[ExposureSchedule], Frame] | None = None,
        on_fault: Callable[[str | None], None] | None = None,
        fifo_priority: int | None = None,
    ) -> None:
        if trigger is not None and (capture_triggered is None or now is None):
            raise ValueError("a triggered camera needs capture_triggered and now")
        self._capture = capture
        self._capture_triggered = capture_triggered
        self._now = now or time.monotonic
        self.trigger = trigger
        self._schedule = None if trigger is None else TriggerSchedule(trigger, self._now)
        self._stage = stage
        self.camera = stage.camera
        self.mailbox = Mailbox()
        self._stop = threading.Event()
        self.capture_errors = 0
        self.last_error: str | None = None
        self._on_fault = on_fault
        self.fifo_priority = fifo_priority
        self.priority = "normal"
        self._threads = [
            threading.Thread(
                target=self._capture_loop, name=f"capture-{stage.camera}", daemon=True
            ),
            threading.Thread(target=self._track_loop, name=f"track-{stage.camera}", daemon=True),
        ]

    def start(self) -> None:
        """Start both threads (at ``fifo_priority`` where the OS allows it)."""
        for t in self._threads:
            t.start()
        if self.fifo_priority is not None:
            got = [
                set_fifo(self.fifo_priority, t.native_id)
                for t in self._threads
                if t.native_id is not None  # set once started
            ]
            refused = [g for g in got if not g.startswith("SCHED_FIFO")]
            self.priority = (refused or got or ["normal"])[0]

    def stop(self) -> None:
        """Stop both threads and wait for them."""
        self._stop.set()
        self.mailbox.close()
        for t in self._threads:
            t.join(timeout=2.0)

    def _capture_loop(self) -> None:
        while not self._stop.is_set():
            try:
                if self._schedule is not None and self._capture_triggered is not None:
                    frame = self._capture_triggered(self._schedule)
                else:
                    frame = self._capture()
            except Exception as exc:  # the camera is gone; staleness raises the fault
                if self._schedule is not None:
                    self._schedule.reset()
                self.capture_errors += 1
                if str(exc) != self.last_error:
                    self._notify(str(exc))
                self.last_error = str(exc)
                self._stop.wait(0.1)
                continue
            if self.last_error is not None:
                self.last_error = None
                self._notify(None)
            arrival = frame.t_arrival if frame.t_arrival is not None else self._now()
            self.mailbox.put(_Received(frame, arrival))

    def _notify(self, message: str | None) -> None:
        if self._on_fault is not None:
            try:
                self._on_fault(message)
            except Exception:  # a listener's bug must not stop the camera
                log.exception("camera fault listener failed on %s", self.camera)

    def _track_loop(self) -> None:
        while not self._stop.is_set():
            got = self.mailbox.take(timeout=0.1)
            if got is not None:
                m = self._stage.process(got.frame, got.t_received)
                if self.trigger is not None:
                    self.trigger.observe(m.t_done - m.t_capture, m.t_done - got.t_received)
