"""The simple_message codec: golden bytes written by hand from the published layout, round
trips of every message type, and the streaming parser under split, merged and bad frames."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.abb.simple_message import (
    CommType,
    DecodeError,
    FrameParser,
    JointPosition,
    JointTrajPt,
    Message,
    Mode,
    MsgType,
    Ping,
    ReplyCode,
    SpecialSeq,
    Status,
    decode,
    encode,
    encode_message,
)

ONE, HALF, MINUS_TWO, ZERO = "0000803f", "0000003f", "000000c0", "00000000"


def _hex(*words: str) -> bytes:
    return bytes.fromhex("".join(words))


# Each vector: length (bytes after itself), msg_type, comm_type, reply_code, body, in
# little-endian int32 / float32 words as the layout lays them out.
GOLDEN = [
    (
        _hex("0c000000", "01000000", "02000000", "00000000"),
        Message(MsgType.PING, CommType.REQUEST, ReplyCode.INVALID, Ping()),
    ),
    (
        _hex("0c000000", "01000000", "03000000", "01000000"),
        Message(MsgType.PING, CommType.REPLY, ReplyCode.SUCCESS, Ping()),
    ),
    (
        _hex("38000000", "0a000000", "01000000", "00000000", "00000000")
        + _hex(ONE, HALF, MINUS_TWO, ZERO, ZERO, ONE, ZERO, ZERO, ZERO, ZERO),
        Message(
            MsgType.JOINT_POSITION,
            CommType.TOPIC,
            ReplyCode.INVALID,
            JointPosition(0, (1.0, 0.5, -2.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)),
        ),
    ),
    (
        _hex("40000000", "0b000000", "02000000", "00000000", "ffffffff")
        + _hex(HALF, ZERO, ZERO, ZERO, ZERO, ZERO, ZERO, ZERO, ZERO, ZERO)
        + _hex(ONE, HALF),
        Message(
            MsgType.JOINT_TRAJ_PT,
            CommType.REQUEST,
            ReplyCode.INVALID,
            JointTrajPt(SpecialSeq.START_DOWNLOAD, (0.5,) + (0.0,) * 9, 1.0, 0.5),
        ),
    ),
    (
        _hex("40000000", "0b000000", "03000000", "02000000", "fdffffff")
        + _hex(*[ZERO] * 10)
        + _hex(ZERO, ZERO),
        Message(
            MsgType.JOINT_TRAJ_PT,
            CommType.REPLY,
            ReplyCode.FAILURE,
            JointTrajPt(SpecialSeq.END, (0.0,) * 10),
        ),
    ),
    (  # the RAPID server's reply to a trajectory point: the header alone
        _hex("0c000000", "0b000000", "03000000", "01000000"),
        Message(MsgType.JOINT_TRAJ_PT, CommType.REPLY, ReplyCode.SUCCESS, None),
    ),
    (
        _hex("28000000", "0d000000", "01000000", "00000000")
        + _hex("01000000", "00000000", "39300000", "00000000", "01000000", "02000000", "ffffffff"),
        Message(
            MsgType.STATUS,
            CommType.TOPIC,
            ReplyCode.INVALID,
            Status(1, 0, 12345, 0, 1, Mode.AUTO, -1),
        ),
    ),
]


@pytest.mark.parametrize(("wire", "msg"), GOLDEN, ids=lambda v: getattr(v, "msg_type", ""))
def test_golden_vectors(wire: bytes, msg: Message) -> None:
    assert encode_message(msg) == wire
    assert decode(wire) == msg


def test_body_sizes_follow_the_layout() -> None:
    assert len(encode(JointTrajPt(1, (0.0,) * 6))) == 4 + 12 + 52
    assert len(encode(JointPosition(0, (0.0,) * 6))) == 4 + 12 + 44
    assert len(encode(Status())) == 4 + 12 + 28
    assert len(encode(Ping())) == 4 + 12
    # six joints are padded to ten slots
    assert decode(encode(JointPosition(3, (1.0,) * 6))).body == JointPosition(
        3, (1.0,) * 6 + (0.0,) * 4
    )


def test_decode_refuses_bad_frames() -> None:
    wire = encode(Ping())
    with pytest.raises(DecodeError, match="length says"):
        decode(wire + b"\x00")
    with pytest.raises(DecodeError, match="unknown msg_type 99"):
        decode(struct.pack("<iiii", 12, 99, 1, 0))
    short = struct.pack("<iiii", 12 + 8, 11, 2, 0) + b"\x00" * 8
    with pytest.raises(DecodeError, match="JOINT_TRAJ_PT body is 8 bytes, expected 52"):
        decode(short)
    nan = struct.pack("<iiii", 12 + 44, 10, 1, 0) + struct.pack("<i10f", 0, float("nan"), *[0] * 9)
    with pytest.raises(DecodeError, match="NaN"):
        decode(nan)


finite = st.floats(-10.0, 10.0, width=32)
bodies = st.one_of(
    st.just(Ping()),
    st.builds(JointPosition, st.integers(-(2**31), 2**31 - 1), st.tuples(*[finite] * 10)),
    st.builds(
        JointTrajPt,
        st.integers(-(2**31), 2**31 - 1),
        st.tuples(*[finite] * 10),
        finite,
        st.floats(0, 100, width=32),
    ),
    st.builds(
        Status,
        *[st.integers(-1, 1)] * 2,
        st.integers(-(2**31), 2**31 - 1),
        *[st.integers(-1, 1)] * 2,
        st.sampled_from([-1, 1, 2]),
        st.integers(-1, 1),
    ),
)
messages = st.tuples(bodies, st.sampled_from(list(CommType)), st.sampled_from(list(ReplyCode)))


@given(st.lists(messages, min_size=1, max_size=8), st.data())
@settings(max_examples=150, deadline=None)
def test_every_type_round_trips_through_split_and_merged_feeds(
    msgs: list[tuple[object, CommType, ReplyCode]], data: st.DataObject
) -> None:
    wire = b"".join(encode(b, c, r) for b, c, r in msgs)  # type: ignore[arg-type]
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=6)))
    parser = FrameParser()
    out: list[Message] = []
    for a, b in zip([0, *cuts], [*cuts, len(wire)], strict=True):
        out += parser.feed(wire[a:b])
    assert [(m.body, m.comm_type, m.reply_code) for m in out] == msgs
    assert parser.stats.messages == len(msgs) and parser.pending == 0
    assert parser.stats.errors == 0


def test_the_parser_counts_what_it_skips_and_stays_in_step() -> None:
    parser = FrameParser()
    good = encode(Ping(), CommType.REQUEST)
    unknown = struct.pack("<iiii", 12, 42, 1, 0)
    short = struct.pack("<iiii", 16, 11, 2, 0) + b"\x00" * 4
    bad_comm = struct.pack("<iiii", 12, 1, 9, 0)
    out = parser.feed(good + unknown + short + bad_comm + good[:5])
    assert len(out) == 1
    assert (parser.stats.unknown_type, parser.stats.bad_body, parser.stats.bad_header) == (1, 1, 1)
    assert parser.stats.merged == 1 and parser.stats.split == 1
    assert len(parser.feed(good[5:])) == 1
    assert not parser.desynced


@pytest.mark.parametrize("length", [-1, 0, 11, 5000])
def test_an_impossible_length_loses_the_stream(length: int) -> None:
    parser = FrameParser()
    assert parser.feed(struct.pack("<i", length) + encode(Ping())) == []
    assert parser.desynced and parser.stats.bad_length == 1
    assert parser.feed(encode(Ping())) == []  # ignored until the owner reconnects
    parser.reset()
    assert len(parser.feed(encode(Ping()))) == 1


@given(st.lists(st.binary(max_size=200), max_size=10))
@settings(max_examples=300, deadline=None)
def test_the_parser_never_raises_on_noise(chunks: list[bytes]) -> None:
    parser = FrameParser()
    for chunk in chunks:
        for msg in parser.feed(chunk):
            assert isinstance(msg, Message)
    assert parser.stats.bytes <= sum(map(len, chunks))


@given(st.binary(min_size=1, max_size=64), st.integers(0, 200))
@settings(max_examples=200, deadline=None)
def test_corrupted_bytes_in_a_valid_stream_never_raise(noise: bytes, at: int) -> None:
    wire = bytearray(b"".join(encode(JointPosition(i, (0.1 * i,) * 6)) for i in range(4)))
    at = at % len(wire)
    wire[at : at + len(noise)] = noise
    parser = FrameParser()
    got = parser.feed(bytes(wire))
    assert len(got) <= 4
