"""The EGM codec: ABB's EgmRobot and EgmSensor protobuf messages in joint mode, as plain data.

EGM (Externally Guided Motion, controller option 689-1) streams over UDP. The controller
sends an ``EgmRobot`` every cycle (4 ms at 250 Hz) to the sensor's address; the sensor
answers each with an ``EgmSensor`` that carries the next joint reference. The message
definitions are ABB's ``egm.proto`` (package ``abb.egm``, proto2) as compiled in the
``abb-robot-client`` package; this module is the one place that touches them.

Units. The wire carries joints in degrees (rotational axes) and time in ms; every value
this module hands out or takes is in rad, rad/s and s, the cell's units. Pure: no socket.
"""

from __future__ import annotations

import math
from typing import Any, Final, NamedTuple

import numpy as np
from abb_robot_client._egm_protobuf import egm_pb2
from google.protobuf.message import DecodeError

from cell.core.types import FloatArray

__all__ = [
    "EgmCodecError",
    "RobotMessage",
    "SensorMessage",
    "decode_robot",
    "decode_sensor",
    "encode_robot",
    "encode_sensor",
]

# EgmHeader.MessageType: the robot sends DATA, the sensor answers with CORRECTION.
MSGTYPE_DATA: Final = 2
MSGTYPE_CORRECTION: Final = 3
# EgmMCIState.MCIStateType: the motion-control interface as the controller sees it.
MCI_STATES: Final = {0: "undefined", 1: "error", 2: "stopped", 3: "running"}
_MCI_CODES: Final = {v: k for k, v in MCI_STATES.items()}
_MOTORS_ON: Final = 1
_MOTORS_OFF: Final = 2
_RAPID_STOPPED: Final = 1
_RAPID_RUNNING: Final = 2
_EMPTY: Final[FloatArray] = np.zeros(0)
_EMPTY.flags.writeable = False
#: Largest datagram either side sends; an EgmRobot in joint mode is about 150 bytes.
MAX_DATAGRAM: Final = 1400


# Messages are NamedTuples: one is built every 4 ms, and a tuple is built fastest.


class EgmCodecError(ValueError):
    """A datagram that is no valid EGM message of the expected kind."""


class RobotMessage(NamedTuple):
    """One ``EgmRobot``: what the controller reports each cycle.

    Attributes:
        seqno: the robot's sequence number (uint32, counting cycles).
        tm_ms: the robot's time stamp, ms (uint32, wraps).
        q: measured joint positions (``feedBack.joints``), rad.
        q_planned: the controller's planned joint positions (``planned.joints``), rad;
            empty when absent.
        motors_on: the motors are on (None when the message does not say).
        rapid_running: the RAPID program runs (None when the message does not say).
        mci_state: the motion-control interface: ``undefined``, ``error``, ``stopped`` or
            ``running`` (``undefined`` when absent).
        convergence_met: the robot reached the reference within the configured tolerance
            (``mciConvergenceMet``; None when absent).
        feedback_time_s: the controller's clock at the feedback (``feedBack.time``), s, or
            None when absent.
    """

    seqno: int
    tm_ms: int
    q: FloatArray
    q_planned: FloatArray = _EMPTY
    motors_on: bool | None = None
    rapid_running: bool | None = None
    mci_state: str = "undefined"
    convergence_met: bool | None = None
    feedback_time_s: float | None = None


class SensorMessage(NamedTuple):
    """One ``EgmSensor`` in joint mode: the sensor's reply.

    Attributes:
        seqno: the sensor's own sequence number (uint32); a fresh one on every reply.
        tm_ms: the sensor's time stamp, ms (uint32).
        q: the joint reference (``planned.joints``), rad.
        dq: the joint speed reference (``speedRef.joints``), rad/s; empty when absent.
    """

    seqno: int
    tm_ms: int
    q: FloatArray
    dq: FloatArray = _EMPTY


# The conversions below run on every 4 ms cycle: plain lists, as few numpy calls as can be.


def _rad(values: Any) -> FloatArray:
    out: FloatArray = np.radians(np.array(values[:], dtype=float))
    return out


def _u32(name: str, v: int) -> int:
    if not 0 <= v < 2**32:
        raise EgmCodecError(f"{name} {v} is outside uint32")
    return v


def _deg(name: str, q: FloatArray) -> list[float]:
    """``q`` (rad) as a list of degrees; raises on a value that is not finite."""
    out: list[float] = np.degrees(np.asarray(q, dtype=float).ravel()).tolist()
    if not all(map(math.isfinite, out)):
        raise EgmCodecError(f"{name} holds a value that is not finite: {out}")
    return out


