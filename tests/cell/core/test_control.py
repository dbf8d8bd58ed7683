"""The affine-space servo (thesis §3.5–3.6, §4.2.5, §4.3, §5.4) on the synthetic plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cell.core import control, lie
from cell.core.control import (
    AffinePoseMeter,
    BroydenConfig,
    ControlConfig,
    Controller,
    affine_pose,
    broyden_update,
    check_stability,
    pose_points,
)
from cell.core.errors import ConfigError, UnstableGain
from cell.core.jacobian import CalibrationPlan, JacobianEstimate
from cell.core.lie import AffineError
from cell.core.trajectory import AffineTrajectory
from tests.cell.core import plant as rig
from tests.public_names import assert_public_names

H = 0.02
VMAX = (2.0,) * 6
TRAPEZOID = np.array([[-60.0, -40.0], [60.0, -40.0], [40.0, 40.0], [-40.0, 40.0]])


def marker_at(x: float, y: float, scale: float = 1.0) -> np.ndarray:
    """The trapezoid's dots, scaled and centred at (x, y) pixels."""
    return np.asarray(TRAPEZOID * scale + np.array([x, y]))


def setup(
    cams: list[rig.PinholeCamera], seed: int = 0, noise: float = 0.1, **estimate: object
) -> tuple[rig.Plant, np.ndarray, JacobianEstimate]:
    pl = rig.Plant(cams, noise_px=noise, seed=seed)
    ref = pl.observe(rig.Q_HOME)
    return pl, ref, rig.calibrate(pl, CalibrationPlan(), rig.Q_HOME, ref, **estimate)


def near_target(seed: int, spread_deg: float = 6.0) -> np.ndarray:
    rng = np.random.default_rng(100 + seed)
    return np.asarray(rig.Q_HOME + np.radians(rng.uniform(-spread_deg, spread_deg, 6)))


def far_target(pl: rig.Plant, seed: int, distance_deg: float) -> np.ndarray:
    """A target ``distance_deg`` from home in joint space where both cameras see the marker."""
    rng = np.random.default_rng(1000 + seed)
    while True:
        u = rng.normal(size=6)
        q = rig.Q_HOME + math.radians(distance_deg) * u / np.linalg.norm(u)
        if pl.visible(q, max_tilt_deg=50.0):
            return np.asarray(q)


def gain(hgp: float, **kw: object) -> ControlConfig:
    """A config with the loop gain h·G·P = hgp (G = I)."""
    return ControlConfig(h=H, p=hgp / H, max_joint_speed=VMAX, **kw)  # type: ignore[arg-type]


# --- measurement ------------------------------------------------------------------------


def test_affine_pose_acts_about_the_reference_centroid() -> None:
    ref = np.stack([marker_at(300.0, 200.0), marker_at(100.0, 400.0, 0.8)])
    assert np.allclose(affine_pose(ref, ref), 0.0, atol=1e-12)
    # Turning the marker about its own centre is a pure rotation: no translation, although
    # the marker sits hundreds of pixels from the image corner.
    a = math.radians(10.0)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    c = ref.mean(axis=1, keepdims=True)
    turned = (ref - c) @ rot.T + c + np.array([[[5.0, -3.0]], [[0.0, 0.0]]])
    pose = affine_pose(ref, turned)
    assert np.allclose(pose[6:], [0.0, 0.0, a, 0.0, 0.0, 0.0], atol=1e-9)
    # Camera 0 also moved 5 px right and 3 px up: its map carries the centroid there.
    m = lie.exp(pose[:6])
    assert np.allclose(pose[2:6], [a, 0.0, 0.0, 0.0], atol=1e-9)
    assert np.allclose(m[:2, 2], [5.0, -3.0], atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, (12,), elements=st.floats(-0.3, 0.3)),
    arrays(np.float64, (4,), elements=st.floats(-40.0, 40.0)),
)
def test_pose_points_inverts_affine_pose(small: np.ndarray, shift: np.ndarray) -> None:
    ref = np.stack([marker_at(320.0, 240.0), marker_at(200.0, 100.0, 0.7)])
    pose = small.copy()
    pose[[0, 1, 6, 7]] = shift
    pts = pose_points(ref, pose)
    assert np.allclose(affine_pose(ref, pts), pose, atol=1e-8)
    assert np.allclose(AffinePoseMeter(ref)(pts), pose, atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (3, 4, 2), elements=st.floats(-3.0, 3.0)))
