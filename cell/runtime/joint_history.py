"""The robot's recent joint readings, for delay compensation (:mod:`cell.core.delay`).

The servo loop appends the driver's joint state at every tick it reads it, and asks where
the joints were when a camera frame was exposed. A ring of preallocated arrays: no
allocation per tick, and the oldest readings fall off once ``size`` are held.
"""

from __future__ import annotations

import numpy as np

from cell.core.delay import joints_at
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
        """The joints (6,) rad at ``t``: interpolated between readings, held outside them.

        Raises:
            ValueError: before the first reading.
        """
        if not self._n:
            raise ValueError("the joint history is empty")
        size = self._t.size
        if self._n <= size:
            return joints_at(self._t[: self._n], self._q[: self._n], t)
        i = self._n % size
        # Oldest first without copying the whole ring: the wrap point splits it in two.
        if t >= self._t[0] and i > 0 and t <= self._t[i - 1]:
            return joints_at(self._t[:i], self._q[:i], t)
        return joints_at(np.roll(self._t, -i), np.roll(self._q, -i, axis=0), t)