def encode_robot(msg: RobotMessage) -> bytes:
    """Serialise ``msg`` as an ``EgmRobot`` datagram (joints in degrees on the wire)."""
    pb = egm_pb2.EgmRobot()
    pb.header.seqno = _u32("seqno", msg.seqno)
    pb.header.tm = _u32("tm", msg.tm_ms % 2**32)
    pb.header.mtype = MSGTYPE_DATA
    pb.feedBack.joints.joints.extend(_deg("q", msg.q))
    if msg.feedback_time_s is not None:
        usec = round(msg.feedback_time_s * 1e6)
        pb.feedBack.time.sec = usec // 1_000_000
        pb.feedBack.time.usec = usec % 1_000_000
    if len(msg.q_planned):
        pb.planned.joints.joints.extend(_deg("q_planned", msg.q_planned))
    if msg.motors_on is not None:
        pb.motorState.state = _MOTORS_ON if msg.motors_on else _MOTORS_OFF
    if msg.mci_state != "undefined":
        pb.mciState.state = _MCI_CODES[msg.mci_state]
    if msg.convergence_met is not None:
        pb.mciConvergenceMet = msg.convergence_met
    if msg.rapid_running is not None:
        pb.rapidExecState.state = _RAPID_RUNNING if msg.rapid_running else _RAPID_STOPPED
    data: bytes = pb.SerializeToString()
    return data


def decode_robot(data: bytes) -> RobotMessage:
    """Parse an ``EgmRobot`` datagram.

    Raises:
        EgmCodecError: not a protobuf ``EgmRobot``, a required field is missing, it is
            not a DATA message, or it carries no joint feedback.
    """
    pb = egm_pb2.EgmRobot()
    try:
        pb.ParseFromString(data)
    except (DecodeError, RuntimeWarning, ValueError) as exc:
        raise EgmCodecError(f"not an EgmRobot message ({len(data)} bytes): {exc}") from exc
    if not pb.HasField("header") or pb.header.mtype != MSGTYPE_DATA:
        raise EgmCodecError(f"an EgmRobot must be a DATA message, got mtype {pb.header.mtype}")
    if not pb.feedBack.HasField("joints") or not pb.feedBack.joints.joints:
        raise EgmCodecError("the EgmRobot message carries no joint feedback")
    fb_time = None
    if pb.feedBack.HasField("time"):
        fb_time = pb.feedBack.time.sec + pb.feedBack.time.usec * 1e-6
    return RobotMessage(
        seqno=pb.header.seqno,
        tm_ms=pb.header.tm,
        q=_rad(pb.feedBack.joints.joints),
        q_planned=_rad(pb.planned.joints.joints),
        motors_on=pb.motorState.state == _MOTORS_ON if pb.HasField("motorState") else None,
        rapid_running=(
            pb.rapidExecState.state == _RAPID_RUNNING if pb.HasField("rapidExecState") else None
        ),
        mci_state=MCI_STATES.get(pb.mciState.state, "undefined"),
        convergence_met=pb.mciConvergenceMet if pb.HasField("mciConvergenceMet") else None,
        feedback_time_s=fb_time,
    )


def encode_sensor(msg: SensorMessage) -> bytes:
    """Serialise ``msg`` as an ``EgmSensor`` CORRECTION datagram (degrees on the wire)."""
    pb = egm_pb2.EgmSensor()
    pb.header.seqno = _u32("seqno", msg.seqno)
    pb.header.tm = _u32("tm", msg.tm_ms % 2**32)
    pb.header.mtype = MSGTYPE_CORRECTION
    pb.planned.joints.joints.extend(_deg("q", msg.q))
    if len(msg.dq):
        pb.speedRef.joints.joints.extend(_deg("dq", msg.dq))
    data: bytes = pb.SerializeToString()
    return data


def decode_sensor(data: bytes) -> SensorMessage:
    """Parse an ``EgmSensor`` datagram in joint mode.

    Raises:
        EgmCodecError: not a protobuf ``EgmSensor``, not a CORRECTION, or no joint
            reference in it (a Cartesian or path-correction reply in a joint session).
    """
    pb = egm_pb2.EgmSensor()
    try:
        pb.ParseFromString(data)
    except (DecodeError, RuntimeWarning, ValueError) as exc:
        raise EgmCodecError(f"not an EgmSensor message ({len(data)} bytes): {exc}") from exc
    if pb.header.mtype != MSGTYPE_CORRECTION:
        raise EgmCodecError(
            f"an EgmSensor must be a CORRECTION message, got mtype {pb.header.mtype}"
        )
    if not pb.planned.joints.joints:
        raise EgmCodecError("the EgmSensor message carries no joint reference (joint mode)")
    return SensorMessage(
        seqno=pb.header.seqno,
        tm_ms=pb.header.tm,
        q=_rad(pb.planned.joints.joints),
        dq=_rad(pb.speedRef.joints.joints),
    )
