"""The ROS-Industrial simple_message protocol, as the open RAPID server (abb_driver) packs it.

Pure: bytes in, messages out, and back; no sockets. Both the driver
(:mod:`drivers.abb.client`) and the controller emulator (:mod:`drivers.abb.emulator`) use it.

Framing (little-endian, as the RAPID server's ``PackRawBytes`` writes it)::

    int32 length          bytes that follow, not counting this field
    int32 msg_type        PING 1, JOINT_POSITION 10, JOINT_TRAJ_PT 11, STATUS 13
    int32 comm_type       TOPIC 1, REQUEST 2, REPLY 3
    int32 reply_code      INVALID 0, SUCCESS 1, FAILURE 2
    ...   body

Bodies:

- PING: empty.
- JOINT_POSITION: int32 seq, 10 float32 joints (rad): 44 bytes.
- JOINT_TRAJ_PT: int32 seq, 10 float32 joints (rad), float32 velocity, float32 duration
  (s): 52 bytes. seq −1 starts a download, −2 streaming, −3 ends it, −4 stops.
- A REPLY may carry its header only (the RAPID server's replies to JOINT_TRAJ_PT do).
- STATUS: seven int32: drives_powered, e_stopped, error_code, in_error, in_motion, mode,
  motion_possible. All but error_code and mode are tri-states (−1 unknown, 0, 1); mode
  is −1 unknown, 1 manual, 2 auto.

:class:`FrameParser` cuts a byte stream into messages. It never raises: a frame it cannot
read is logged, counted in :class:`ParserStats` and skipped, and a length that cannot be
a frame marks the stream as lost (``desynced``) so that its owner drops the connection.
"""

from __future__ import annotations

import enum
import logging
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Final

log = logging.getLogger(__name__)

N_JOINTS: Final = 10  # joint slots in a message; a 6-axis arm fills the first six
HEADER: Final = struct.Struct("<iii")  # msg_type, comm_type, reply_code
LENGTH: Final = struct.Struct("<i")
JOINT_POSITION_BODY: Final = struct.Struct("<i10f")
JOINT_TRAJ_PT_BODY: Final = struct.Struct("<i10fff")
STATUS_BODY: Final = struct.Struct("<7i")
#: The longest frame the parser accepts (bytes after the length); anything longer is noise.
MAX_FRAME: Final = 1024


class MsgType(enum.IntEnum):
    """``msg_type``: what the body holds."""

    PING = 1
    JOINT_POSITION = 10
    JOINT_TRAJ_PT = 11
    STATUS = 13


class CommType(enum.IntEnum):
    """``comm_type``: a broadcast, a request that wants a reply, or that reply."""

    TOPIC = 1
    REQUEST = 2
    REPLY = 3


class ReplyCode(enum.IntEnum):
    """``reply_code``: INVALID in topics and requests; SUCCESS or FAILURE in replies."""

    INVALID = 0
    SUCCESS = 1
    FAILURE = 2


class SpecialSeq(enum.IntEnum):
    """The special ``seq`` values of a JOINT_TRAJ_PT."""

    START_DOWNLOAD = -1
    START_STREAMING = -2
    END = -3
    STOP = -4


class TriState(enum.IntEnum):
    """A STATUS flag: unknown, off or on."""

    UNKNOWN = -1
    FALSE = 0
    TRUE = 1


class Mode(enum.IntEnum):
    """STATUS ``mode``: the controller's operating mode."""

    UNKNOWN = -1
    MANUAL = 1
    AUTO = 2


def _joints(values: Sequence[float]) -> tuple[float, ...]:
    """The 10 joint slots: ``values`` (rad) padded with zeros."""
    if len(values) > N_JOINTS:
        raise ValueError(f"at most {N_JOINTS} joints fit a message, got {len(values)}")
    return tuple(float(v) for v in values) + (0.0,) * (N_JOINTS - len(values))


@dataclass(frozen=True)
class Ping:
    """PING: an empty body."""


@dataclass(frozen=True)
class JointPosition:
    """JOINT_POSITION: the controller's joints (rad), 10 slots."""

    seq: int
    joints: tuple[float, ...]


@dataclass(frozen=True)
class JointTrajPt:
    """JOINT_TRAJ_PT: one trajectory point (joints in rad, duration in s from the previous
    point; velocity is a fraction of the maximum, which the RAPID server does not use)."""

    seq: int
    joints: tuple[float, ...]
    velocity: float = 0.0
    duration: float = 0.0