def test_meter_equals_affine_pose_on_noisy_points(noise: np.ndarray) -> None:
    ref = np.stack([marker_at(320.0, 240.0), marker_at(100.0, 50.0), marker_at(0.0, 0.0, 1.3)])
    pts = ref + noise + [[[4.0, -2.0]]]
    assert np.allclose(AffinePoseMeter(ref)(pts), affine_pose(ref, pts), atol=1e-10)


def test_affine_pose_rejects_bad_input() -> None:
    ref = np.stack([TRAPEZOID])
    with pytest.raises(AffineError, match="same shape"):
        affine_pose(ref, np.stack([TRAPEZOID, TRAPEZOID]))
    with pytest.raises(AffineError, match="collinear"):
        affine_pose(np.array([[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]]), ref)
    with pytest.raises(AffineError, match="mirror"):
        affine_pose(ref, ref * [[-1.0, 1.0]])
    with pytest.raises(AffineError):
        AffinePoseMeter(ref)(np.full((1, 4, 2), np.nan))


# --- convergence and the gain bound -------------------------------------------------------


def test_stereo_servo_converges_below_a_tenth_of_a_pixel() -> None:
    residuals = []
    for seed in range(3):
        pl, ref, est = setup(rig.stereo(), seed=seed)
        target = pl.image_points(near_target(seed))
        run = rig.servo(pl, Controller(gain(0.2), est), rig.Q_HOME, ref, target, 150)
        assert not run.failed
        assert run.residual_px[0] > 5.0  # it had somewhere to go
        residuals.append(run.final_residual(30))
    assert max(residuals) < 0.1


def test_noise_free_servo_converges_exactly_with_either_error_form() -> None:
    pl, ref, est = setup(rig.stereo(), noise=0.0)
    target = pl.image_points(near_target(4))
    for error in ("vector", "group"):
        run = rig.servo(pl, Controller(gain(0.5, error=error), est), rig.Q_HOME, ref, target, 120)
        assert run.residual_px[-1] < 1e-3, error


def test_gain_at_two_over_h_is_refused_and_diverges_while_eighty_percent_converges() -> None:
    pl, ref, est = setup(rig.stereo())
    at_bound = ControlConfig(h=H, p=2.0 / H, max_joint_speed=(1e3,) * 6)
    with pytest.raises(UnstableGain) as info:
        Controller(at_bound, est)
    err = info.value
    assert err.code == "UNSTABLE_GAIN"
    assert err.details["loop_gain"] == pytest.approx(2.0)
    assert err.details["mode"] == "camera 0 tx"
    assert "(0, 2)" in err.message and "eq. 3.35" in err.message

    below = ControlConfig(h=H, p=0.8 * 2.0 / H, max_joint_speed=(1e3,) * 6)
    ctl = Controller(below, est)
    assert ctl.stability.margin == pytest.approx(0.4, abs=1e-9)  # Φ = I − 1.6·I

    # At 2/h the ideal loop is marginal (Φ = −I); any direction where the estimate
    # underrates the true J (eigenvalue of J⁺_W·J > 1) then grows. No run settles, and
    # most lose the marker. At 0.8·2/h every run settles.
    diverged = 0
    for seed in range(3):
        target = pl.image_points(near_target(seed))
        run = rig.servo(pl, Controller(at_bound, est, verify=False), rig.Q_HOME, ref, target, 300)
        assert run.failed or run.final_residual(50) > 1.0
        diverged += run.diverged()
        converging = rig.servo(pl, ctl, rig.Q_HOME, ref, target, 300)
        assert not converging.diverged()
        assert converging.final_residual(50) < 1.0
        assert converging.final_residual(50) < converging.residual_px[0] / 20
    assert diverged >= 2


