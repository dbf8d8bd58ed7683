"""Reference trajectories in affine space (thesis §4.4, Fig. 4.15)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cell.core import lie
from cell.core.control import ControlConfig, Controller, affine_pose, pose_points
from cell.core.errors import ConfigError
from cell.core.jacobian import CalibrationPlan
from cell.core.trajectory import PROFILES, AffineTrajectory, profile_value, split_duration
from tests.cell.core import plant as rig

profiles = st.sampled_from(PROFILES)
unit = st.floats(min_value=0.0, max_value=1.0)


@st.composite
def poses(draw: st.DrawFn, k: int = 2) -> np.ndarray:
    """Stacked poses with modest rotation and deformation, translations in pixels."""
    out = []
    for _ in range(k):
        t = draw(arrays(np.float64, (2,), elements=st.floats(-80.0, 80.0)))
        rest = draw(arrays(np.float64, (4,), elements=st.floats(-0.4, 0.4)))
        out.append(np.concatenate([t, rest]))
    return np.concatenate(out)


@given(profiles, unit, unit)
def test_profiles_are_monotone_from_zero_to_one(profile: str, a: float, b: float) -> None:
    lo, hi = min(a, b), max(a, b)
    assert profile_value(profile, 0.0) == 0.0  # type: ignore[arg-type]
    assert profile_value(profile, 1.0) == 1.0  # type: ignore[arg-type]
    assert profile_value(profile, lo) <= profile_value(profile, hi) + 1e-15  # type: ignore[arg-type]
    assert 0.0 <= profile_value(profile, lo) <= 1.0  # type: ignore[arg-type]


def test_ramp_is_constant_speed_and_minimum_jerk_starts_and_stops_gently() -> None:
    taus = np.linspace(0.0, 1.0, 101)
    assert np.allclose([profile_value("ramp", t) for t in taus], taus)
    eps = 1e-4
    mj = lambda t: profile_value("min_jerk", t)  # noqa: E731
    for end in (0.0, 1.0):
        x = min(max(end, eps), 1.0 - eps)
        # Speed and acceleration vanish at both ends (to O(eps²) and O(eps)).
        assert abs((mj(x + eps) - mj(x - eps)) / (2 * eps)) < 1e-6
        assert abs((mj(x + eps) - 2 * mj(x) + mj(x - eps)) / eps**2) < 1e-2
    assert mj(0.5) == pytest.approx(0.5)
    assert (mj(0.5 + eps) - mj(0.5 - eps)) / (2 * eps) == pytest.approx(1.875, rel=1e-6)


@settings(max_examples=60, deadline=None)
@given(poses(), poses(), profiles, st.floats(0.2, 10.0))
def test_endpoints_are_exact_and_time_is_clamped(
    a: np.ndarray, b: np.ndarray, profile: str, duration: float
) -> None:
    traj = AffineTrajectory.line(a, b, duration, profile)  # type: ignore[arg-type]
    assert np.array_equal(traj.sample(0.0), a)
    assert np.array_equal(traj.sample(duration), b)
    assert np.array_equal(traj.sample(-1.0), a)
    assert np.array_equal(traj.sample(duration + 5.0), b)


@settings(max_examples=60, deadline=None)
@given(poses(), poses(), profiles, unit, unit)
def test_each_camera_moves_along_one_geodesic_monotonically(
    a: np.ndarray, b: np.ndarray, profile: str, u: float, v: float
) -> None:
    traj = AffineTrajectory.line(a, b, 2.0, profile)  # type: ignore[arg-type]
    t1, t2 = 2.0 * min(u, v), 2.0 * max(u, v)
    for c in range(0, 12, 6):
        start, end = lie.exp(a[c : c + 6]), lie.exp(b[c : c + 6])
        xi = lie.between(start, end)
        s1 = profile_value(profile, t1 / 2.0)  # type: ignore[arg-type]
        s2 = profile_value(profile, t2 / 2.0)  # type: ignore[arg-type]
        x1 = lie.exp(traj.sample(t1)[c : c + 6])
        x2 = lie.exp(traj.sample(t2)[c : c + 6])
        # On the geodesic: the step from the start is s·ξ, and s grows with time.
        assert np.allclose(lie.between(start, x1), s1 * xi, atol=1e-7)
        assert np.allclose(lie.between(start, x2), s2 * xi, atol=1e-7)
        assert s1 <= s2 + 1e-15


@settings(max_examples=60, deadline=None)
@given(poses(), poses(), profiles, unit)
def test_sample_is_the_matrix_geodesic(
    a: np.ndarray, b: np.ndarray, profile: str, u: float
) -> None:
    # sample() works on plain floats for speed; it must be log(exp(s·ξ)·X₀) per camera.
    traj = AffineTrajectory.line(a, b, 2.0, profile)  # type: ignore[arg-type]
    s = profile_value(profile, u)  # type: ignore[arg-type]
    got = traj.sample(2.0 * u)
    for c in range(0, 12, 6):
        start = lie.exp(a[c : c + 6])
        xi = lie.between(start, lie.exp(b[c : c + 6]))
        want = lie.log(lie.compose(lie.exp(s * xi), start))
        assert np.allclose(got[c : c + 6], want, rtol=1e-12, atol=1e-12)


def test_via_point_above_then_straight_down() -> None:
    rng = np.random.default_rng(2)
    start, target = rng.normal(size=12) * 0.1, rng.normal(size=12) * 0.1
    start[[0, 1, 6, 7]] *= 300.0
    above = np.array([0.0, -40.0, 0.0, 0.0, 0.0, 0.0])  # 40 px up in both images
    traj = AffineTrajectory.approach(start, target, above, transfer_s=3.0, descend_s=2.0)
    assert traj.duration == pytest.approx(5.0)
    via = traj.sample(3.0)
    for c in range(0, 12, 6):
        carried = lie.compose(lie.exp(above), lie.exp(target[c : c + 6]))
        assert np.allclose(lie.exp(via[c : c + 6]), carried, atol=1e-9)
        # During the descent the marker image only translates, straight down in the image.
        for t in np.linspace(3.0, 5.0, 9):
            step = lie.between(lie.exp(via[c : c + 6]), lie.exp(traj.sample(float(t))[c : c + 6]))
            assert np.allclose(step[[0, 2, 3, 4, 5]], 0.0, atol=1e-9)
            assert -1e-9 <= step[1] <= 40.0 + 1e-9
    assert np.allclose(traj.sample(5.0), target)


def test_samples_at_the_control_rate() -> None:
    a, b = np.zeros(6), np.array([10.0, 5.0, 0.1, 0.0, 0.0, 0.0])
    traj = AffineTrajectory.line(a, b, 1.0, "ramp")
    ticks = traj.times(0.02)
    assert len(ticks) == 51 and ticks[-1] == pytest.approx(1.0)
    samples = traj.samples(0.02)
    assert samples.shape == (51, 6)
    assert np.allclose(samples[0], a) and np.allclose(samples[-1], b)
    # A ramp moves equal geodesic steps per tick.
    steps = [
        np.linalg.norm(lie.between(lie.exp(x), lie.exp(y))) for x, y in itertools.pairwise(samples)
    ]
    assert np.allclose(steps, steps[0], rtol=1e-6)
    assert len(AffineTrajectory.line(a, b, 0.05).times(0.02)) == 4  # 0, h, 2h, 3h ≥ T


@pytest.mark.parametrize(
    ("args", "key"),
    [
        (([np.zeros(6)], [1.0]), "points"),
        (([np.zeros(6), np.zeros(5)], [1.0]), "points"),
        (([np.zeros(6), np.zeros(6)], [0.0]), "durations"),
        (([np.zeros(6), np.zeros(6)], [1.0, 2.0]), "durations"),
        (([np.zeros(6), [0, 0, math.pi, 0, 0, 0]], [1.0]), "points"),
    ],
)
def test_malformed_trajectories_name_the_key(args: tuple[object, object], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        AffineTrajectory(*args)  # type: ignore[arg-type]
    assert info.value.details["key"] == key


def test_unknown_profile_is_refused() -> None:
    with pytest.raises(ConfigError, match="profile"):
        AffineTrajectory([np.zeros(6), np.ones(6)], [1.0], "cubic")  # type: ignore[arg-type]


def test_plant_follows_a_via_point_approach_with_feed_forward() -> None:
    """Fig. 4.15 on the plant: above the grasp pose, then straight down, with feed-forward."""
    pl = rig.Plant(rig.stereo(), noise_px=0.1, seed=3)
    ref = pl.observe(rig.Q_HOME)
    est = rig.calibrate(pl, CalibrationPlan(), rig.Q_HOME, ref)
    q_grasp = rig.Q_HOME + np.radians([6.0, 4.0, 3.0, -3.0, 2.0, 4.0])
    grasp = pl.image_points(q_grasp)
    a0 = affine_pose(ref, pl.image_points(rig.Q_HOME))
    traj = AffineTrajectory.approach(a0, affine_pose(ref, grasp), [0, -30.0, 0, 0, 0, 0], 3.0, 2.0)
    h = 0.02
    ctl = Controller(ControlConfig(h=h, p=10.0, max_joint_speed=(1.5,) * 6), est)
    run = rig.servo(pl, ctl, rig.Q_HOME, ref, grasp, 300, ref_at=traj.sample)
    assert not run.failed
    track = [
        np.sqrt(
            np.mean(np.sum((pl.image_points(q) - pose_points(ref, traj.sample(n * h))) ** 2, -1))
        )
        for n, q in enumerate(run.q[:-1])
    ]
    assert max(track) < 1.0  # within a pixel of the moving reference throughout
    assert run.final_residual(20) < 0.1
    # It really went above first: at the via time the marker is ~30 px higher than at grasp.
    lift = pl.image_points(run.q[150])[:, :, 1].mean() - grasp[:, :, 1].mean()
    assert lift == pytest.approx(-30.0, abs=1.5)


@given(
    total=st.floats(0.1, 100.0),
    shares=st.lists(st.one_of(st.none(), st.floats(0.01, 0.3)), max_size=3),
)
def test_split_duration_gives_each_share_and_splits_the_rest(
    total: float, shares: list[float | None]
) -> None:
    out = split_duration(total, shares)
    assert len(out) == len(shares) + 1 and all(d > 0.0 for d in out)
    assert math.fsum(out) == pytest.approx(total, rel=1e-9)
    for d, share in zip(out, shares, strict=False):
        if share is not None:
            assert d == pytest.approx(share * total)
    free = [d for d, x in zip(out, [*shares, None], strict=True) if x is None]
    assert max(free) == pytest.approx(min(free))


@pytest.mark.parametrize(
    ("shares", "match"),
    [([0.6, 0.4], "add up to 1"), ([1.0], "share must lie in"), ([0.0], "share must lie in")],
)
def test_split_duration_refuses_shares_that_leave_no_time(
    shares: list[float | None], match: str
) -> None:
    with pytest.raises(ConfigError, match=match) as e:
        split_duration(2.0, shares)
    assert e.value.details["key"] == "via"
