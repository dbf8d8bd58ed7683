"""Test-movement calibration, weighting and diagnostics (thesis §3.4), on the synthetic plant."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cell.core import jacobian as jac
from cell.core.control import affine_pose
from cell.core.errors import ConfigError, JacobianIllConditioned, LimitViolation
from cell.core.jacobian import CalibrationPlan, JacobianEstimate, estimate_jacobian, weighted_pinv
from tests.cell.core import plant as rig


def calibrated(
    cams: list[rig.PinholeCamera],
    seed: int = 0,
    noise: float = 0.1,
    plan: CalibrationPlan | None = None,
) -> tuple[rig.Plant, np.ndarray, JacobianEstimate]:
    pl = rig.Plant(cams, noise_px=noise, seed=seed)
    ref = pl.observe(rig.Q_HOME)
    return pl, ref, rig.calibrate(pl, plan or CalibrationPlan(), rig.Q_HOME, ref)


# --- the plan ----------------------------------------------------------------------------


def test_default_plan_is_central_three_degrees_with_returns_to_start() -> None:
    plan = CalibrationPlan()
    moves = plan.movements()
    assert moves.shape == (12, 6)
    assert np.allclose(moves[0::2], np.radians(3.0) * np.eye(6))
    assert np.allclose(moves[1::2], -np.radians(3.0) * np.eye(6))
    stops = plan.stops(rig.Q_HOME, rig.LOWER, rig.UPPER)
    assert len(stops) == 1 + 2 * 12
    # Start pose first, then every test stop is followed by a return to the start pose.
    assert stops[0].movement is None and stops[0].frames == plan.start_frames
    for i in range(1, len(stops), 2):
        assert stops[i].movement == (i - 1) // 2
        assert np.allclose(stops[i].q, rig.Q_HOME + moves[stops[i].movement])
        assert stops[i].frames == plan.frames
        assert stops[i + 1].movement is None and np.allclose(stops[i + 1].q, rig.Q_HOME)


def test_one_sided_and_direction_plans() -> None:
    one = CalibrationPlan(central=False, steps_deg=(1, 2, 3, 4, 5, 6))
    assert np.allclose(one.movements(), np.diag(np.radians([1, 2, 3, 4, 5, 6])))
    rng = np.random.default_rng(1)
    dirs = tuple(map(tuple, rng.normal(size=(7, 6)) * 2.0))
    plan = CalibrationPlan(directions=dirs)
    assert plan.movements().shape == (14, 6)
    assert np.allclose(plan.movements()[0], np.radians(dirs[0]))


def test_plan_that_leaves_the_joint_limits_is_refused_naming_the_joint() -> None:
    q0 = rig.Q_HOME.copy()
    q0[2] = rig.UPPER[2] - math.radians(1.0)  # J3 one degree below its upper limit
    with pytest.raises(LimitViolation) as info:
        CalibrationPlan().stops(q0, rig.LOWER, rig.UPPER)
    err = info.value
    assert err.code == "LIMIT_VIOLATION"
    assert err.details["joint"] == "J3" and err.details["limit"] == "upper"
    assert "J3" in err.message and "upper limit" in err.message
    # A smaller step fits.
    CalibrationPlan.with_step(0.5).stops(q0, rig.LOWER, rig.UPPER)
    # A start pose outside the limits is refused too.
    bad = rig.Q_HOME.copy()
    bad[0] = rig.LOWER[0] - 0.01
    with pytest.raises(LimitViolation, match="J1"):
        CalibrationPlan().stops(bad, rig.LOWER, rig.UPPER)


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"steps_deg": (3, 3, 3, 0, 3, 3)}, "calibration.steps_deg"),
        ({"steps_deg": (3, 3, 3)}, "calibration.steps_deg"),
        ({"directions": ((1, 0, 0, 0, 0, 0),) * 6}, "calibration.directions"),
        ({"frames": 0}, "calibration.frames"),
    ],
)
def test_malformed_plans_name_the_key(kwargs: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        CalibrationPlan(**kwargs)  # type: ignore[arg-type]
    assert info.value.details["key"] == key


# --- the estimate ------------------------------------------------------------------------


def test_estimate_matches_the_plants_jacobian() -> None:
    pl, ref, est = calibrated(rig.stereo())
    truth = rig.true_jacobian(pl, rig.Q_HOME, ref)
    rel = np.linalg.norm(est.jacobian - truth) / np.linalg.norm(truth)
    assert rel < 0.01
    assert est.jacobian.shape == (12, 6) and est.cameras == 2
    assert est.movements == 12
    assert np.allclose(est.q0, rig.Q_HOME)


def test_central_differences_beat_one_sided_steps() -> None:
    # Noise-free, so only the truncation error of the finite differences is left.
    cams = [rig.camera_at(22.5)]
    errors = {}
    for central in (True, False):
        plan = CalibrationPlan.with_step(5.0, central=central)
        pl, ref, est = calibrated(cams, noise=0.0, plan=plan)
        truth = rig.true_jacobian(pl, rig.Q_HOME, ref)
        errors[central] = np.linalg.norm(est.jacobian - truth) / np.linalg.norm(truth)
    assert errors[True] < 0.1 * errors[False]


def test_noise_sigma_matches_the_spread_of_still_frames() -> None:
    pl, ref, est = calibrated(rig.stereo(), noise=0.2)
    still = np.stack([affine_pose(ref, pl.observe(rig.Q_HOME)) for _ in range(400)])
    empirical = still.std(axis=0)
    assert np.allclose(est.sigma, empirical, rtol=0.25)
    # Translations are in pixels, the other modes dimensionless: very different noise.
    assert est.sigma[0] > 10 * est.sigma[2]


def test_noise_free_frames_hit_the_sigma_floor() -> None:
    _, _, est = calibrated([rig.camera_at(22.5)], noise=0.0)
    assert np.allclose(est.sigma, jac.SIGMA_FLOOR)
    assert np.isfinite(est.pinv).all()


def test_reached_joint_positions_replace_the_planned_steps() -> None:
    pl = rig.Plant(rig.stereo(), noise_px=0.0)
    ref = pl.observe(rig.Q_HOME)
    plan = CalibrationPlan()
    stops = plan.stops(rig.Q_HOME, rig.LOWER, rig.UPPER)
    # The robot undershoots every test stop by 10 %; the joint readings say so.
    reached = [s.q if s.movement is None else rig.Q_HOME + 0.9 * s.dq for s in stops]
    samples = [
        np.stack([affine_pose(ref, pl.observe(q)) for _ in range(s.frames)])
        for s, q in zip(stops, reached, strict=True)
    ]
    truth = rig.true_jacobian(pl, rig.Q_HOME, ref)
    planned = jac.estimate_from_stops(stops, samples)
    measured = jac.estimate_from_stops(stops, samples, reached)
    err = lambda e: np.linalg.norm(e.jacobian - truth) / np.linalg.norm(truth)  # noqa: E731
    assert err(measured) < 0.01 < err(planned)


def test_movements_that_do_not_span_the_joints_are_refused() -> None:
    dq = np.radians(3.0) * np.eye(6)
    dq[5] = dq[4]
    with pytest.raises(JacobianIllConditioned):
        estimate_jacobian(dq, np.ones((6, 12)), sigma=np.ones(12))


def test_mismatched_samples_are_refused() -> None:
    stops = CalibrationPlan().stops(rig.Q_HOME, rig.LOWER, rig.UPPER)
    with pytest.raises(ConfigError, match="stops"):
        jac.estimate_from_stops(stops, [np.zeros((5, 12))] * 3)
    with pytest.raises(ConfigError) as info:
        estimate_jacobian(np.eye(6), np.ones((5, 12)), sigma=np.ones(12))
    assert info.value.details["key"] == "da"
    with pytest.raises(ConfigError, match="still"):
        estimate_jacobian(np.eye(6), np.ones((6, 12)), [np.zeros((1, 12))])


# --- the weighted pseudo-inverse -----------------------------------------------------------


@st.composite
def weighted_systems(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    """A 6k×6 Jacobian whose rows differ in scale by up to 10⁴ (like px vs dimensionless
    modes), with positive weights spanning up to 10⁴."""
    k = draw(st.integers(min_value=1, max_value=3))
    row_scale = draw(arrays(np.float64, (6 * k,), elements=st.floats(-2.0, 2.0)))
    log_w = draw(arrays(np.float64, (6 * k,), elements=st.floats(-2.0, 2.0)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    j = rng.normal(size=(6 * k, 6)) * 10.0 ** row_scale[:, None]
    return j, 10.0**log_w


@settings(max_examples=80, deadline=None)
@given(weighted_systems())
def test_weighted_pinv_identities(system: tuple[np.ndarray, np.ndarray]) -> None:
    j, w = system
    b = j * w[:, None]
    sv = np.linalg.svd(b, compute_uv=False)
    # The identities below are for full column rank: (near) rank-deficient draws are
    # discarded, and hypothesis fails the test if too many are.
    assume(sv[0] > 0.0 and sv[-1] >= 1e-6 * sv[0])
    jp = weighted_pinv(j, w)
    tol = 1e-7 * np.linalg.cond(b)
    assert np.allclose(jp @ j, np.eye(6), atol=tol)  # a left inverse
    assert np.allclose(j @ jp @ j, j, atol=tol * np.abs(j).max())
    assert np.allclose(jp @ j @ jp, jp, atol=tol * np.abs(jp).max())
    # W·J·J⁺_W·W⁻¹ is the orthogonal projector onto the range of W·J.
    proj = (w[:, None] * (j @ jp)) / w[None, :]
    assert np.allclose(proj, proj.T, atol=tol)
    assert np.allclose(proj @ proj, proj, atol=tol)


@settings(max_examples=50, deadline=None)
@given(weighted_systems(), st.integers(0, 2**32 - 1))
def test_weighted_pinv_minimises_the_weighted_residual(
    system: tuple[np.ndarray, np.ndarray], seed: int
) -> None:
    j, w = system
    assume(np.linalg.matrix_rank(j * w[:, None]) == 6)
    rng = np.random.default_rng(seed)
    target = rng.normal(size=j.shape[0]) * 10.0
    x = weighted_pinv(j, w) @ target
    best = np.linalg.norm(w * (j @ x - target))
    for _ in range(5):
        y = x + rng.normal(size=6) * 1e-3
        assert best <= np.linalg.norm(w * (j @ y - target)) + 1e-9 * max(1.0, best)


def test_unweighted_is_the_plain_pseudo_inverse_and_damping_shrinks() -> None:
    rng = np.random.default_rng(3)
    j = rng.normal(size=(12, 6))
    assert np.allclose(weighted_pinv(j, np.ones(12)), np.linalg.pinv(j))
    w = rng.uniform(0.5, 2.0, size=12)
    plain = weighted_pinv(j, w)
    assert np.allclose(weighted_pinv(j, w, 1e-9), plain, atol=1e-8)
    damped = weighted_pinv(j, w, 1.0)
    assert np.linalg.norm(damped, 2) < np.linalg.norm(plain, 2)
    est = JacobianEstimate(jacobian=j, sigma=1.0 / w, damping=1.0)
    assert np.allclose(est.pinv, damped)
    assert np.allclose(est.with_options(weighting="none", damping=0.0).pinv, np.linalg.pinv(j))


# --- diagnostics -----------------------------------------------------------------------------


def test_well_placed_cameras_raise_no_warnings_and_stereo_conditions_better() -> None:
    _, _, mono = calibrated([rig.camera_at(22.5)])
    _, _, two = calibrated(rig.stereo(45.0))
    assert mono.diagnostics.warnings == ()
    assert two.diagnostics.warnings == ()
    assert mono.diagnostics.rank == 6 and two.diagnostics.rank == 6
    assert two.diagnostics.condition_number < 0.6 * mono.diagnostics.condition_number
    # Every joint is resolved better with two cameras.
    assert np.all(two.diagnostics.joint_resolution_rad < mono.diagnostics.joint_resolution_rad)


def test_face_on_camera_is_reported_before_any_move_and_really_servos_badly() -> None:
    from cell.core.control import ControlConfig, Controller

    pl, ref, est = calibrated([rig.camera_at(3.0)])
    diag = est.diagnostics
    assert "CAMERA_FACING_MARKER" in diag.warning_codes
    assert {"RANK_DEFICIENT", "ILL_CONDITIONED"} & set(diag.warning_codes)
    assert diag.condition_number > jac.CONDITION_MAX
    facing = next(w for w in diag.warnings if w.code == "CAMERA_FACING_MARKER")
    assert facing.details["camera"] == 0
    assert "face-on" in facing.message
    # The warning is earned: servoing with this camera loses the marker or ends far off,
    # while 22.5° off the normal servos to within a few millimetres (thesis §4.2.2).
    cfg = ControlConfig(h=0.02, p=15.0, max_joint_speed=(2.0,) * 6)
    outcome = {}
    for angle in (3.0, 22.5):
        errs = []
        for seed in range(5):
            pl, ref, est = calibrated([rig.camera_at(angle)], seed=seed)
            qt = rig.Q_HOME + np.radians(np.random.default_rng(100 + seed).uniform(-6, 6, 6))
            run = rig.servo(
                pl, Controller(cfg, est, verify=False), rig.Q_HOME, ref, pl.image_points(qt), 150
            )
            miss = np.linalg.norm(rig.marker_centre(run.q[-1]) - rig.marker_centre(qt)) * 1e3
            errs.append(math.inf if run.failed else miss)
        outcome[angle] = float(np.median(errs))
    assert outcome[22.5] < 5.0
    assert outcome[3.0] > 5 * outcome[22.5]


def test_cameras_looking_the_same_way_are_reported() -> None:
    _, _, est = calibrated([rig.camera_at(20.0), rig.camera_at(25.0)])
    codes = est.diagnostics.warning_codes
    assert "CAMERAS_PARALLEL" in codes
    angle = est.diagnostics.stereo_angle_deg[(0, 1)]
    assert angle < jac.STEREO_ANGLE_MIN_DEG
    _, _, good = calibrated(rig.stereo(45.0))
    assert good.diagnostics.stereo_angle_deg[(0, 1)] > 3 * angle


def test_weakly_excited_joint_is_reported() -> None:
    plan = CalibrationPlan(steps_deg=(3, 3, 3, 3, 3, 0.01))
    _, _, est = calibrated([rig.camera_at(22.5)], plan=plan)
    weak = [w for w in est.diagnostics.warnings if w.code == "JOINT_WEAKLY_OBSERVED"]
    assert [w.details["joint"] for w in weak] == ["J6"]


def test_tilt_sensitivity_grows_with_the_viewing_angle() -> None:
    values = [
        calibrated([rig.camera_at(a)], noise=0.0)[2].diagnostics.tilt_sensitivity[0]
        for a in (0.0, 5.0, 11.0, 22.5, 45.0)
    ]
    assert values == sorted(values)
    assert values[0] < 0.05 < values[2] < jac.TILT_SENSITIVITY_MIN < values[3]


def test_a_camera_11_degrees_off_the_marker_normal_is_reported() -> None:
    # Thesis §4.2.2: 11° went unstable where 22.5° servoed well.
    assert "CAMERA_FACING_MARKER" in calibrated([rig.camera_at(11.0)])[2].diagnostics.warning_codes
    assert (
        "CAMERA_FACING_MARKER" not in calibrated([rig.camera_at(22.5)])[2].diagnostics.warning_codes
    )


# --- persistence ------------------------------------------------------------------------------


def test_estimate_round_trips_through_json() -> None:
    _, _, est = calibrated(rig.stereo())
    text = json.dumps(est.to_dict())
    back = JacobianEstimate.from_dict(json.loads(text))
    assert np.array_equal(back.jacobian, est.jacobian)
    assert np.array_equal(back.sigma, est.sigma)
    assert np.allclose(back.pinv, est.pinv)
    assert back.weighting == est.weighting and back.movements == est.movements
    assert back.excitation is not None and np.allclose(back.excitation, est.excitation)
    assert back.diagnostics.to_dict() == est.diagnostics.to_dict()
    data = json.loads(text)
    assert data["diagnostics"]["condition_number"] == pytest.approx(
        est.diagnostics.condition_number
    )
    assert len(data["diagnostics"]["singular_values"]) == 6


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda d: d.pop("jacobian"), "jacobian"),
        (lambda d: d.update(version=99), "version"),
        (lambda d: d.update(sigma=[1.0, 2.0]), "sigma"),
        (lambda d: d.update(jacobian=[[1.0] * 5] * 12), "jacobian"),
        (lambda d: d.update(weighting="magic"), "weighting"),
        (lambda d: d.update(q0=[0.0, "x"]), "q0"),
    ],
)
def test_malformed_stored_estimates_name_the_key(mutate: object, key: str) -> None:
    est = JacobianEstimate(jacobian=np.ones((12, 6)) + np.eye(12, 6), sigma=np.ones(12))
    data = est.to_dict()
    mutate(data)  # type: ignore[operator]
    with pytest.raises(ConfigError) as info:
        JacobianEstimate.from_dict(data)
    assert info.value.details["key"] == key
