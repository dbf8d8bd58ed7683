"""The per-camera filter after the tracker (thesis §3.7.7) and the α bound (eq. 3.39)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.core import lie
from cell.core.errors import ConfigError
from cell.core.types import MarkerDetection
from cell.vision.filter import FilterConfig, MarkerFilter, alpha_lower_bound
from cell.vision.marker import MARKER_DOTS_MM

REF = np.array([[280.0, 220.0], [360.0, 220.0], [345.0, 262.0], [295.0, 262.0]])


def _det(points: np.ndarray) -> MarkerDetection:
    return MarkerDetection(
        points=np.asarray(points, float), blob_areas=np.full(4, 30.0), polygon_fit_px=0.5
    )


def _moved(a: list[float]) -> np.ndarray:
    """The reference points under the affine map exp(a)."""
    m = lie.exp(a)
    return np.asarray(REF @ m[:2, :2].T + m[:2, 2])


def test_alpha_one_passes_detections_through() -> None:
    f = MarkerFilter()
    for k in range(5):
        out = f.update(_det(REF + k))
        assert out is not None and np.allclose(out.points, REF + k)
        assert f.status == "accepted"
    assert f.rejections == 0


@settings(max_examples=60, deadline=None)
@given(
    alpha=st.floats(0.05, 1.0),
    start=st.floats(-5.0, 5.0),
    target=st.floats(-5.0, 5.0),
    n=st.integers(1, 30),
)
def test_exponential_averaging_converges_geometrically(
    alpha: float, start: float, target: float, n: int
) -> None:
    # F ← F + α(F_new − F): after n equal inputs the distance shrinks by (1 − α)^n.
    f = MarkerFilter(FilterConfig(alpha=alpha, max_jump_px=100.0))
    f.update(_det(REF + start))
    out = None
    for _ in range(n):
        out = f.update(_det(REF + target))
    assert out is not None
    expected = target + (start - target) * (1.0 - alpha) ** n
    assert np.allclose(out.points, REF + expected, atol=1e-9)


def test_a_jump_is_rejected_the_last_value_held_and_counted() -> None:
    f = MarkerFilter(FilterConfig(max_jump_px=10.0))
    first = f.update(_det(REF))
    jumped = REF.copy()
    jumped[2] += [15.0, 0.0]
    held = f.update(_det(jumped))
    assert f.status == "outlier" and f.rejected_jumps == 1
    assert held is first
    # A plausible next frame is accepted again.
    ok = f.update(_det(REF + 2.0))
    assert f.status == "accepted" and ok is not None and np.allclose(ok.points, REF + 2.0)


def test_a_lasting_move_is_reacquired_after_a_few_frames() -> None:
    f = MarkerFilter(FilterConfig(max_jump_px=10.0, reacquire_after=3))
    f.update(_det(REF))
    for _ in range(3):
        f.update(_det(REF + 40.0))
        assert f.status == "outlier"
    out = f.update(_det(REF + 40.0))
    assert f.status == "restarted" and out is not None and np.allclose(out.points, REF + 40.0)
    assert f.rejected_jumps == 3


def test_missing_frames_hold_the_last_value_and_are_counted() -> None:
    f = MarkerFilter()
    assert f.update(None) is None and f.status == "missing"
    first = f.update(_det(REF))
    assert f.update(None) is first
    assert f.missing == 2


def test_affine_consistency_accepts_affine_motion_and_rejects_a_bent_marker() -> None:
    f = MarkerFilter(FilterConfig(max_affine_px=1.0, max_jump_px=50.0), reference=REF)
    moved = _moved([6.0, -4.0, math.radians(12.0), 0.05, 0.03, -0.02])
    out = f.update(_det(moved))
    assert f.status == "accepted" and out is not None
    assert out.affine_rms_px < 1e-9
    bent = moved.copy()
    # One dot 8 px off the affine image of the reference: an RMS residual of about 2 px,
    # since the fit spreads a single dot's error over all four.
    bent[1] += [0.0, 8.0]
    held = f.update(_det(bent))
    assert f.status == "inconsistent" and f.rejected_affine == 1
    assert held is out


@settings(max_examples=60, deadline=None)
@given(
    scale=st.floats(0.5, 5.0),
    angle=st.floats(-math.pi, math.pi),
    shear=st.floats(-0.3, 0.3),
    noise=st.lists(st.floats(-2.0, 2.0), min_size=8, max_size=8),
)
def test_the_layout_in_mm_is_as_good_a_reference_as_a_reference_image_in_px(
    scale: float, angle: float, shear: float, noise: list[float]
) -> None:
    # The runtime gives the filter the marker's layout (mm) as its reference. The affine
    # fit's residual is in the detection's pixels whatever the reference's unit: it equals
    # the residual against any affine image of the layout (here REF-like px points).
    c, s = math.cos(angle), math.sin(angle)
    lin = scale * np.array([[c, -s], [s, c]]) @ np.array([[1.0, shear], [0.0, 1.0]])
    layout = np.asarray(MARKER_DOTS_MM)
    seen = layout @ lin.T + [320.0, 240.0] + np.reshape(noise, (4, 2))
    by_layout = MarkerFilter(FilterConfig(max_jump_px=1e3, max_affine_px=100.0), reference=layout)
    image_ref = layout @ np.array([[0.9, 0.1], [-0.2, 1.1]]).T + [300.0, 200.0]
    by_image = MarkerFilter(FilterConfig(max_jump_px=1e3, max_affine_px=100.0), reference=image_ref)
    a, b = by_layout.update(_det(seen)), by_image.update(_det(seen))
    assert a is not None and b is not None
    assert a.affine_rms_px == pytest.approx(b.affine_rms_px, abs=1e-9)
    assert a.affine_rms_px == pytest.approx(lie.fit(layout, seen).rms_px, abs=1e-12)


def test_reset_forgets_the_state_but_keeps_the_counts() -> None:
    f = MarkerFilter(FilterConfig(max_jump_px=5.0))
    f.update(_det(REF))
    f.update(_det(REF + 50.0))
    f.reset()
    out = f.update(_det(REF + 50.0))
    assert out is not None and np.allclose(out.points, REF + 50.0)
    assert f.rejected_jumps == 1


def test_alpha_lower_bound_is_the_rate_ratio_clipped_to_one() -> None:
    assert alpha_lower_bound(10.0, 30.0) == pytest.approx(1.0 / 3.0)
    assert alpha_lower_bound(50.0, 30.0) == 1.0  # the default cell: no averaging
    FilterConfig(alpha=0.5).check_rates(10.0, 30.0)
    with pytest.raises(ConfigError, match=r"eq\. 3\.39") as info:
        FilterConfig(alpha=0.2).check_rates(10.0, 30.0)
    assert info.value.details["key"] == "tracker.filter.alpha"
    with pytest.raises(ConfigError):
        alpha_lower_bound(0.0, 30.0)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("alpha", 0.0),
        ("alpha", 1.5),
        ("max_jump_px", -1.0),
        ("max_affine_px", 0.0),
        ("reacquire_after", 0),
    ],
)
def test_bad_filter_config_names_the_key(key: str, value: float) -> None:
    with pytest.raises(ConfigError) as info:
        FilterConfig(**{key: value})  # type: ignore[arg-type]
    assert info.value.details["key"] == f"tracker.filter.{key}"


def test_bad_reference_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"filter\.reference"):
        MarkerFilter(reference=np.zeros((3, 2)))
    with pytest.raises(ConfigError, match=r"filter\.alph"):
        FilterConfig.from_mapping({"alph": 0.5})
