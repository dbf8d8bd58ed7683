"""The robot's recent joint readings, for delay compensation (:mod:`cell.core.delay`).

The servo loop appends the driver's joint state at every tick it reads it, and asks where
the joints were when a camera frame was exposed. A ring of preallocated arrays: no
allocation per tick, and the oldest readings fall off once ``size`` are held.
"""

from __future__ import annotations

import numpy as np

from cell.core.types import N_JOINTS, FloatArray


class JointHistory:
    """The last ``size`` joint readings (t, q) of one robot, oldest first.

    Times are seconds on the cell clock, joints rad. Written and read by the loop's own
    thread only.
    """

    def __init__(self, size: int) -> None:
        if size < 2:
            raise ValueError("a joint history needs room for at least 2 readings")
        self._t = np.empty(size, dtype=np.float64)
        self._q = np.empty((size, N_JOINTS), dtype=np.float64)
        self._n = 0  # readings ever appended

    def __len__(self) -> int:
        return min(self._n, self._t.size)

    def append(self, t: float, q: FloatArray) -> None:
        """Record the reading ``q`` (rad) taken at ``t`` (s); a reading not newer than the
        last replaces it (a driver that has not sent a new state since)."""
        size = self._t.size
        if self._n and t <= self._t[(self._n - 1) % size]:
            self._q[(self._n - 1) % size] = q
            return
        i = self._n % size
        self._t[i] = t
        self._q[i] = q
        self._n += 1

    def at(self, t: float) -> FloatArray:
        """The joints (6,) rad at ``t``: interpolated between readings, held outside them
        (:func:`cell.core.delay.joints_at` over the readings held).

        A frame is a few ticks old, so the search walks back from the newest reading: a
        handful of scalar reads, no array built (this runs per camera per tick).

        Raises:
            ValueError: before the first reading.
        """
        n = len(self)
        if not n:
            raise ValueError("the joint history is empty")
        size = self._t.size
        i = (self._n - 1) % size  # the newest
        if t >= self._t[i]:
            newest: FloatArray = self._q[i].copy()
            return newest
        for _ in range(n - 1):
            j, i = i, (i - 1) % size
            ti = float(self._t[i])
            if ti <= t:
                w = (t - ti) / (float(self._t[j]) - ti)
                out: FloatArray = self._q[i] + w * (self._q[j] - self._q[i])
                return out
        oldest: FloatArray = self._q[i].copy()  # before the history: the robot held
        return oldest
