"""Properties of the GA(2) core (thesis §3.1.3–3.3)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.linalg
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cell.core import lie
from cell.core.lie import AffineError
from tests.public_names import assert_public_names

finite = st.floats(min_value=-1.5, max_value=1.5, allow_nan=False, allow_infinity=False)
pixels = st.floats(min_value=-300.0, max_value=300.0, allow_nan=False, allow_infinity=False)


@st.composite
def algebra(draw: st.DrawFn) -> np.ndarray:
    """Algebra vectors inside the principal domain (imaginary eigenvalue parts below π)."""
    t = [draw(pixels), draw(pixels)]
    rest = [draw(finite) for _ in range(4)]
    v = np.array(t + rest)
    r, h, g = v[2], v[4], v[5]
    delta = h * h + g * g - r * r
    assume(delta > -((0.95 * math.pi) ** 2))
    return v


def close(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    scale = max(1.0, float(np.abs(b).max()))
    return float(np.abs(a - b).max()) <= tol * scale


def test_generators_match_thesis_order() -> None:
    g = lie.GENERATORS
    assert g.shape == (6, 3, 3)
    # Derivatives at α = 0 of the one-parameter maps M1..M6 of eq. 3.1.
    eps = 1e-7
    c, s = math.cos(eps), math.sin(eps)
    ch, sh = math.cosh(eps), math.sinh(eps)
    e, ei = math.exp(eps), math.exp(-eps)
    maps = [
        np.array([[1, 0, eps], [0, 1, 0], [0, 0, 1]]),
        np.array([[1, 0, 0], [0, 1, eps], [0, 0, 1]]),
        np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
        np.array([[e, 0, 0], [0, e, 0], [0, 0, 1]]),
        np.array([[e, 0, 0], [0, ei, 0], [0, 0, 1]]),
        np.array([[ch, sh, 0], [sh, ch, 0], [0, 0, 1]]),
    ]
    for gi, mi in zip(g, maps, strict=True):
        assert np.allclose((mi - np.eye(3)) / eps, gi, atol=1e-6)
    assert not g.flags.writeable


@given(algebra())
def test_hat_vee_roundtrip(v: np.ndarray) -> None:
    assert np.allclose(lie.vee(lie.hat(v)), v, atol=1e-12)
    assert np.allclose(lie.hat(v), np.tensordot(v, lie.GENERATORS, axes=1), atol=1e-12)


@given(algebra())
def test_exp_matches_scipy(v: np.ndarray) -> None:
    assert close(lie.exp(v), scipy.linalg.expm(lie.hat(v)))


@given(algebra())
def test_log_inverts_exp_in_principal_domain(v: np.ndarray) -> None:
    assert close(lie.log(lie.exp(v)), v)


@settings(max_examples=60)
@given(algebra())
def test_log_matches_scipy(v: np.ndarray) -> None:
    a = lie.exp(v)
    with warnings.catch_warnings():
        # scipy notes "logm result may be inaccurate" at errors of about 1e-13.
        warnings.simplefilter("ignore", RuntimeWarning)
        reference = scipy.linalg.logm(a)
    assert close(lie.hat(lie.log(a)), np.real(reference))


@pytest.mark.parametrize("scale", [1e-9, 1e-5, 1e-3, 0.05, 0.5])
def test_exp_log_near_series_switch(scale: float) -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        v = rng.normal(size=6) * scale
        assert close(lie.exp(v), scipy.linalg.expm(lie.hat(v)), 1e-12)
        assert close(lie.log(lie.exp(v)), v, 1e-10)


@st.composite
def near_switch(draw: st.DrawFn) -> np.ndarray:
    """Algebra vectors whose δ = shear² + shear45² − rotation² lies around the closed
    forms' series switch (|δ| = 1e-4), with dilations up to and past |s| = 1."""
    t = [draw(pixels), draw(pixels)]
    size = draw(st.floats(min_value=1e-4, max_value=3e-2))
    r, h, g = (size * draw(st.floats(min_value=-1.0, max_value=1.0)) for _ in range(3))
    s = draw(st.sampled_from([0.0, 1e-4, -0.02, 0.2, -0.6, 0.999, 1.3]))
    return np.array([*t, r, s, h, g])


@settings(max_examples=100, deadline=None)
@given(st.one_of(algebra(), near_switch()))
def test_closed_form_exp_and_log_agree_with_scipy(v: np.ndarray) -> None:
    # exp_parts/log_parts are the hot path's forms of exp/log: the same closed forms on
    # plain floats, checked here against scipy's general expm and logm.
    a = np.vstack([np.reshape(lie.exp_parts(*v.tolist()), (2, 3)), [0.0, 0.0, 1.0]])
    assert close(a, scipy.linalg.expm(lie.hat(v)), 1e-12)
    (a00, a01, t0), (a10, a11, t1) = a[:2].tolist()
    back = np.array(lie.log_parts(a00, a01, a10, a11, t0, t1))
    assert close(back, v, 1e-10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        reference = np.real(scipy.linalg.logm(a))
    assert close(lie.hat(back), reference)


def test_pure_modes_are_the_thesis_maps() -> None:
    a = 0.3
    assert np.allclose(
        lie.exp([0, 0, a, 0, 0, 0])[:2, :2],
        [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]],
    )
    assert np.allclose(lie.exp([0, 0, 0, a, 0, 0])[:2, :2], math.exp(a) * np.eye(2))
    assert np.allclose(lie.exp([0, 0, 0, 0, a, 0])[:2, :2], np.diag([math.exp(a), math.exp(-a)]))
    assert np.allclose(lie.exp([5, -3, 0, 0, 0, 0])[:2, 2], [5, -3])


