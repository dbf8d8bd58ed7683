"""The ``tracker:`` config section and the tracker stage it builds (cell/runtime/tracking.py).

Each setting of the section must change what the stage does: the marker's dot layout, the
filter's affine-consistency bound, and the eq. 3.39 bound on α.
"""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import CellConfig, parse_config
from cell.core.errors import ConfigError
from cell.core.types import Frame
from cell.runtime.tracking import build_detector
from cell.vision.filter import FilterConfig
from cell.vision.marker import MARKER_DOTS_MM, MarkerTracker, TrackerConfig
from tests.cell.vision import synth

# A marker with another dot layout: the lower pair a third of the upper pair's width (the
# default marker's is 0.69), on the same plate.
WIDE_TOP_MM = ((-45.0, -25.0), (45.0, -25.0), (15.0, 25.0), (-15.0, 25.0))


def _frame(image: np.ndarray) -> Frame:
    return Frame(camera="left", seq=0, t_capture=0.0, image=image)


def _tilted() -> tuple[np.ndarray, np.ndarray]:
    # A big marker tilted 50°: perspective makes its dots a visibly non-affine image of the
    # layout (a residual of a few tenths of a pixel).
    view = synth.View(width_px=220.0, tilt_deg=50.0, tilt_axis_deg=30.0, rotation_deg=10.0)
    return synth.marker_image(view)


# --- the section ---------------------------------------------------------------------------


def test_defaults_are_the_vision_defaults() -> None:
    t = parse_config({}).tracker
    assert t.marker == TrackerConfig() and t.filter == FilterConfig()
    assert t.marker.dots == MARKER_DOTS_MM


def test_the_flat_keys_of_earlier_files_still_load_as_the_filters() -> None:
    old = parse_config({"tracker": {"alpha": 1.0, "max_jump_px": 12.0, "max_affine_px": 1.5}})
    new = parse_config({"tracker": {"filter": {"max_jump_px": 12.0, "max_affine_px": 1.5}}})
    assert old.tracker == new.tracker
    assert old.tracker.filter.max_jump_px == 12.0 and old.tracker.filter.max_affine_px == 1.5
    # Flat and nested keys mix, as long as each is given once.
    mixed = parse_config({"tracker": {"max_jump_px": 12.0, "filter": {"max_affine_px": 1.5}}})
    assert mixed.tracker == new.tracker


def test_a_key_given_flat_and_nested_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"tracker\.max_jump_px and tracker\.filter\.max_jump"):
        parse_config({"tracker": {"max_jump_px": 12.0, "filter": {"max_jump_px": 10.0}}})


@pytest.mark.parametrize(
    ("raw", "key"),
    [
        ({"alpha": 0.0}, "tracker.filter.alpha"),
        ({"filter": {"max_affine_px": -1.0}}, "tracker.filter.max_affine_px"),
        ({"filter": {"max_afine_px": 1.0}}, "tracker.filter.max_afine_px"),
        ({"marker": {"dots": [[0, 0], [1, 0], [1, 1]]}}, "tracker.marker.dots"),
        ({"marker": {"order_gap": 0.9}}, "tracker.marker.order_gap"),
        ({"markers": {}}, "tracker.markers"),
    ],
)
def test_bad_tracker_keys_are_refused_with_the_key_named(raw: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config({"tracker": raw}, "cell.yaml")
    assert info.value.details["key"] == key
    assert info.value.message.startswith(f"cell.yaml: {key}")


def test_the_layout_is_read_from_the_file_as_yaml_lists() -> None:
    cfg = parse_config({"tracker": {"marker": {"dots": [list(p) for p in WIDE_TOP_MM]}}})
    assert cfg.tracker.marker.dots == WIDE_TOP_MM
    # A config is JSON-able and round-trips (``cell config check`` prints it).
    assert CellConfig.model_validate(cfg.model_dump(mode="json")).tracker == cfg.tracker


# --- the stage ------------------------------------------------------------------------------


def test_the_configured_layout_is_the_one_tracked() -> None:
    img, truth = synth.marker_image(layout_mm=np.asarray(WIDE_TOP_MM))
    # The default layout does not fit this marker's dots: not the marker.
    default = build_detector(parse_config({}), "left", camera_rate_hz=30.0)
    det, points, _ = default(_frame(img))
    assert det is None and points is None
    cfg = parse_config({"tracker": {"marker": {"dots": [list(p) for p in WIDE_TOP_MM]}}})
    det, points, rejected = build_detector(cfg, "left", camera_rate_hz=30.0)(_frame(img))
    assert det is not None and points is not None and not rejected
    assert float(np.max(np.linalg.norm(points - truth, axis=1))) < 0.1


def test_the_affine_consistency_bound_is_applied_from_the_first_frame() -> None:
    img, _ = _tilted()
    raw = MarkerTracker().detect(img)
    assert raw is not None
    resid = raw.affine_rms_px  # the layout's affine fit to the dots, px
    assert resid > 0.05
    for bound, refused in ((0.5 * resid, True), (2.0 * resid, False)):
        cfg = parse_config({"tracker": {"max_affine_px": bound}})
        det, points, rejected = build_detector(cfg, "left", camera_rate_hz=30.0)(_frame(img))
        assert det is not None
        assert rejected is refused and (points is None) is refused


def test_an_alpha_below_the_eq_3_39_bound_is_refused_at_build() -> None:
    cfg = parse_config({"control": {"rate_hz": 50.0}, "tracker": {"alpha": 0.5}})
    with pytest.raises(ConfigError, match=r"eq\. 3\.39") as info:
        build_detector(cfg, "left", camera_rate_hz=30.0)
    assert info.value.details["key"] == "tracker.filter.alpha"
    assert info.value.details["bound"] == 1.0
    assert "tracker.alpha" in info.value.message and "'left'" in info.value.message
    # A camera fast enough for that α: 50 Hz / 120 Hz = 0.42 ≤ 0.5.
    build_detector(cfg, "left", camera_rate_hz=120.0)
    assert FilterConfig(alpha=0.5).check_rates(50.0, 120.0) is None
    with pytest.raises(ConfigError, match=r"0\.417"):
        FilterConfig(alpha=0.4).check_rates(50.0, 120.0)


def test_averaging_below_one_smooths_the_stage_output() -> None:
    # α = 0.5 with a camera 3× the control rate: allowed, and the stage averages.
    cfg = parse_config({"control": {"rate_hz": 50.0}, "tracker": {"alpha": 0.5}})
    stage = build_detector(cfg, "left", camera_rate_hz=150.0)
    a, _ = synth.marker_image(synth.View(center=(320.0, 240.0)))
    b, _ = synth.marker_image(synth.View(center=(324.0, 240.0)))
    da, pa, _ = stage(_frame(a))
    db, pb, _ = stage(_frame(b))
    assert da is not None and db is not None and pa is not None and pb is not None
    np.testing.assert_allclose(pb, 0.5 * (pa + db.points), atol=1e-9)