@dataclass(frozen=True)
class Status:
    """STATUS: the controller's state; tri-states are −1 unknown, 0 or 1."""

    drives_powered: int = TriState.UNKNOWN
    e_stopped: int = TriState.UNKNOWN
    error_code: int = 0
    in_error: int = TriState.UNKNOWN
    in_motion: int = TriState.UNKNOWN
    mode: int = Mode.UNKNOWN
    motion_possible: int = TriState.UNKNOWN


Body = Ping | JointPosition | JointTrajPt | Status


@dataclass(frozen=True)
class Message:
    """One simple_message: header and decoded body.

    ``body`` is None for a REPLY that carries its header only, as the RAPID motion server
    answers every JOINT_TRAJ_PT request.
    """

    msg_type: MsgType
    comm_type: CommType
    reply_code: ReplyCode
    body: Body | None


_TYPE_OF: Final[dict[type, MsgType]] = {
    Ping: MsgType.PING,
    JointPosition: MsgType.JOINT_POSITION,
    JointTrajPt: MsgType.JOINT_TRAJ_PT,
    Status: MsgType.STATUS,
}
#: The body length each message type must have, bytes.
BODY_SIZE: Final[dict[MsgType, int]] = {
    MsgType.PING: 0,
    MsgType.JOINT_POSITION: JOINT_POSITION_BODY.size,
    MsgType.JOINT_TRAJ_PT: JOINT_TRAJ_PT_BODY.size,
    MsgType.STATUS: STATUS_BODY.size,
}


def encode_body(body: Body) -> bytes:
    """The body's bytes (little-endian)."""
    if isinstance(body, Ping):
        return b""
    if isinstance(body, JointPosition):
        return JOINT_POSITION_BODY.pack(body.seq, *_joints(body.joints))
    if isinstance(body, JointTrajPt):
        return JOINT_TRAJ_PT_BODY.pack(
            body.seq, *_joints(body.joints), float(body.velocity), float(body.duration)
        )
    return STATUS_BODY.pack(
        body.drives_powered,
        body.e_stopped,
        body.error_code,
        body.in_error,
        body.in_motion,
        body.mode,
        body.motion_possible,
    )


def encode(
    body: Body,
    comm_type: CommType = CommType.TOPIC,
    reply_code: ReplyCode = ReplyCode.INVALID,
) -> bytes:
    """One whole frame: length prefix, header, body."""
    payload = encode_body(body)
    head = HEADER.pack(_TYPE_OF[type(body)], comm_type, reply_code)
    return LENGTH.pack(len(head) + len(payload)) + head + payload


def encode_reply(msg_type: MsgType, reply_code: ReplyCode) -> bytes:
    """A header-only REPLY (no body), as the RAPID server sends."""
    return LENGTH.pack(HEADER.size) + HEADER.pack(msg_type, CommType.REPLY, reply_code)


def encode_message(msg: Message) -> bytes:
    """The frame of ``msg``."""
    if msg.body is None:
        return encode_reply(msg.msg_type, msg.reply_code)
    return encode(msg.body, msg.comm_type, msg.reply_code)


class DecodeError(ValueError):
    """A frame that is not a valid simple_message (its ``reason`` is a counter's name)."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason


def decode_body(msg_type: MsgType, data: bytes) -> Body:
    """The body of a ``msg_type`` message from its bytes; raises ``DecodeError``."""
    want = BODY_SIZE[msg_type]
    if len(data) != want:
        raise DecodeError("bad_body", f"{msg_type.name} body is {len(data)} bytes, expected {want}")
    if msg_type is MsgType.PING:
        return Ping()
    if msg_type is MsgType.JOINT_POSITION:
        seq, *q = JOINT_POSITION_BODY.unpack(data)
        return JointPosition(seq, tuple(q))
    if msg_type is MsgType.JOINT_TRAJ_PT:
        seq, *rest = JOINT_TRAJ_PT_BODY.unpack(data)
        return JointTrajPt(seq, tuple(rest[:N_JOINTS]), rest[N_JOINTS], rest[N_JOINTS + 1])
    return Status(*STATUS_BODY.unpack(data))


def decode_frame(frame: bytes) -> Message:
    """A message from one frame's bytes after the length prefix; raises ``DecodeError``."""
    if len(frame) < HEADER.size:
        raise DecodeError("bad_length", f"a {len(frame)}-byte frame has no room for a header")
    raw_type, raw_comm, raw_reply = HEADER.unpack_from(frame)
    try:
        msg_type = MsgType(raw_type)
    except ValueError:
        raise DecodeError("unknown_type", f"unknown msg_type {raw_type}") from None
    try:
        comm = CommType(raw_comm)
        reply = ReplyCode(raw_reply)
    except ValueError:
        raise DecodeError(
            "bad_header", f"comm_type {raw_comm} / reply_code {raw_reply} is not valid"
        ) from None
    data = frame[HEADER.size :]
    if comm is CommType.REPLY and not data and msg_type is not MsgType.PING:
        return Message(msg_type, comm, reply, None)
    body = decode_body(msg_type, data)
    if isinstance(body, JointPosition | JointTrajPt):
        nums = body.joints if isinstance(body, JointPosition) else (*body.joints, body.duration)
        if not all(math.isfinite(v) for v in nums):
            raise DecodeError("bad_body", f"{msg_type.name} holds a NaN or infinite number")
    return Message(msg_type, comm, reply, body)