@given(algebra(), algebra(), algebra())
def test_compose_is_associative(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    x, y, z = lie.exp(a), lie.exp(b), lie.exp(c)
    left = lie.compose(lie.compose(x, y), z)
    right = lie.compose(x, lie.compose(y, z))
    assert np.allclose(left, right, rtol=1e-9, atol=1e-6)


@given(algebra())
def test_inverse_composes_to_identity(v: np.ndarray) -> None:
    a = lie.exp(v)
    assert np.allclose(lie.compose(a, lie.inverse(a)), np.eye(3), atol=1e-9)
    assert np.allclose(lie.compose(lie.inverse(a), a), np.eye(3), atol=1e-9)


@given(algebra(), algebra())
def test_between_carries_a_onto_b(u: np.ndarray, w: np.ndarray) -> None:
    a, b = lie.exp(u * 0.5), lie.exp(w * 0.5)
    try:
        e = lie.between(a, b)
    except AffineError:
        return  # b·a⁻¹ may leave the principal domain; that is reported, not wrong.
    assert np.allclose(lie.compose(lie.exp(e), a), b, rtol=1e-8, atol=1e-6)


@given(algebra(), algebra(), st.floats(min_value=0.0, max_value=1.0))
def test_interpolate_is_a_geodesic(u: np.ndarray, w: np.ndarray, s: float) -> None:
    a, b = lie.exp(u * 0.3), lie.exp(w * 0.3)
    assert np.allclose(lie.interpolate(a, b, 0.0), a, atol=1e-8)
    assert np.allclose(lie.interpolate(a, b, 1.0), b, rtol=1e-8, atol=1e-6)
    # Constant speed along one direction: the error from a grows linearly in s.
    mid = lie.interpolate(a, b, s)
    assert np.allclose(lie.between(a, mid), s * lie.between(a, b), rtol=1e-7, atol=1e-7)


def _marker_points(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-80.0, 80.0, size=(n, 2)) + rng.uniform(100, 500, size=2)


@given(algebra(), st.integers(min_value=3, max_value=12), st.integers(0, 2**32 - 1))
def test_fit_recovers_noise_free_map(v: np.ndarray, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    src = _marker_points(rng, n)
    assume(np.linalg.svd(src - src.mean(0), compute_uv=False)[-1] > 5.0)
    a = lie.exp(v)
    dst = src @ a[:2, :2].T + a[:2, 2]
    result = lie.fit(src, dst)
    assert np.allclose(result.matrix, a, rtol=1e-9, atol=1e-7)
    assert result.rms_px < 1e-8


def test_fit_with_noise_is_within_bound() -> None:
    # σ = 0.5 px on 4 points: least squares with 3 parameters per axis puts on average
    # 3/4 of the noise variance onto the fitted points, so their RMS error from the truth
    # is σ·sqrt(3/4) ≈ 0.43 px, and no single one strays beyond 5σ = 2.5 px.
    rng = np.random.default_rng(3)
    src = np.array([[-60.0, -30.0], [60.0, -30.0], [40.0, 30.0], [-40.0, 30.0]]) + 320
    worst = 0.0
    rms = []
    err_sq = []
    for _ in range(500):
        a = lie.exp(np.concatenate([rng.normal(size=2) * 30, rng.normal(size=4) * 0.2]))
        dst = src @ a[:2, :2].T + a[:2, 2] + rng.normal(scale=0.5, size=src.shape)
        res = lie.fit(src, dst)
        predicted = src @ res.matrix[:2, :2].T + res.matrix[:2, 2]
        truth = src @ a[:2, :2].T + a[:2, 2]
        worst = max(worst, float(np.abs(predicted - truth).max()))
        err_sq.append(float(np.mean(np.square(predicted - truth))))
        rms.append(res.rms_px)
    assert worst < 2.5
    assert abs(math.sqrt(float(np.mean(err_sq))) - 0.5 * math.sqrt(0.75)) < 0.03
    # rms² sums both coordinates per point: E[rms²] = σ²·(2N − 6)/N for 6 parameters
    # fitted to 2N = 8 numbers, i.e. 0.125 px².
    assert abs(float(np.mean(np.square(rms))) - 0.25 * 2 / 4) < 0.015


# --- every documented error --------------------------------------------------------------


@pytest.mark.parametrize(
    ("matrix", "phrase"),
    [
        ([[1, 0, 0], [0, 1, 0], [0.1, 0, 1]], "last row must be"),
        ([[1, 2, 0], [2, 4, 0], [0, 0, 1]], "singular"),
        ([[0, 0, 5], [0, 0, 1], [0, 0, 1]], "singular"),
        ([[-1, 0, 0], [0, 1, 0], [0, 0, 1]], "reverses orientation"),
        ([[-1, 0, 0], [0, -1, 0], [0, 0, 1]], "180 degrees"),
        ([[-2, 0, 0], [0, -0.5, 0], [0, 0, 1]], "negative eigenvalue"),
        ([[np.nan, 0, 0], [0, 1, 0], [0, 0, 1]], "NaN"),
        (np.eye(2), "3x3"),
    ],
)
def test_log_errors(matrix: object, phrase: str) -> None:
    with pytest.raises(AffineError, match=phrase):
        lie.log(matrix)  # type: ignore[arg-type]


def test_affine_error_is_value_error() -> None:
    assert issubclass(AffineError, ValueError)


@pytest.mark.parametrize(
    ("src", "dst", "phrase"),
    [
        ([[0, 0], [1, 0]], [[0, 0], [1, 0]], "at least 3"),
        ([[0, 0], [1, 0], [2, 0]], [[0, 0], [1, 0], [2, 1]], "collinear"),
        ([[0, 0], [100, 0], [200, 0.001]], [[0, 0], [1, 0], [2, 1]], "collinear"),
        ([[0, 0], [0, 0], [0, 0]], [[0, 0], [1, 0], [2, 1]], "collinear"),
        ([[0, 0], [1, 0], [0, np.inf]], [[0, 0], [1, 0], [0, 1]], "NaN or infinite"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 0], [1, np.nan], [0, 1]], "NaN or infinite"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 0], [1, 0]], "same shape"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "N×2"),
    ],
)
def test_fit_errors(src: object, dst: object, phrase: str) -> None:
    with pytest.raises(AffineError, match=phrase):
        lie.fit(src, dst)  # type: ignore[arg-type]


