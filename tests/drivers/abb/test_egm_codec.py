"""The EGM codec: round trips (in memory and over loopback UDP), units on the wire, refusals."""

from __future__ import annotations

import contextlib
import math
import socket
import struct

import numpy as np
import pytest
from abb_robot_client._egm_protobuf import egm_pb2
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.abb.egm import (
    EgmCodecError,
    RobotMessage,
    SensorMessage,
    decode_robot,
    decode_sensor,
    encode_robot,
    encode_sensor,
)

angle = st.floats(min_value=-2 * math.pi, max_value=2 * math.pi, allow_nan=False)
joints = st.lists(angle, min_size=6, max_size=6).map(np.array)
u32 = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=200, deadline=None)
@given(
    seqno=u32,
    tm=u32,
    q=joints,
    planned=joints,
    motors=st.none() | st.booleans(),
    rapid=st.none() | st.booleans(),
    mci=st.sampled_from(["undefined", "error", "stopped", "running"]),
    conv=st.none() | st.booleans(),
)
def test_robot_message_round_trips(
    seqno: int,
    tm: int,
    q: np.ndarray,
    planned: np.ndarray,
    motors: bool | None,
    rapid: bool | None,
    mci: str,
    conv: bool | None,
) -> None:
    msg = RobotMessage(seqno, tm, q, planned, motors, rapid, mci, conv, 12.5)
    out = decode_robot(encode_robot(msg))
    assert (out.seqno, out.tm_ms) == (seqno, tm)
    np.testing.assert_allclose(out.q, q, atol=1e-12)
    np.testing.assert_allclose(out.q_planned, planned, atol=1e-12)
    assert (out.motors_on, out.rapid_running, out.mci_state) == (motors, rapid, mci)
    assert out.convergence_met == conv
    assert out.feedback_time_s == pytest.approx(12.5)


@settings(max_examples=200, deadline=None)
@given(seqno=u32, tm=u32, q=joints, dq=st.none() | joints)
def test_sensor_message_round_trips(seqno: int, tm: int, q: np.ndarray, dq: np.ndarray) -> None:
    msg = SensorMessage(seqno, tm, q) if dq is None else SensorMessage(seqno, tm, q, dq)
    out = decode_sensor(encode_sensor(msg))
    assert (out.seqno, out.tm_ms) == (seqno, tm)
    np.testing.assert_allclose(out.q, q, atol=1e-12)
    np.testing.assert_allclose(out.dq, np.zeros(0) if dq is None else dq, atol=1e-12)


def test_the_wire_carries_degrees_and_the_message_types() -> None:
    """Read back with ABB's own message classes: joints in degrees, DATA and CORRECTION."""
    q = np.radians([10.0, -20.0, 30.0, 0.0, 90.0, -180.0])
    pb = egm_pb2.EgmSensor()
    pb.ParseFromString(encode_sensor(SensorMessage(seqno=7, tm_ms=5, q=q)))
    assert list(pb.planned.joints.joints) == pytest.approx([10.0, -20.0, 30.0, 0.0, 90.0, -180.0])
    assert pb.header.seqno == 7
    assert pb.header.mtype == egm_pb2.EgmHeader.MSGTYPE_CORRECTION
    rb = egm_pb2.EgmRobot()
    rb.ParseFromString(encode_robot(RobotMessage(seqno=3, tm_ms=12, q=q, motors_on=True)))
    assert list(rb.feedBack.joints.joints) == pytest.approx([10.0, -20.0, 30.0, 0.0, 90.0, -180.0])
    assert rb.header.mtype == egm_pb2.EgmHeader.MSGTYPE_DATA
    assert rb.motorState.state == egm_pb2.EgmMotorState.MOTORS_ON


