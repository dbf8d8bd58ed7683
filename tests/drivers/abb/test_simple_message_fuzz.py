"""Bad simple_message frames, fuzzed: ``decode`` and ``decode_frame`` give a message or a
``DecodeError`` whose ``reason`` is one of the parser's counters, never another exception;
the parser counts every frame it is given, as a message or as an error."""

from __future__ import annotations

import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.abb.simple_message import (
    BODY_SIZE,
    HEADER,
    LENGTH,
    DecodeError,
    FrameParser,
    JointPosition,
    JointTrajPt,
    Message,
    ParserStats,
    decode,
    decode_frame,
)

REASONS = {"bad_length", "unknown_type", "bad_header", "bad_body"}
assert set(ParserStats().as_dict()) >= REASONS

int32 = st.integers(-(2**31), 2**31 - 1)
# Header words near the valid ones as often as anywhere.
near = st.one_of(st.integers(-2, 14), int32)
# Bodies of each valid size (and others), whose bytes may hold NaNs and infinities.
body_sizes = st.one_of(st.sampled_from(sorted(set(BODY_SIZE.values()))), st.integers(0, 80))
nasty_floats = st.floats(width=32, allow_nan=True, allow_infinity=True)


@st.composite
def frames(draw: st.DrawFn) -> bytes:
    """One frame after its length prefix: a header of any words and a body of any size."""
    head = HEADER.pack(draw(near), draw(near), draw(near))
    size = draw(body_sizes)
    if size % 4 == 0 and draw(st.booleans()):
        body = struct.pack(f"<{size // 4}f", *draw(st.lists(nasty_floats, min_size=size // 4,
                                                            max_size=size // 4)))  # fmt: skip
    else:
        body = draw(st.binary(min_size=size, max_size=size))
    return head + body


def _decoded_or_refused(call: object, data: bytes) -> Message | None:
    try:
        msg = call(data)  # type: ignore[operator]
    except DecodeError as exc:
        assert exc.reason in REASONS, exc.reason
        assert str(exc), "a DecodeError says what is wrong"
        return None
    assert isinstance(msg, Message)
    if isinstance(msg.body, JointPosition | JointTrajPt):
        assert all(math.isfinite(v) for v in msg.body.joints), "no NaN joint gets through"
    return msg


@given(st.binary(max_size=120))
@settings(max_examples=300, deadline=None)
def test_decode_of_any_bytes_is_a_message_or_a_decode_error(data: bytes) -> None:
    _decoded_or_refused(decode, data)
    _decoded_or_refused(decode_frame, data)


@given(frames())
@settings(max_examples=300, deadline=None)
def test_decode_of_any_framed_header_and_body_is_a_message_or_a_decode_error(
    frame: bytes,
) -> None:
    whole = LENGTH.pack(len(frame)) + frame
    assert _decoded_or_refused(decode, whole) == _decoded_or_refused(decode_frame, frame)


@given(st.lists(frames(), min_size=1, max_size=8), st.integers(1, 64))
@settings(max_examples=150, deadline=None)
def test_the_parser_counts_every_frame_as_a_message_or_an_error(
    batch: list[bytes], chunk: int
) -> None:
    wire = b"".join(LENGTH.pack(len(f)) + f for f in batch)
    parser = FrameParser()
    got = []
    for i in range(0, len(wire), chunk):
        got += parser.feed(wire[i : i + chunk])
    refused = sum(1 for f in batch if _decoded_or_refused(decode_frame, f) is None)
    assert not parser.desynced  # every length here is a possible one
    assert len(got) == parser.stats.messages == len(batch) - refused
    assert parser.stats.errors == refused
