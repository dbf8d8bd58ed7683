"""A simulated camera's delivery delay (``delay_ms``) in real-time pacing.

A USB or GigE camera hands a frame to the host some time after its exposure (readout and
transfer), while it already exposes the next ones. :class:`DeliveryLine` does that for a
simulated camera on the wall clock: frames are exposed at the camera's times and each is
handed out at ``t_capture + delay`` (or when its render finished, if later: the render is
the simulated camera's own readout), several in flight when the delay is longer than a
frame period. A render runs in the camera's worker process while the line waits, so a
frame in flight is handed out at its arrival even while the next one is being drawn (a
line that waited for each render before handing out the frame ahead of it made that
frame up to a render late: 15 ms at 640×480 with a 45 ms delay). On virtual time there is
no line: the frame carries its arrival time and the runtime's virtual clock delivers it
then.

A triggered GigE camera's latency from exposure to host is nearly constant; a render's
time is not (640×480 frames of two cameras took 19.5 ms to arrive at the median and
33.8 ms at p99 in ``cell bench runtime`` on the 2-core machine). With ``steady`` the line
stands for such a camera: a frame arrives at exposure + a latency held constant
(:attr:`DeliveryLine.latency_s`), so that a loop can time its exposures to its ticks, and
a frame drawn later than that arrives when drawn. The latency is learnt from the renders
as a ratchet: the 98th percentile (``STEADY_QUANTILE``) of the first ``window`` frames,
raised to the recent ones' when more than a tenth of them come later, lowered only when
ten windows in a row were all drawn 3 ms sooner. A latency that followed a moving
percentile instead moved by 12 ms within 15 s, and the exposures' phase with it, and each
raise shifts the phase that the loop's exposure lead has to learn again. A frame is never
held beyond twice the recent renders' median: a latency learnt from a loaded machine's
first frames (134 ms, once) otherwise held every frame of that camera too long for the
loop's stale bound until ten quicker windows had passed.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from collections.abc import Callable
from typing import Final, Protocol

import numpy as np

from cell.core.types import Frame

# The share of renders a steady line's latency is meant to hold (the rest arrive late).
STEADY_QUANTILE: Final = 0.98


class Sensor(Protocol):
    """A camera's exposures as the line drives them: one frame is drawn at a time."""

    def begin(self) -> None:
        """Wait for the next frame's time, expose it and start drawing it; returns at once
        after that."""

    def ready(self, timeout: float) -> bool:
        """Whether the frame begun is drawn within ``timeout`` (s)."""

    def end(self) -> Frame:
        """The frame begun (waiting for its render if need be), with its exposure time."""


class BlockingSensor:
    """A :class:`Sensor` for a camera that draws each frame in the caller's thread
    (``expose()`` waits for the frame time and renders): no frame is handed out while one
    is drawn, so a frame in flight may go out up to a render late."""

    def __init__(self, expose: Callable[[], Frame]) -> None:
        self._expose = expose
        self._frame: Frame | None = None

    def begin(self) -> None:
        self._frame = self._expose()

    def ready(self, timeout: float) -> bool:
        del timeout
        return True

    def end(self) -> Frame:
        frame, self._frame = self._frame, None
        if frame is None:
            raise RuntimeError("no exposure was begun")
        return frame


class DeliveryLine:
    """Frames in flight from exposure to the host, oldest first.

    Args:
        delay_s: exposure to arrival (s), at least.
        now: the cell clock's current time (s), the clock of ``Frame.t_capture``.
        sleep: waits that many seconds (``time.sleep``; a test's clock may pass its own).
        steady: a constant latency, learnt from the renders (see the module docstring).
        window: how many recent frames ``steady`` learns from.
    """

    def __init__(
        self,
        delay_s: float,
        now: Callable[[], float],
        sleep: Callable[[float], None] = time.sleep,
        *,
        steady: bool = False,
        window: int = 60,
    ) -> None:
        self.delay_s = delay_s
        self.steady = steady
        self._now = now
        self._sleep = sleep
        self._pending: collections.deque[Frame] = collections.deque()
        self._drawing = False  # a frame was begun and not yet ended
        self._recent: collections.deque[float] = collections.deque(maxlen=window)
        self._sooner: collections.deque[float] = collections.deque(maxlen=10 * window)
        self._held: float | None = None  # the learnt latency (s)
        self._cap = math.inf  # twice the recent renders' median (s)

    @property
    def latency_s(self) -> float:
        """Exposure to arrival (s) of a frame drawn by then: ``delay_s``, or with ``steady``
        the larger of it and the latency learnt from the renders (once a window is seen),
        at most twice the recent renders' median."""
        if not self.steady or self._held is None:
            return self.delay_s
        return max(self.delay_s, min(self._held, self._cap))

    def _learn(self, drawn_after: float) -> None:
        """Ratchet the held latency on one more frame's exposure-to-drawn time (s)."""
        self._recent.append(drawn_after)
        self._sooner.append(drawn_after)
        if len(self._recent) < (self._recent.maxlen or 1):
            return
        recent = np.array(self._recent)
        self._cap = 2.0 * float(np.median(recent))
        if self._held is None or float(np.mean(recent > self._held)) > 0.1:
            self._held = float(np.quantile(recent, STEADY_QUANTILE))
            self._sooner.clear()
        elif len(self._sooner) == self._sooner.maxlen and max(self._sooner) < self._held - 0.003:
            self._held = float(np.quantile(np.array(self._sooner), STEADY_QUANTILE))
            self._sooner.clear()

    def stamp(self, frame: Frame) -> Frame:
        """``frame``, drawn now, with its arrival: :attr:`latency_s` after its exposure, or
        now if later."""
        now = self._now()
        if self.steady:
            self._learn(now - frame.t_capture)
        return dataclasses.replace(frame, t_arrival=max(frame.t_capture + self.latency_s, now))

    def wait_for(self, frame: Frame) -> Frame:
        """Block until ``frame``'s arrival time, then return it."""
        assert frame.t_arrival is not None
        wait = frame.t_arrival - self._now()
        if wait > 0:
            self._sleep(wait)
        return frame

    def pull(self, sensor: Sensor, next_exposure: Callable[[], float]) -> Frame:
        """The next frame to arrive. Every frame due (``next_exposure()``, the cell time of
        the next exposure) before the oldest one in flight arrives is begun, and drawn
        while that one waits; the oldest goes out at its arrival, whether or not a render
        is under way. A frame that has arrived already goes out at once (a render slower
        than the frame period does not queue a second render before it)."""
        try:
            while True:
                head = self._pending[0].t_arrival if self._pending else None
                if not self._drawing:
                    if head is not None and head <= max(next_exposure(), self._now()):
                        return self.wait_for(self._pending.popleft())
                    sensor.begin()
                    self._drawing = True
                    continue
                if head is not None and not sensor.ready(head - self._now()):
                    return self.wait_for(self._pending.popleft())
                frame = sensor.end()
                self._drawing = False
                self._pending.append(self.stamp(frame))
        except BaseException:
            self._drawing = False  # a failed camera begins afresh
            raise