def test_weighted_stereo_beats_unweighted_stereo() -> None:
    """DESIGN.md: without the noise weighting, stereo does worse than mono."""

    def accuracy(cams: list[rig.PinholeCamera], weighting: str, seed: int) -> tuple[float, float]:
        pl, ref, est = setup(cams, seed=seed, weighting=weighting)
        qt = near_target(seed)
        run = rig.servo(pl, Controller(gain(0.3), est), rig.Q_HOME, ref, pl.image_points(qt), 150)
        r_t, _ = rig.flange_pose(qt)
        pos, ang = [], []
        for q in run.q[-50:]:
            pos.append(np.linalg.norm(rig.marker_centre(q) - rig.marker_centre(qt)) * 1e3)
            r, _ = rig.flange_pose(q)
            cos = np.clip((np.trace(r_t.T @ r) - 1.0) / 2.0, -1.0, 1.0)
            ang.append(math.degrees(math.acos(cos)))
        return float(np.sqrt(np.mean(np.square(pos)))), float(np.sqrt(np.mean(np.square(ang))))

    seeds = range(7)
    weighted = np.median([accuracy(rig.stereo(), "noise", s) for s in seeds], axis=0)
    unweighted = np.median([accuracy(rig.stereo(), "none", s) for s in seeds], axis=0)
    mono = np.median([accuracy([rig.camera_at(22.5)], "noise", s) for s in seeds], axis=0)
    # Position (mm) and orientation (deg) at rest, medians over seeds.
    assert weighted[0] < 0.5 * unweighted[0]
    assert weighted[1] < 0.5 * unweighted[1]
    assert weighted[0] < 0.3  # sub-millimetre
    assert unweighted[1] > mono[1]  # unweighted stereo orients worse than one camera


# --- the law's parts ------------------------------------------------------------------------


def linear_estimate(k: int = 2, seed: int = 0) -> JacobianEstimate:
    rng = np.random.default_rng(seed)
    scale = np.tile([300.0, 300.0, 0.5, 0.5, 0.3, 0.3], k)
    j = rng.normal(size=(6 * k, 6)) * scale[:, None]
    return JacobianEstimate(jacobian=j, sigma=np.tile([0.05, 0.05, 2e-3, 2e-3, 2e-3, 2e-3], k))


def test_velocity_clamp_keeps_direction_and_stops_the_integral_winding_up() -> None:
    est = linear_estimate()
    vmax = (0.5, 0.5, 0.5, 1.0, 1.0, 1.0)
    cfg = ControlConfig(h=H, p=10.0, i=5.0, max_joint_speed=vmax)
    ctl = Controller(cfg, est)
    state = ctl.initial_state()
    far = est.jacobian @ np.full(6, 0.5)  # half a radian on every joint away
    dq, state2, info = ctl.step(state, np.zeros(12), far, far)
    assert info.saturated
    assert np.all(np.abs(dq) <= np.asarray(vmax) * H + 1e-12)
    unclamped = info.dq_feedback + info.dq_feedforward
    assert np.allclose(dq / np.linalg.norm(dq), unclamped / np.linalg.norm(unclamped))
    assert np.array_equal(state2.integral, state.integral)  # no windup while clamped
    # Unsaturated, the integral accumulates e·h.
    small = est.jacobian @ np.full(6, 1e-4)
    _, state3, info3 = ctl.step(ctl.initial_state(), np.zeros(12), small, small)
    assert not info3.saturated
    assert np.allclose(state3.integral, small * H)


def test_integral_limit_bounds_the_accumulated_error() -> None:
    est = linear_estimate(k=1)
    cfg = ControlConfig(h=H, p=1.0, i=1.0, integral_limit=0.001, max_joint_speed=(10.0,) * 6)
    ctl = Controller(cfg, est)
    state = ctl.initial_state()
    ref = est.jacobian @ np.full(6, 0.01)
    for _ in range(200):
        _, state, _ = ctl.step(state, np.zeros(6), ref, ref)
    assert np.all(np.abs(state.integral) <= 0.001 + 1e-15)


def test_integral_action_removes_the_lag_of_a_ramp_without_feed_forward() -> None:
    pl, ref, est = setup(rig.stereo(), noise=0.0)
    target = pl.image_points(near_target(2, spread_deg=10.0))
    a0 = affine_pose(ref, pl.image_points(rig.Q_HOME))
    traj = AffineTrajectory.line(a0, affine_pose(ref, target), 6.0, profile="ramp")

    def lag(cfg: ControlConfig) -> float:
        run = rig.servo(pl, Controller(cfg, est), rig.Q_HOME, ref, target, 250, ref_at=traj.sample)
        # Distance to the moving reference shortly before the ramp ends.
        q = run.q[240]
        return float(
            np.sqrt(
                np.mean(
                    np.sum(
                        (pl.image_points(q) - pose_points(ref, traj.sample(240 * H))) ** 2, axis=-1
                    )
                )
            )
        )

    p_only = lag(gain(0.1, feed_forward=False))
    with_i = lag(gain(0.1, feed_forward=False, i=0.5 / H))
    with_ff = lag(gain(0.1))
    assert with_i < 0.5 * p_only
    assert with_ff < 0.2 * p_only