def test_other_errors() -> None:
    with pytest.raises(AffineError, match="6 coordinates"):
        lie.exp([1, 2, 3])
    with pytest.raises(AffineError, match="singular"):
        lie.inverse([[1, 1, 0], [1, 1, 0], [0, 0, 1]])
    with pytest.raises(AffineError, match=r"\[0, 1\]"):
        lie.interpolate(np.eye(3), np.eye(3), 1.5)
    with pytest.raises(AffineError, match="last row of zeros"):
        lie.vee(np.eye(3))
    with pytest.raises(AffineError, match="6 coordinates per camera"):
        lie.stack_exp(np.zeros(7))
    with pytest.raises(AffineError, match="camera counts differ"):
        lie.stack_between(np.stack([np.eye(3)] * 2), np.stack([np.eye(3)] * 3))


# --- k cameras ---------------------------------------------------------------------------


@given(st.lists(algebra(), min_size=1, max_size=3))
def test_stacked_versions_work_camera_by_camera(vs: list[np.ndarray]) -> None:
    v = np.concatenate(vs)
    mats = lie.stack_exp(v)
    assert mats.shape == (len(vs), 3, 3)
    for i, vi in enumerate(vs):
        assert np.allclose(mats[i], lie.exp(vi))
    assert close(lie.stack_log(mats), v)
    ident = np.stack([np.eye(3)] * len(vs))
    assert np.allclose(lie.stack_compose(mats, lie.stack_inverse(mats)), ident, atol=1e-9)
    assert close(lie.stack_between(ident, mats), v, 1e-8)
    assert np.allclose(lie.stack_interpolate(ident, mats, 0.0), ident)


def test_stack_fit() -> None:
    src = np.array([[0.0, 0.0], [100.0, 0.0], [90.0, 70.0], [10.0, 60.0]])
    a = lie.exp([1, 2, 0.1, 0.05, 0.0, 0.02])
    dst = src @ a[:2, :2].T + a[:2, 2]
    fits = lie.stack_fit([src, src], [dst, src])
    assert np.allclose(fits[0].matrix, a) and np.allclose(fits[1].matrix, np.eye(3))
    with pytest.raises(AffineError, match="2 cameras but 1"):
        lie.stack_fit([src, src], [dst])


def test_public_names_are_locked() -> None:
    assert_public_names(
        lie,
        {
            "GENERATORS",
            "MODE_NAMES",
            "AffineError",
            "AffineFit",
            "between",
            "compose",
            "exp",
            "exp_parts",
            "fit",
            "hat",
            "interpolate",
            "inverse",
            "log",
            "log_parts",
            "stack_between",
            "stack_compose",
            "stack_exp",
            "stack_fit",
            "stack_interpolate",
            "stack_inverse",
            "stack_log",
            "vee",
        },
    )