def decode(data: bytes) -> Message:
    """A message from one whole frame (length prefix included); raises ``DecodeError``."""
    if len(data) < LENGTH.size:
        raise DecodeError("bad_length", "fewer than 4 bytes: no length prefix")
    (n,) = LENGTH.unpack_from(data)
    if n != len(data) - LENGTH.size:
        raise DecodeError("bad_length", f"length says {n} bytes, {len(data) - 4} follow")
    return decode_frame(data[LENGTH.size :])


@dataclass
class ParserStats:
    """What a :class:`FrameParser` has seen, by kind; each problem is also logged."""

    messages: int = 0
    bytes: int = 0
    split: int = 0  # feeds that ended inside a frame (the rest came later)
    merged: int = 0  # feeds that held more than one frame
    bad_length: int = 0
    unknown_type: int = 0
    bad_header: int = 0
    bad_body: int = 0

    @property
    def errors(self) -> int:
        """Frames skipped or streams lost."""
        return self.bad_length + self.unknown_type + self.bad_header + self.bad_body

    def as_dict(self) -> dict[str, int]:
        """The counters, for status reports."""
        return {
            "messages": self.messages,
            "bytes": self.bytes,
            "split": self.split,
            "merged": self.merged,
            "bad_length": self.bad_length,
            "unknown_type": self.unknown_type,
            "bad_header": self.bad_header,
            "bad_body": self.bad_body,
        }


@dataclass
class FrameParser:
    """Cuts a TCP byte stream into messages; never raises.

    ``feed(data)`` returns the messages completed by ``data``. A frame with an unknown type,
    a bad header or a body of the wrong size is skipped (its length told where it ends): the
    stream is still in step. A length below the header's size or above :data:`MAX_FRAME`
    cannot be trusted to find the next frame: ``desynced`` turns true, the buffer is
    dropped and later bytes are ignored, and the connection's owner closes it.
    """

    name: str = "simple_message"
    stats: ParserStats = field(default_factory=ParserStats)
    desynced: bool = False
    #: (msg_type, comm_type) of each frame the last ``feed`` skipped, as the header read
    #: them (a server replies FAILURE to a skipped REQUEST).
    rejected: list[tuple[int, int]] = field(default_factory=list)
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[Message]:
        """Take ``data``; the messages it completes, in order."""
        self.rejected = []
        if self.desynced or not data:
            return []
        self.stats.bytes += len(data)
        self._buf += data
        out: list[Message] = []
        frames = 0
        while len(self._buf) >= LENGTH.size:
            (n,) = LENGTH.unpack_from(self._buf)
            if n < HEADER.size or n > MAX_FRAME:
                self.stats.bad_length += 1
                log.warning("%s: frame length %d is impossible; stream lost", self.name, n)
                self.desynced = True
                self._buf.clear()
                return out
            if len(self._buf) < LENGTH.size + n:
                break
            frame = bytes(self._buf[LENGTH.size : LENGTH.size + n])
            del self._buf[: LENGTH.size + n]
            frames += 1
            try:
                out.append(decode_frame(frame))
                self.stats.messages += 1
            except DecodeError as err:
                setattr(self.stats, err.reason, getattr(self.stats, err.reason) + 1)
                if len(frame) >= HEADER.size:
                    kind, comm, _ = HEADER.unpack_from(frame)
                    self.rejected.append((kind, comm))
                log.warning("%s: skipped a frame: %s", self.name, err)
        if frames > 1:
            self.stats.merged += 1
        if self._buf:
            self.stats.split += 1
        return out

    @property
    def pending(self) -> int:
        """Bytes held for a frame not yet complete."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget everything buffered (a new connection)."""
        self._buf.clear()
        self.desynced = False