def test_feed_forward_adds_up_to_the_reference_change_for_any_lookahead() -> None:
    est = linear_estimate()
    rng = np.random.default_rng(5)
    start, end = rng.normal(size=12) * 0.05, rng.normal(size=12) * 0.05
    traj = AffineTrajectory.line(start, end, 1.0)
    for lookahead in (0.0, 0.1, 0.35):
        ctl = Controller(
            ControlConfig(h=H, p=1.0, lookahead_s=lookahead, max_joint_speed=(100.0,) * 6), est
        )
        state = ctl.initial_state()
        total = np.zeros(6)
        for n in range(80):
            t = n * H
            _, state, info = ctl.step(
                state, traj.sample(t), traj.sample(t), traj.sample(ctl.feed_forward_time(t))
            )
            assert np.allclose(info.dq_feedback, 0.0)  # measured = reference
            total += info.dq_feedforward
        assert np.allclose(total, est.pinv @ (end - start), atol=1e-10)
        if lookahead == 0.0:
            first = ctl.step(ctl.initial_state(), start, traj.sample(0.0), traj.sample(H))[2]
            assert np.allclose(first.dq_feedforward, est.pinv @ (traj.sample(H) - start))


def test_gain_matrix_weights_the_modes_per_camera() -> None:
    est = linear_estimate()
    g = (1.0, 1.0, 0.2, 0.2, 0.2, 0.2)  # thesis §4.2.5
    ctl = Controller(ControlConfig(h=H, p=4.0, gain_matrix=g, max_joint_speed=VMAX), est)
    assert np.allclose(ctl.gains, np.tile(g, 2))
    e = np.zeros(12)
    e[2] = 0.01  # a rotation error in camera 0
    dq, _, _ = ctl.step(ctl.initial_state(), np.zeros(12), e, e)
    full = Controller(ControlConfig(h=H, p=4.0, max_joint_speed=VMAX), est)
    dq_full, _, _ = full.step(full.initial_state(), np.zeros(12), e, e)
    assert np.allclose(dq, 0.2 * dq_full)
    with pytest.raises(ConfigError) as info:
        Controller(ControlConfig(h=H, gain_matrix=(1.0,) * 18, max_joint_speed=VMAX), est)
    assert info.value.details["key"] == "control.gain_matrix"


# --- the stability check -----------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, (12,), elements=st.floats(0.05, 1.0)),
    st.floats(0.1, 1.9),
    st.integers(0, 1000),
)
def test_stability_eigenvalues_lie_in_the_gain_range(
    g: np.ndarray, hgp_max: float, seed: int
) -> None:
    est = linear_estimate(seed=seed)
    p = hgp_max / H
    cfg = ControlConfig(h=H, p=p, gain_matrix=tuple(g), max_joint_speed=VMAX)
    report = check_stability(cfg, est)
    loop = H * p * g
    assert np.allclose(report.loop_gains, loop)
    eig = report.eigenvalues
    assert np.allclose(eig.imag, 0.0, atol=1e-9)
    assert np.all(eig.real >= 1.0 - loop.max() - 1e-9)
    assert np.all(eig.real <= 1.0 - loop.min() + 1e-9)
    assert report.margin == pytest.approx(1.0 - float(np.abs(eig).max()))


