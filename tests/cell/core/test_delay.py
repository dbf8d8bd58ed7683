"""Delay compensation (cell.core.delay): the predictor's properties, and a delayed ramp on
the synthetic plant."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cell.core.control import ControlConfig, Controller, affine_pose, pose_points
from cell.core.delay import joints_at, predict_pose
from cell.core.errors import ConfigError
from cell.core.jacobian import CalibrationPlan
from cell.core.trajectory import AffineTrajectory
from tests.cell.core import plant as rig

H = 0.02
finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
small = st.floats(-0.5, 0.5, allow_nan=False, allow_infinity=False)


@st.composite
def pose_and_jacobian(draw: st.DrawFn) -> tuple[int, np.ndarray, np.ndarray]:
    k = draw(st.integers(1, 3))
    a = draw(arrays(np.float64, (6 * k,), elements=finite))
    jac = draw(arrays(np.float64, (6 * k, 6), elements=finite))
    return k, a, jac


@settings(max_examples=60, deadline=None)
@given(pose_and_jacobian())
def test_no_motion_leaves_the_measurement_as_it_is(
    case: tuple[int, np.ndarray, np.ndarray],
) -> None:
    k, a, jac = case
    assert np.array_equal(predict_pose(a, jac, np.zeros((k, 6))), a)
    assert np.array_equal(predict_pose(a, jac, np.zeros(6)), a)


@settings(max_examples=60, deadline=None)
@given(
    pose_and_jacobian(),
    arrays(np.float64, (3, 6), elements=small),
    arrays(np.float64, (3, 6), elements=small),
    st.floats(-3.0, 3.0),
    st.floats(-3.0, 3.0),
)
def test_the_prediction_is_linear_in_the_joint_motion(
    case: tuple[int, np.ndarray, np.ndarray],
    d1: np.ndarray,
    d2: np.ndarray,
    s1: float,
    s2: float,
) -> None:
    k, a, jac = case
    d1, d2 = d1[:k], d2[:k]

    def moved(d: np.ndarray) -> np.ndarray:
        return predict_pose(a, jac, d) - a

    lhs = moved(s1 * d1 + s2 * d2)
    rhs = s1 * moved(d1) + s2 * moved(d2)
    assert np.allclose(lhs, rhs, atol=1e-9 * (1.0 + np.abs(rhs).max()))


@settings(max_examples=40, deadline=None)
@given(pose_and_jacobian(), arrays(np.float64, (3, 6), elements=small))
def test_each_camera_moves_by_its_own_block_and_motion(
    case: tuple[int, np.ndarray, np.ndarray], d: np.ndarray
) -> None:
    k, a, jac = case
    out = predict_pose(a, jac, d[:k])
    for c in range(k):
        rows = slice(6 * c, 6 * c + 6)
        assert np.allclose(out[rows], a[rows] + jac[rows] @ d[c], atol=1e-9)


@st.composite
def history(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    n = draw(st.integers(1, 8))
    gaps = draw(arrays(np.float64, (n,), elements=st.floats(1e-3, 0.1)))
    times = np.cumsum(gaps)
    joints = draw(arrays(np.float64, (n, 6), elements=st.floats(-3.0, 3.0)))
    return times, joints


@settings(max_examples=60, deadline=None)
@given(history(), pose_and_jacobian())
def test_a_frame_of_age_zero_is_the_measurement(
    hist: tuple[np.ndarray, np.ndarray], case: tuple[int, np.ndarray, np.ndarray]
) -> None:
    """Exposed at the tick (or at any reading's time, with the robot read then): Δq = 0."""
    times, joints = hist
    k, a, jac = case
    for i, t in enumerate(times):
        dq = joints[i] - joints_at(times, joints, float(t))
        assert np.array_equal(dq, np.zeros(6))
        assert np.array_equal(predict_pose(a, jac, np.tile(dq, (k, 1))), a)


@settings(max_examples=60, deadline=None)
@given(history(), st.floats(-1.0, 2.0))
def test_joints_between_readings_are_interpolated_and_held_outside(
    hist: tuple[np.ndarray, np.ndarray], t: float
) -> None:
    times, joints = hist
    q = joints_at(times, joints, t)
    if t <= times[0]:
        assert np.array_equal(q, joints[0])
    elif t >= times[-1]:
        assert np.array_equal(q, joints[-1])
    else:
        i = int(np.searchsorted(times, t, side="right"))
        lo, hi = np.minimum(joints[i - 1], joints[i]), np.maximum(joints[i - 1], joints[i])
        assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)
        w = (t - times[i - 1]) / (times[i] - times[i - 1])
        assert np.allclose(q, joints[i - 1] + w * (joints[i] - joints[i - 1]))


