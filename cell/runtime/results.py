"""The typed values the runtime reports: its status, and what its commands and jobs return.

Plain frozen dataclasses. The API builds its response models from them by attribute
(``model_validate(value, from_attributes=True)``); a job's result is stored as
:func:`cell.core.types.jsonable` of the value. Units: joints in degrees, times in seconds
(``age_ms`` in ms), pixels in px.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class JointsResult:
    """Where the robot stands after a jog (deg, J1..J6)."""

    joints_deg: list[float]


@dataclass(frozen=True)
class RecoverResult:
    """The cell after a part recovery.

    Attributes:
        state: the cell's state (``idle``).
        holding: the gripper holds a part, as the store records it.
        gripper_closed: the gripper as the driver reports it.
    """

    state: str
    holding: bool
    gripper_closed: bool | None


@dataclass(frozen=True)
class GripResult:
    """The gripper after a command.

    Attributes:
        closed: the gripper's state.
        holding: an object is held (None when the gripper cannot tell).
        reason: why a grasp did not form, or "".
    """

    closed: bool
    holding: bool | None
    reason: str = ""


@dataclass(frozen=True)
class FaultEntry:
    """One fault the cell raised: its stable code, the operator's sentence, Unix time (s)."""

    code: str
    message: str
    t: float


@dataclass(frozen=True)
class CameraStatus:
    """One camera's pipeline.

    Attributes:
        marker_visible: the latest filtered measurement has the marker.
        age_ms: age of the last accepted detection (ms), None if none yet.
        frames: frames processed.
        tracker_errors: frames the tracker failed on.
        dropped_frames: frames dropped by the one-slot mailbox (wall time only), plus
            those the camera itself lost (``Camera.dropped_frames``).
        fault: why the camera delivers no frames now (wall time), or None.
        bad_frames: frames refused before tracking: not an H×W×3 BGR uint8 image of the
            camera's resolution.
        bad_frame: why the last of them was refused, or None.
        tracker_error: the tracker's last exception on this camera, until it tracks a
            frame again; None when it works.
    """

    marker_visible: bool
    age_ms: float | None
    frames: int
    tracker_errors: int
    dropped_frames: int = 0
    fault: str | None = None
    bad_frames: int = 0
    bad_frame: str | None = None
    tracker_error: str | None = None


@dataclass(frozen=True)
class CurrentJob:
    """The motion job running now and its progress (keys depend on the job's kind)."""

    id: str
    kind: str
    progress: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CellStatus:
    """A snapshot of the cell for ``/status``.

    Attributes:
        state: the state machine's state (idle, calibrating, moving, ...).
        halted, halt_reason: the halt latch.
        time_s: the cell clock (s), wall or virtual.
        virtual_time: the clock is the simulation's.
        joints_deg: the robot's joints (deg).
        gripper_closed, holding: the gripper.
        cameras: camera name -> its pipeline.
        loop: the control loop's timing report (:meth:`LoopStats.report`) and its thread.
        job: the running motion job, if any.
        calibration_id: the active calibration, if any.
        faults: the last ten faults, oldest first.
        robot_link: the robot link's health (a network driver's ``link_report``), or None.
        manual: the robot controller is in manual mode (reduced speed).
        controller_faults: the controller's own fault codes now (``ControllerStatus.faults``).
        override_percent: the speed override (%, 1..100) every motion runs at.
    """

    state: str
    halted: bool
    halt_reason: str | None
    time_s: float
    virtual_time: bool
    joints_deg: list[float]
    gripper_closed: bool
    holding: bool
    cameras: dict[str, CameraStatus]
    loop: dict[str, Any]
    job: CurrentJob | None
    calibration_id: str | None
    faults: list[FaultEntry]
    robot_link: dict[str, Any] | None = None
    manual: bool = False
    controller_faults: list[str] = field(default_factory=list)
    override_percent: int = 100