def test_stability_check_refuses_bad_gains_with_the_mode_named() -> None:
    est = linear_estimate()
    g = [1.0] * 12
    g[9] = 30.0  # camera 1, dilation
    with pytest.raises(UnstableGain) as info:
        Controller(ControlConfig(h=H, p=4.0, gain_matrix=tuple(g), max_joint_speed=VMAX), est)
    assert info.value.details["mode"] == "camera 1 dilation"
    assert "camera 1 dilation" in info.value.message
    with pytest.raises(UnstableGain, match=r"outside \(0, 2\)"):
        Controller(ControlConfig(h=H, p=0.0, max_joint_speed=VMAX), est)
    with pytest.raises(UnstableGain, match="PID loop"):
        Controller(ControlConfig(h=H, p=4.0, i=20000.0, max_joint_speed=VMAX), est)
    ok = check_stability(ControlConfig(h=H, p=4.0, i=2.0, d=0.05, max_joint_speed=VMAX), est)
    assert ok.pid_spectral_radius is not None and ok.pid_spectral_radius < 1.0


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"h": 0.0}, "control.h"),
        ({"max_joint_speed": (1.0,) * 5}, "control.max_joint_speed"),
        ({"p": -1.0}, "control.gains.p"),
        ({"lookahead_s": -0.1}, "control.lookahead_s"),
        ({"error": "polar"}, "control.error"),
        ({"gain_matrix": (1.0,) * 5}, "control.gain_matrix"),
    ],
)
def test_malformed_config_names_the_key(kwargs: dict[str, object], key: str) -> None:
    base: dict[str, object] = {"h": H, "max_joint_speed": VMAX}
    base.update(kwargs)
    with pytest.raises(ConfigError) as info:
        ControlConfig(**base)  # type: ignore[arg-type]
    assert info.value.details["key"] == key


def test_step_rejects_malformed_vectors() -> None:
    ctl = Controller(gain(0.2), linear_estimate())
    s = ctl.initial_state()
    with pytest.raises(ConfigError) as info:
        ctl.step(s, np.zeros(6), np.zeros(12), np.zeros(12))
    assert info.value.details["key"] == "measured"
    with pytest.raises(ConfigError, match="NaN"):
        ctl.step(s, np.zeros(12), np.full(12, np.nan), np.zeros(12))


# --- online refinement ------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.5, 1.0))
def test_broyden_update_shrinks_the_secant_error_and_leaves_other_directions(
    seed: int, forgetting: float
) -> None:
    rng = np.random.default_rng(seed)
    j = rng.normal(size=(12, 6))
    a = rng.normal(size=(6, 6))
    cov = a @ a.T + 0.1 * np.eye(6)
    dq, da = rng.normal(size=6) * 0.05, rng.normal(size=12)
    j_new, cov_new = broyden_update(j, cov, dq, da, forgetting)
    before = da - j @ dq
    after = da - j_new @ dq
    shrink = forgetting / (forgetting + dq @ cov @ dq)
    assert np.allclose(after, shrink * before, atol=1e-9)
    # Directions P-orthogonal to dq are not touched.
    v = np.linalg.svd((cov @ dq)[None, :])[2][-1]
    assert np.allclose(j_new @ v, j @ v, atol=1e-9)
    assert np.allclose(cov_new, cov_new.T)
    assert np.all(np.linalg.eigvalsh(cov_new) > 0.0)


def test_broyden_is_off_by_default_and_switchable() -> None:
    est = linear_estimate()
    off = Controller(gain(0.2), est)
    assert off.initial_state().broyden is None
    on = Controller(gain(0.2, broyden=BroydenConfig(enabled=True)), est)
    # A state started with refinement off is picked up when it is switched on.
    _, state, info = on.step(off.initial_state(), np.zeros(12), np.zeros(12), np.zeros(12))
    assert info.broyden == "anchored" and state.broyden is not None
    _, state, info = on.step(state, np.zeros(12), np.zeros(12), np.zeros(12))
    assert info.broyden == "skipped"
    assert on.refined_estimate(state).jacobian.shape == (12, 6)


def test_broyden_rolls_back_updates_that_wreck_the_conditioning() -> None:
    pl, ref, est = setup(rig.stereo())
    cfg = gain(0.3, broyden=BroydenConfig(enabled=True, max_condition_ratio=1.0))
    target = pl.image_points(near_target(3, spread_deg=15.0))
    run = rig.servo(pl, Controller(cfg, est), rig.Q_HOME, ref, target, 200)
    b = run.state.broyden
    assert b is not None and b.rollbacks > 0
    assert "rolled_back" in {i.broyden for i in run.infos}
    w = est.weights[:, None]
    assert np.linalg.cond(b.jacobian * w) <= est.diagnostics.condition_number * (1 + 1e-9)