def test_a_message_crosses_loopback_udp_both_ways() -> None:
    """Each message type makes a round trip over a real socket pair."""
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        a.settimeout(2.0)
        b.settimeout(2.0)
        q = np.radians([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        a.sendto(encode_robot(RobotMessage(seqno=1, tm_ms=4, q=q)), b.getsockname())
        data, addr = b.recvfrom(2048)
        got = decode_robot(data)
        assert got.seqno == 1
        np.testing.assert_allclose(got.q, q)
        b.sendto(encode_sensor(SensorMessage(seqno=2, tm_ms=4, q=q * 2)), addr)
        reply = decode_sensor(a.recvfrom(2048)[0])
        assert reply.seqno == 2
        np.testing.assert_allclose(reply.q, q * 2)
    finally:
        a.close()
        b.close()


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=300))
def test_decoding_garbage_raises_only_the_codec_error(data: bytes) -> None:
    for decode in (decode_robot, decode_sensor):
        with contextlib.suppress(EgmCodecError):
            decode(data)


def test_the_wrong_kind_of_message_is_refused() -> None:
    q = np.zeros(6)
    with pytest.raises(EgmCodecError, match="CORRECTION"):
        decode_sensor(encode_robot(RobotMessage(seqno=1, tm_ms=0, q=q)))
    cartesian = egm_pb2.EgmSensor()
    cartesian.header.mtype = egm_pb2.EgmHeader.MSGTYPE_CORRECTION
    cartesian.planned.cartesian.pos.x = 1.0
    cartesian.planned.cartesian.pos.y = 2.0
    cartesian.planned.cartesian.pos.z = 3.0
    with pytest.raises(EgmCodecError, match="joint mode"):
        decode_sensor(cartesian.SerializeToString())
    empty = egm_pb2.EgmRobot()
    empty.header.mtype = egm_pb2.EgmHeader.MSGTYPE_DATA
    with pytest.raises(EgmCodecError, match="no joint feedback"):
        decode_robot(empty.SerializeToString())
    with pytest.raises(EgmCodecError, match="not finite"):
        encode_sensor(SensorMessage(seqno=1, tm_ms=0, q=np.array([math.nan] * 6)))
    with pytest.raises(EgmCodecError, match="uint32"):
        encode_sensor(SensorMessage(seqno=2**32, tm_ms=0, q=q))


def _doubles(values: list[float]) -> bytes:
    """A proto2 ``repeated double`` (not packed): tag 0x09, then 8 little-endian bytes each."""
    return b"".join(b"\x09" + struct.pack("<d", v) for v in values)


def test_golden_bytes_written_from_the_published_layout() -> None:
    """egm.proto, by hand: EgmSensor {header 1 {seqno 1, tm 2, mtype 3}, planned 2
    {joints 1 {joints 1: repeated double}}}; EgmRobot {header 1, feedBack 2 {joints 1},
    motorState 4 {state 1}}; lengths are one-byte varints at these sizes."""
    joints = _doubles([0.0, 0.0, 0.0, 0.0, 0.0, 90.0])
    sensor = (
        bytes([0x0A, 6, 0x08, 1, 0x10, 2, 0x18, 3])  # header: seqno 1, tm 2, CORRECTION
        + bytes([0x12, len(joints) + 2, 0x0A, len(joints)])  # planned.joints
        + joints
    )
    assert sensor.hex() == (
        "0a0608011002180312380a36"
        + "090000000000000000" * 5
        + "090000000000805640"  # 90.0 as a little-endian double
    )
    q = np.radians([0.0, 0.0, 0.0, 0.0, 0.0, 90.0])
    assert encode_sensor(SensorMessage(seqno=1, tm_ms=2, q=q)) == sensor
    fed = _doubles([10.0, -20.0, 30.0, 0.0, 45.0, 180.0])
    robot = (
        bytes([0x0A, 6, 0x08, 7, 0x10, 28, 0x18, 2])  # header: seqno 7, tm 28 ms, DATA
        + bytes([0x12, len(fed) + 2, 0x0A, len(fed)])  # feedBack.joints
        + fed
        + bytes([0x22, 2, 0x08, 1])  # motorState: MOTORS_ON
    )
    msg = decode_robot(robot)
    assert (msg.seqno, msg.tm_ms, msg.motors_on) == (7, 28, True)
    np.testing.assert_allclose(msg.q, np.radians([10.0, -20.0, 30.0, 0.0, 45.0, 180.0]))
    assert msg.rapid_running is None and msg.mci_state == "undefined"
