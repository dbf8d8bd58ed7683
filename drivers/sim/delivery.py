"""A simulated camera's delivery delay (``delay_ms``) in real-time pacing.

A USB or GigE camera hands a frame to the host some time after its exposure (readout and
transfer), while it already exposes the next ones. :class:`DeliveryLine` does that for a
free-running simulated camera on the wall clock: frames are exposed at the camera's rate and
each is handed out at ``t_capture + delay`` (or when its render finished, if later: the
render is the simulated camera's own readout), several in flight when the delay is longer
than a frame period. On virtual time there is no line: the frame carries its arrival time
and the runtime's virtual clock delivers it then.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from collections.abc import Callable

from cell.core.types import Frame


class DeliveryLine:
    """Frames in flight from exposure to the host, oldest first.

    Args:
        delay_s: exposure to arrival (s).
        now: the cell clock's current time (s), the clock of ``Frame.t_capture``.
    """

    def __init__(self, delay_s: float, now: Callable[[], float]) -> None:
        self.delay_s = delay_s
        self._now = now
        self._pending: collections.deque[Frame] = collections.deque()

    def stamp(self, frame: Frame) -> Frame:
        """``frame`` with its arrival: ``delay_s`` after its exposure, or now if later."""
        return dataclasses.replace(
            frame, t_arrival=max(frame.t_capture + self.delay_s, self._now())
        )

    def wait_for(self, frame: Frame) -> Frame:
        """Block until ``frame``'s arrival time, then return it."""
        assert frame.t_arrival is not None
        wait = frame.t_arrival - self._now()
        if wait > 0:
            time.sleep(wait)
        return frame

    def pull(self, expose: Callable[[], Frame], next_exposure: Callable[[], float]) -> Frame:
        """The next frame to arrive: exposes (``expose()``, which waits for its own frame
        time and renders) every frame due before the oldest one in flight arrives, then
        waits for that one. ``next_exposure()`` is the cell time of the next exposure. A
        frame that has arrived already goes out at once (a render slower than the frame
        period does not queue a second render before it)."""
        while True:
            head = self._pending[0].t_arrival if self._pending else None
            if head is not None and head <= max(next_exposure(), self._now()):
                return self.wait_for(self._pending.popleft())
            self._pending.append(self.stamp(expose()))