def test_broyden_keeps_converging_far_from_the_calibration_pose() -> None:
    """Thesis §5.4: a fixed J is only good near the calibration pose.

    At a brisk gain (h·G·P = 1.2) and targets 80° from the calibration pose in joint
    space, the fixed-J loop's true Φ = I − h·G·P·J⁺_W(q0)·J(q*) has spectral radius
    near or above 1: it does not blow up, but it hunts at pixels of error. The
    Broyden-refined J brings it back to the noise floor. Near the calibration pose
    the two are alike.
    """

    def final(seed: int, distance: float, broyden: bool) -> float:
        pl, ref, est = setup(rig.stereo(), seed=seed)
        qt = far_target(pl, seed, distance)
        target = pl.image_points(qt)
        a0 = affine_pose(ref, pl.image_points(rig.Q_HOME))
        traj = AffineTrajectory.line(a0, affine_pose(ref, target), 4.0)
        cfg = ControlConfig(
            h=H, p=1.2 / H, max_joint_speed=(1.5,) * 6, broyden=BroydenConfig(enabled=broyden)
        )
        run = rig.servo(pl, Controller(cfg, est), rig.Q_HOME, ref, target, 300, ref_at=traj.sample)
        return math.inf if run.failed else run.final_residual(20)

    seeds = range(6)
    fixed_far = np.median([final(s, 80.0, False) for s in seeds])
    broyden_far = np.median([final(s, 80.0, True) for s in seeds])
    broyden_near = np.median([final(s, 10.0, True) for s in seeds])
    assert broyden_far < 0.5
    assert fixed_far > 1.0
    assert broyden_far < 0.3 * fixed_far
    assert broyden_near < 0.3


def test_public_names() -> None:
    assert_public_names(
        control,
        {
            "AffinePoseMeter",
            "DotDistance",
            "BroydenConfig",
            "BroydenState",
            "ControlConfig",
            "ControlState",
            "Controller",
            "Gain",
            "GainDiagonal",
            "LookaheadS",
            "StabilityReport",
            "StepInfo",
            "affine_pose",
            "broyden_update",
            "check_stability",
            "pose_points",
            "rms_px",
            "unreachable_part",
        },
    )
    assert lie.MODE_NAMES[2] == "rotation"


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 10_000))
def test_unreachable_part_is_zero_along_the_jacobian_and_grows_off_it(seed: int) -> None:
    from cell.core.control import unreachable_part
    from cell.core.jacobian import weighted_pinv

    rng = np.random.default_rng(seed)
    k = 2
    j = rng.normal(size=(6 * k, 6)) * np.tile([5.0, 5.0, 0.05, 0.05, 0.05, 0.05], k)[:, None]
    w = rng.uniform(0.5, 2.0, 6 * k) / np.tile([1.0, 1.0, 0.01, 0.01, 0.01, 0.01], k)
    pinv = weighted_pinv(j, w)
    ref = np.stack(
        [np.array([[0, 0], [40, 0], [40, 30], [0, 30]], float) + 100 * c for c in range(k)]
    )
    start = rng.normal(scale=0.02, size=6 * k)
    along = start + j @ rng.normal(scale=0.2, size=6)  # a joint motion, to first order
    off, move = unreachable_part(ref, start, along, j, pinv)
    assert off < 1e-9 * max(1.0, move)
    # a pure shift of one camera's image: no joint motion of a 6-DOF arm makes only that
    shifted = along.copy()
    shifted[0] += 3.0
    off2, _ = unreachable_part(ref, start, shifted, j, pinv)
    assert off2 > 0.1


@settings(max_examples=100, deadline=None)
@given(
    pose=st.lists(st.floats(-0.3, 0.3), min_size=12, max_size=12),  # per-mode scale below
    noise=st.lists(st.floats(-3.0, 3.0), min_size=16, max_size=16),
)
def test_dot_distance_is_the_rms_distance_from_the_poses_dots(
    pose: list[float], noise: list[float]
) -> None:
    from cell.core.control import DotDistance, rms_px

    ref = np.stack(
        [TRAPEZOID + np.array([300.0, 220.0]), 0.9 * TRAPEZOID + np.array([340.0, 240.0])]
    )
    a = np.asarray(pose) * np.tile([100.0, 100.0, 1.0, 1.0, 1.0, 1.0], 2)
    pts = pose_points(ref, a) + np.asarray(noise).reshape(2, 4, 2)
    want = rms_px(pts - pose_points(ref, a))
    assert DotDistance(ref)(pts, a) == pytest.approx(want, rel=1e-9, abs=1e-9)
