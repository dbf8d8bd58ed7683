"""The two interfaces at the I/O boundary: ``RobotDriver`` and ``Camera``.

The runtime sees only these. The simulated cell (``drivers.sim``) and the ABB driver
(``drivers.abb``) implement them; tests use those implementations rather than mocks.
Each driver object owns its device: nothing else writes to its socket or simulator.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, Protocol

from cell.core.types import FloatArray, Frame, JointState


@dataclass(frozen=True)
class DriverCapabilities:
    """What a robot driver can do.

    Attributes:
        streaming: accepts one joint set-point per control tick through ``stream``.
        max_rate_hz: the highest set-point rate it sustains.
        gripper: has a gripper that ``set_gripper`` drives.
        virtual_time: runs on the cell's virtual clock (simulation, replay).
        motion: the robot moves at all; False for a measurement-only cell (a replay),
            whose motion requests the runtime refuses.
    """

    streaming: bool
    max_rate_hz: float
    gripper: bool = True
    virtual_time: bool = False
    motion: bool = True


@dataclass(frozen=True)
class GripperResult:
    """Outcome of ``set_gripper``.

    Attributes:
        closed: the gripper's state after the command.
        holding: an object is now held (None when the gripper cannot tell).
        reason: why a grasp did not form, or "" when it did or nothing was asked.
    """

    closed: bool
    holding: bool | None
    reason: str = ""


class RobotDriver(abc.ABC):
    """A 6-axis robot: joint positions in rad, velocities in rad/s, times in s."""

    @property
    @abc.abstractmethod
    def capabilities(self) -> DriverCapabilities:
        """What this driver supports."""

    @property
    @abc.abstractmethod
    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        """(lower, upper) joint limits in rad, as the controller enforces them."""

    @property
    @abc.abstractmethod
    def max_joint_speed(self) -> FloatArray:
        """Per-joint speed limits in rad/s."""

    @property
    def link_up(self) -> bool:
        """Whether the link to the robot is up now (a driver over a network may lose it and
        reconnect by itself; the cell is ``link_lost`` meanwhile). In-process: always."""
        return True

    def link_report(self) -> dict[str, Any] | None:
        """The link's health for ``/status`` (up, the state stream's age, reconnections),
        or None for a driver without a network link."""
        return None

    @abc.abstractmethod
    async def connect(self) -> None:
        """Open the link; raises ``DriverUnavailable`` when the robot cannot be reached."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Close the link; the robot is left holding its position."""

    @abc.abstractmethod
    async def state(self) -> JointState:
        """The latest joint state."""

    @abc.abstractmethod
    async def move_joints(self, q: FloatArray, duration: float) -> None:
        """Point-to-point joint move to ``q`` (rad) taking at least ``duration`` s.

        Returns when the robot has arrived. Raises ``LimitViolation`` before any motion
        when ``q`` is outside the joint limits.
        """

    @abc.abstractmethod
    async def stream(self, q: FloatArray) -> None:
        """Send one joint set-point (rad) for the current control tick."""

    @abc.abstractmethod
    async def stop(self) -> None:
        """Stop now and hold the current position."""

    @abc.abstractmethod
    async def set_gripper(self, closed: bool) -> GripperResult:
        """Close or open the gripper and report the outcome."""


class ExposureSchedule(Protocol):
    """When a triggered camera is to expose next (s, cell clock): the runtime's plan."""

    def peek(self) -> float:
        """The next exposure planned; the same time until it is taken."""
        ...

    def take(self) -> float:
        """The next exposure, taken now: a later ``peek`` plans the one after it."""
        ...


class Camera(abc.ABC):
    """A camera that delivers BGR uint8 frames.

    ``capture`` blocks until the next frame is there; the runtime calls it from a capture
    thread of its own and hands frames on through a one-slot mailbox. A camera that takes
    a software trigger sets ``triggerable`` and implements ``capture_at``: the runtime
    then times each exposure to the control loop's ticks (``capture_triggered``).
    """

    name: str
    rate_hz: float
    resolution: tuple[int, int]  # (width, height) in pixels
    triggerable: bool = False

    @abc.abstractmethod
    def capture(self) -> Frame:
        """The next frame; raises ``DriverUnavailable`` when the camera is gone."""

    def capture_at(self, t: float) -> Frame:
        """Expose at ``t`` (s, cell clock; at once if past) and return that frame.

        Only for a ``triggerable`` camera; the others raise ``NotImplementedError``.
        """
        raise NotImplementedError(f"camera {self.name!r} cannot be triggered")

    def capture_triggered(self, schedule: ExposureSchedule) -> Frame:
        """The next frame to reach the host, exposing at the times ``schedule`` plans.

        Only for a ``triggerable`` camera. This default exposes one frame at a time
        (``capture_at(schedule.take())``); a camera whose frames arrive a delivery delay
        after their exposure overrides it to expose the next ones meanwhile, as a
        triggered USB or GigE camera does, so a delay beyond a frame period keeps its rate.
        """
        return self.capture_at(schedule.take())

    def prepare(self) -> None:  # noqa: B027 - optional hook, most cameras need nothing
        """Virtual time: a ``capture`` of this moment follows, after those of the other
        cameras due now; a camera that draws its frames elsewhere (a simulated one with
        render workers) may start now, so that they draw side by side. Most need nothing."""

    @property
    def dropped_frames(self) -> int:
        """Frames the camera itself lost before ``capture`` returned them (a real device's
        skipped or overwritten frames); 0 for a camera that loses none."""
        return 0

    def close(self) -> None:  # noqa: B027 - optional hook, most cameras need nothing
        """Release the device."""
