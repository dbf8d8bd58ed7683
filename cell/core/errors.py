"""The cell's typed errors, each with a stable code that the API reports as is.

::

    Exception
     └── CellError                      code: INTERNAL
          ├── ConfigError               VALIDATION_ERROR   bad config, scene or request
          ├── RequestInvalid            VALIDATION_ERROR   a request's values do not fit
          │                                           together (the message names the field)
          ├── LimitViolation            LIMIT_VIOLATION    a move beyond joint/speed limits
          │    └── KeepOut              KEEP_OUT           a target in, or a straight joint
          │                                                path through, a keep-out box
          ├── DriverUnavailable         DRIVER_UNAVAILABLE robot or camera link down
          │    └── LinkLost             DRIVER_UNAVAILABLE the robot's link dropped; the
          │                                                cell enters link_lost
          ├── MarkerNotVisible          MARKER_NOT_VISIBLE the tracker lost the marker
          ├── NotCalibrated             NOT_CALIBRATED     no Jacobian yet
          │    └── CameraMoved          CAMERA_MOVED       a camera moved since calibration:
          │                                                its calibration and targets are
          │                                                invalid until redone
          ├── JacobianIllConditioned    JACOBIAN_ILL_CONDITIONED
          ├── UnstableGain              UNSTABLE_GAIN      h·G·P outside (0, 2)
          ├── GraspFailed               GRASP_FAILED       the gripper closed on nothing
          ├── Halted                    HALTED             the halt latch is set
          ├── Busy                      BUSY               a motion job is running
          ├── RecoveryNeeded            RECOVERY_NEEDED    a part may be held after a halt or
          │                                           a restart: jog, then POST /recover
          ├── GripperHolding            GRIPPER_HOLDING    a job that grasps, with a part
          │                                           already in the gripper
          ├── TargetUnknown             TARGET_UNKNOWN     no taught target of that name
          ├── TargetUnreachable         TARGET_UNREACHABLE the goal is no motion the marker makes
          ├── TargetNeedsObject         TARGET_NEEDS_OBJECT a target taught at a die, moved to
          │                                           without one
          ├── ObjectNotFound            OBJECT_NOT_FOUND   vision found no (or too few) dice
          ├── TaskUnknown               TASK_UNKNOWN       no task of that name in the library
          ├── StoreUnavailable          STORE_UNAVAILABLE  the database cannot be written
          │                                           (locked, disk full, read-only)
          ├── InvalidState              INVALID_STATE      the state machine refused the event
          │    └── MeasurementOnly      INVALID_STATE      a replayed cell never moves
          │                                                (details: reason MEASUREMENT_ONLY)
          ├── ManualMode                MANUAL_MODE        a task job refused in manual mode
          └── MoveFault                 FAULT              the servo loop stopped; robot holding
               ├── StaleMeasurement     MARKER_NOT_VISIBLE a camera lost the marker or went
               │                                           quiet mid-move (also a MarkerNotVisible)
               ├── Diverged             DIVERGED           the tracking error kept growing
               ├── Overrun              OVERRUN            the loop missed its period too often
               ├── FollowingError       FOLLOWING_ERROR    a joint strayed from its set-point
               │                                           or did not move when commanded
               ├── EmergencyStop        ESTOP              the robot controller reports an
               │                                           emergency stop (cell state estop)
               ├── MotorsOff            MOTORS_OFF         its drives are off (motors_off)
               ├── KeepOutEntered       KEEP_OUT           a servo tick would enter a
               │                                           keep-out box
               └── MoveTimeout          MOVE_TIMEOUT       not settled within control.timeout_s

A ``MoveFault`` is a fault of the cell (it enters the FAULT state and needs a reset), not of
the request: it only ever ends a job.

Drivers own their exceptions and translate them into these at their boundary.
"""

from __future__ import annotations

from typing import Any, ClassVar


class CellError(Exception):
    """Base of every error the cell reports to an operator.

    Attributes:
        code: stable machine-readable code.
        message: one sentence an operator understands.
        details: extra facts (names, values, limits), JSON-serialisable.
    """

    code: ClassVar[str] = "INTERNAL"

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        self.message = message
        self.details = details


class ConfigError(CellError):
    code = "VALIDATION_ERROR"


class RequestInvalid(CellError):
    """A request (a job's steps, a task's parameters) the runtime refuses before any
    motion; unlike a ``ConfigError``, never the server's configuration."""

    code = "VALIDATION_ERROR"


class LimitViolation(CellError):
    code = "LIMIT_VIOLATION"


