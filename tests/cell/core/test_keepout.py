"""Joint-space keep-out boxes: the pure geometry, the supervisor's checks and the config."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from api.errors import status_for
from cell.config import parse_config
from cell.core import safety
from cell.core.errors import ConfigError, KeepOut, KeepOutEntered, LimitViolation, MoveFault
from cell.core.keepout import (
    KeepOutBox,
    box_contains,
    boxes_from_degrees,
    check_keep_out,
    check_keep_out_path,
    segment_hits,
)

angle = st.floats(-3.0, 3.0, allow_nan=False)
vec6 = st.lists(angle, min_size=6, max_size=6).map(np.array)


@st.composite
def boxes(draw: st.DrawFn) -> KeepOutBox:
    """A box with each joint bounded (a width of 0.05 to 1 rad) or, now and then, free."""
    lo = np.array(draw(st.lists(st.floats(-2.5, 1.5), min_size=6, max_size=6)))
    width = np.array(draw(st.lists(st.floats(0.05, 1.0), min_size=6, max_size=6)))
    free = np.array(draw(st.lists(st.booleans(), min_size=6, max_size=6)))
    assume(not free.all())
    return KeepOutBox("b", np.where(free, -np.inf, lo), np.where(free, np.inf, lo + width))


def _inside(draw: Any, box: KeepOutBox) -> np.ndarray:
    lo = np.where(np.isinf(box.lower), -3.0, box.lower)
    hi = np.where(np.isinf(box.upper), 3.0, box.upper)
    # strictly inside: on a face, rounding decides which side the segment passes
    u = np.array(draw(st.lists(st.floats(0.01, 0.99), min_size=6, max_size=6)))
    out: np.ndarray = lo + u * (hi - lo)
    return out


@given(st.data(), boxes())
def test_a_point_inside_is_refused(data: st.DataObject, box: KeepOutBox) -> None:
    q = _inside(data.draw, box)
    assert box_contains(box, q)
    with pytest.raises(KeepOut) as err:
        check_keep_out([box], q, "the jog target")
    assert err.value.code == "KEEP_OUT" and err.value.details["box"] == "b"
    assert "the jog target is inside the keep-out box 'b'" in err.value.message


@given(st.data(), boxes(), vec6, st.floats(0.01, 0.99))
def test_a_segment_through_a_box_is_refused(
    data: st.DataObject, box: KeepOutBox, d: np.ndarray, t: float
) -> None:
    # a segment through a point inside, with both ends outside the box
    p = _inside(data.draw, box)
    assume(np.linalg.norm(d) > 0.1)
    d = d / np.linalg.norm(d) * 20.0  # longer than any box's diagonal: both ends leave it
    q0, q1 = p - t * d, p + (1.0 - t) * d
    assume(not box_contains(box, q0) and not box_contains(box, q1))
    assert segment_hits(box, q0, q1)
    with pytest.raises(KeepOut, match="passes through the keep-out box 'b'"):
        check_keep_out_path([box], q0, q1)


@given(boxes(), vec6, vec6, st.integers(0, 5), st.booleans())
def test_a_segment_beyond_one_face_passes(
    box: KeepOutBox, a: np.ndarray, b: np.ndarray, j: int, above: bool
) -> None:
    # both ends beyond the same face of a bounded joint: the whole segment is outside
    bound = box.upper[j] if above else box.lower[j]
    assume(math.isfinite(bound))
    off = 0.01 + np.abs(np.array([a[j], b[j]]))
    a[j], b[j] = (bound + off) if above else (bound - off)
    assert not segment_hits(box, a, b)
    check_keep_out_path([box], a, b)


@given(boxes(), vec6, vec6)
def test_the_slab_method_never_misses_a_sampled_point_inside(
    box: KeepOutBox, a: np.ndarray, b: np.ndarray
) -> None:
    ts = np.linspace(0.0, 1.0, 401)[:, None]
    sampled = ((a + ts * (b - a) >= box.lower) & (a + ts * (b - a) <= box.upper)).all(axis=1)
    if sampled.any():
        assert segment_hits(box, a, b)
    if not segment_hits(box, a, b):
        check_keep_out_path([box], a, b)


def test_leaving_a_box_is_allowed_entering_or_moving_within_is_not() -> None:
    box = boxes_from_degrees([("table", [None, 40, None, None, None, None], [None] * 6)])[0]
    inside, outside = np.radians([0, 50, 0, 0, 0, 0]), np.radians([0, 30, 0, 0, 0, 0])
    check_keep_out_path([box], inside, outside)  # the way out
    with pytest.raises(KeepOut, match="the end of the move is inside"):
        check_keep_out_path([box], outside, inside)
    with pytest.raises(KeepOut):
        check_keep_out_path([box], inside, np.radians([0, 60, 0, 0, 0, 0]))
    assert "J2 ≥ 40.0°" in box.describe()


LIMITS = safety.SafetyLimits(
    lower=np.radians([-180, -100, -60, -200, -120, -200]),
    upper=np.radians([180, 100, 60, 200, 120, 200]),
    margin=math.radians(2),
    max_speed=np.radians([150] * 6),
    max_accel=np.radians([600] * 6),
    keep_out=boxes_from_degrees(
        [("fixture", [10, None, None, None, None, None], [20] + [None] * 5)]
    ),
)


def test_the_supervisor_refuses_targets_and_set_points_in_a_box() -> None:
    with pytest.raises(KeepOut) as err:
        safety.check_joint_target(LIMITS, np.radians([15, 0, 0, 0, 0, 0]), "the jog target")
    assert isinstance(err.value, LimitViolation)  # callers that refuse limits refuse it too
    safety.check_joint_target(LIMITS, np.radians([25, 0, 0, 0, 0, 0]))
    # a streamed set-point that steps into the box, from beside it
    h = 0.004
    q_now = np.radians([9.9, 0, 0, 0, 0, 0])
    v_prev = np.radians([100.0, 0, 0, 0, 0, 0])  # J1 running at 100°/s: 0.4° a tick
    with pytest.raises(KeepOut):
        safety.limit_command(LIMITS, q_now, q_now + np.radians([0.4, 0, 0, 0, 0, 0]), v_prev, h)
    # one that stays outside passes
    safety.limit_command(LIMITS, q_now, q_now - np.radians([0.1, 0, 0, 0, 0, 0]), np.zeros(6), h)


def test_a_tick_that_steps_over_a_thin_box_is_refused() -> None:
    thin = boxes_from_degrees([("plate", [10.0] + [None] * 5, [10.1] + [None] * 5)])
    limits = safety.SafetyLimits(
        LIMITS.lower, LIMITS.upper, LIMITS.margin, LIMITS.max_speed, LIMITS.max_accel, thin
    )
    q_now, v_prev = np.radians([9.9, 0, 0, 0, 0, 0]), np.radians([100.0, 0, 0, 0, 0, 0])
    step = np.radians([0.4, 0, 0, 0, 0, 0])  # ends at 10.3°, beyond the box
    safety.check_joint_target(limits, q_now + step)  # the end alone is outside
    with pytest.raises(KeepOut, match="passes through the keep-out box 'plate'"):
        safety.limit_command(limits, q_now, q_now + step, v_prev, 0.004)


def test_codes_and_statuses() -> None:
    assert KeepOut.code == KeepOutEntered.code == "KEEP_OUT"
    assert issubclass(KeepOutEntered, MoveFault)  # mid-move: a fault, the cell halts
    assert status_for("KEEP_OUT") == 422


def _box(**kw: object) -> dict[str, object]:
    return {
        "name": "table",
        "lower_deg": [None, 40, None, None, None, None],
        "upper_deg": [None] * 6,
        **kw,
    }


def test_config_reads_boxes_with_unbounded_joints() -> None:
    cfg = parse_config({"safety": {"keep_out": [_box()]}})
    (box,) = cfg.safety.keep_out_boxes()
    assert box.name == "table" and math.isinf(box.upper[1]) and math.isinf(box.lower[0])
    assert box.lower[1] == pytest.approx(math.radians(40))
    assert parse_config({}).safety.keep_out_boxes() == ()


@pytest.mark.parametrize(
    ("box", "reason"),
    [
        (_box(lower_deg=[0] * 5), "give 6 values"),
        (
            _box(lower_deg=[0] * 6, upper_deg=[10, 10, -5, 10, 10, 10]),
            "J3: lower bound 0.0° is above",
        ),
        (_box(lower_deg=[None] * 6), "unbounded on every joint"),
        (_box(name=""), "name"),
        ({"lower_deg": [0] * 6, "upper_deg": [1] * 6}, "name"),
    ],
)
def test_config_refuses_bad_boxes(box: dict[str, object], reason: str) -> None:
    with pytest.raises(ConfigError, match=r"safety\.keep_out") as err:
        parse_config({"safety": {"keep_out": [box]}})
    assert reason in err.value.message


def test_config_refuses_repeated_box_names() -> None:
    with pytest.raises(ConfigError, match="repeated: table"):
        parse_config({"safety": {"keep_out": [_box(), _box()]}})
