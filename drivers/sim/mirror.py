"""Simulated cameras watching a real robot: the simulated arm mirrors its joints.

A cell whose robot is real (``driver: abb``) and whose cameras are simulated
(``source: sim``) is how the cell is tried on a robot before the cameras are mounted: each
frame, the simulated arm is put where the robot's driver last read its joints, and the
camera renders that world. The world runs on no clock of its own (virtual pacing, never
advanced): the cameras pace themselves on the wall clock.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from cell.core.errors import DriverUnavailable
from cell.core.types import FloatArray, Frame
from drivers.base import Camera
from drivers.sim.delivery import BlockingSensor, DeliveryLine
from drivers.sim.world import SimCell


class MirrorCamera(Camera):
    """One simulated camera of ``cell``, its arm set to ``joints()`` before each frame.

    Args:
        cell: the simulated world (virtual pacing; only its arm's pose changes).
        name: the camera's name in the scene.
        joints: the real robot's latest joints (rad), or None before the first reading.
        origin: ``time.monotonic()`` at the cell clock's 0 (the frames' ``t_capture``).
    """

    def __init__(
        self,
        cell: SimCell,
        name: str,
        joints: Callable[[], FloatArray | None],
        origin: float,
    ) -> None:
        cfg = cell.camera_config(name)
        self.name = name
        self.rate_hz = float(cfg.rate_hz)
        self.resolution = (int(cfg.resolution[0]), int(cfg.resolution[1]))
        self._cell = cell
        self._joints = joints
        self._origin = origin
        self._lo, self._hi = cell.joint_limits
        self._next_due: float | None = None
        self._seq = 0
        self._closed = False
        self._line = DeliveryLine(
            float(cfg.delay_ms) / 1e3,
            lambda: time.monotonic() - origin,
            steady=cfg.delivery == "steady",
        )
        self._sensor = BlockingSensor(self._expose_next)  # the world renders in this thread

    def capture(self) -> Frame:
        """The next frame at ``rate_hz``: the world with the arm where the robot is now,
        handed over ``delay_ms`` after its exposure (or after its render, if later)."""
        if self._closed:
            raise DriverUnavailable(f"camera {self.name!r} has been closed")
        return self._line.pull(self._sensor, self._next_exposure)

    def _next_exposure(self) -> float:
        due = time.monotonic() if self._next_due is None else self._next_due
        return due - self._origin

    def _expose_next(self) -> Frame:
        now = time.monotonic()
        if self._next_due is None:
            self._next_due = now
        if self._next_due > now:
            time.sleep(self._next_due - now)
        self._next_due = max(self._next_due + 1.0 / self.rate_hz, time.monotonic())
        q = self._joints()
        if q is not None:
            # the real controller's limits may be wider than the model's: draw it at its edge
            self._cell.set_joints(np.clip(q, self._lo, self._hi))
        t = time.monotonic() - self._origin
        image, _ = self._cell.capture(self.name)
        frame = Frame(camera=self.name, seq=self._seq, t_capture=t, image=image)
        self._seq += 1
        return frame

    def close(self) -> None:
        """Stop capturing."""
        self._closed = True