class KeepOut(LimitViolation):
    """A joint target inside a configured keep-out box (``safety.keep_out``), or a
    straight joint-space path from the current joints to it that crosses one; refused
    before any motion."""

    code = "KEEP_OUT"


class DriverUnavailable(CellError):
    code = "DRIVER_UNAVAILABLE"


class LinkLost(DriverUnavailable):
    """The link to the robot controller dropped; the driver reconnects by itself, and the
    cell stays in ``link_lost`` until a reset after the link is back."""

    code = "DRIVER_UNAVAILABLE"


class MarkerNotVisible(CellError):
    code = "MARKER_NOT_VISIBLE"


class NotCalibrated(CellError):
    code = "NOT_CALIBRATED"


class CameraMoved(NotCalibrated):
    """A camera's background no longer matches the reference stored at calibration: the
    camera moved (was bumped), so its calibration and the targets taught with it are
    invalid until the cell is re-calibrated and they are taught again."""

    code = "CAMERA_MOVED"


class JacobianIllConditioned(CellError):
    code = "JACOBIAN_ILL_CONDITIONED"


class UnstableGain(CellError):
    code = "UNSTABLE_GAIN"


class GraspFailed(CellError):
    code = "GRASP_FAILED"


class Halted(CellError):
    code = "HALTED"


class Busy(CellError):
    code = "BUSY"


class RecoveryNeeded(CellError):
    """The cell is in ``recovery_needed``: a job was interrupted by a restart, or the cell
    halted while the gripper held a part. Only a jog (at reduced speed) and
    ``POST /recover`` are allowed."""

    code = "RECOVERY_NEEDED"


class GripperHolding(CellError):
    """A job that grasps parts was asked for while the gripper holds one (the operator
    kept it at ``POST /recover {"release": false}``)."""

    code = "GRIPPER_HOLDING"


class TargetUnknown(CellError):
    code = "TARGET_UNKNOWN"


class TargetUnreachable(CellError):
    code = "TARGET_UNREACHABLE"


class TargetNeedsObject(CellError):
    """A move to a target taught at an object (a die): it needs that object found."""

    code = "TARGET_NEEDS_OBJECT"


class ObjectNotFound(CellError):
    """Vision did not find the object (a die) a step needs, in the cameras it needs."""

    code = "OBJECT_NOT_FOUND"


class TaskUnknown(CellError):
    code = "TASK_UNKNOWN"


class StoreUnavailable(CellError):
    """The cell's database cannot be written (or read) now: locked by another program, the
    disk full, read-only. Nothing was written; the message says what to do."""

    code = "STORE_UNAVAILABLE"


class InvalidState(CellError):
    """The cell's state machine does not allow what was asked, in its present state."""

    code = "INVALID_STATE"


class MeasurementOnly(InvalidState):
    """A motion asked of a measurement-only cell (a replay): tracking runs, nothing moves."""


class MoveFault(CellError):
    """A fault raised inside the servo loop; the robot has been told to hold."""

    code = "FAULT"


class StaleMeasurement(MoveFault, MarkerNotVisible):
    """A camera in use had no fresh marker measurement within ``control.stale_ms``."""

    code = "MARKER_NOT_VISIBLE"


class Diverged(MoveFault):
    """The tracking error grew for too many ticks, or past a factor of its start."""

    code = "DIVERGED"


class Overrun(MoveFault):
    """The loop overran its period h on too many consecutive ticks (wall time)."""

    code = "OVERRUN"


class FollowingError(MoveFault):
    """A joint's reading strayed beyond its bound from the set-point the loop commanded,
    or did not move while commanded to: the arm does not follow the loop."""

    code = "FOLLOWING_ERROR"


class EmergencyStop(MoveFault):
    """The robot controller reports an emergency stop: the cell enters ``estop``."""

    code = "ESTOP"


class MotorsOff(MoveFault):
    """The robot controller's drives are off: the cell enters ``motors_off``."""

    code = "MOTORS_OFF"


class ManualMode(CellError):
    """The controller is in manual mode, where task jobs are refused unless
    ``safety.manual_jobs`` allows them."""

    code = "MANUAL_MODE"


class KeepOutEntered(MoveFault):
    """A servo tick's set-point would enter a keep-out box; the robot holds short of it."""

    code = "KEEP_OUT"


class MoveTimeout(MoveFault):
    """The move did not settle within ``control.timeout_s`` after its trajectory."""

    code = "MOVE_TIMEOUT"