def test_malformed_inputs_are_refused_naming_them() -> None:
    with pytest.raises(ConfigError, match="dq"):
        predict_pose(np.zeros(12), np.zeros((12, 6)), np.zeros((3, 6)))
    with pytest.raises(ConfigError, match="6k"):
        predict_pose(np.zeros(7), np.zeros((7, 6)), np.zeros(6))
    with pytest.raises(ConfigError, match="joint history"):
        joints_at(np.zeros(0), np.zeros((0, 6)), 0.0)


# --- the delayed ramp on the synthetic plant ----------------------------------------------


def delayed_ramp(delay_ticks: int, compensate: bool, hgp: float = 0.2) -> float:
    """RMS tracking error (px, noise-free truth against the reference, every tick of a 3 s
    ramp) of the stereo plant when each tick's frame was exposed ``delay_ticks`` ticks ago.

    The camera runs at the control rate here, so a frame of delay is a tick; with
    ``compensate`` the law acts on :func:`predict_pose` of that frame, Δq the motion since.
    """
    pl = rig.Plant(rig.stereo(), noise_px=0.1, seed=3)
    ref = pl.observe(rig.Q_HOME)
    est = rig.calibrate(pl, CalibrationPlan(), rig.Q_HOME, ref)
    ctl = Controller(ControlConfig(h=H, p=hgp / H, max_joint_speed=(2.0,) * 6), est)
    goal = pl.image_points(rig.Q_HOME + np.radians([4.0, -3.0, 3.0, 6.0, 5.0, 6.0]))
    a0 = affine_pose(ref, pl.image_points(rig.Q_HOME))
    traj = AffineTrajectory.line(a0, affine_pose(ref, goal), 3.0, profile="ramp")
    state = ctl.initial_state()
    qs = [rig.Q_HOME.copy()]
    errors = []
    for n in range(int(3.0 / H)):
        t = n * H
        seen = qs[max(0, n - delay_ticks)]  # the joints when the frame was exposed
        a = affine_pose(ref, pl.observe(seen))
        if compensate:
            a = predict_pose(a, est.jacobian, qs[n] - seen)
        dq, state, _ = ctl.step(state, a, traj.sample(t), traj.sample(ctl.feed_forward_time(t)))
        qs.append(qs[n] + dq)
        err = pl.image_points(qs[-1]) - pose_points(ref, traj.sample(t + H))
        errors.append(float(np.mean(np.sum(err * err, axis=-1))))
    return float(np.sqrt(np.mean(errors)))


def test_compensation_tracks_a_ramp_with_three_frames_of_delay_better() -> None:
    plain = delayed_ramp(3, compensate=False)
    compensated = delayed_ramp(3, compensate=True)
    undelayed = delayed_ramp(0, compensate=False)
    # Uncompensated, the feedback reads the marker three frames behind and pushes it
    # ahead of the reference by the ramp's speed × the delay; compensated, the error is
    # back near the delay-free loop's.
    assert compensated < 0.4 * plain
    assert compensated < 1.5 * undelayed + 0.05
