"""The camera's elevation from the dice it sees (cell.vision.elevation), and calibration's
warning about cameras outside the range the dice finder needs."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.config import parse_config
from cell.core.types import DiceDetection
from cell.runtime.calibration import camera_findings
from cell.runtime.coordinator import build_runtime
from cell.vision.elevation import (
    MAX_ELEVATION_DEG,
    MIN_ELEVATION_DEG,
    camera_elevation_deg,
    elevation_warnings,
    face_is_coherent,
    top_face_elevation_deg,
)
from drivers.sim import SimCell, parse_scene


def rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def die_image(
    elevation_deg: float, yaw_deg: float, scale_px: float, roll_deg: float = 0.0, f: float = 1.2
) -> DiceDetection:
    """A die's top face under weak perspective: the table plane squashed by sin e across
    the line of sight, turned by the die's yaw and the camera's roll; the silhouette's
    area that of a cube (top plus f·cos e of sides)."""
    e = math.radians(elevation_deg)
    m = (
        scale_px
        * rot(math.radians(roll_deg))
        @ np.diag([1.0, math.sin(e)])
        @ rot(math.radians(yaw_deg))
    )
    square = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    corners = square @ m.T + np.array([320.0, 240.0])
    area = scale_px**2 * (math.sin(e) + f * math.cos(e))
    return DiceDetection("green", corners.mean(axis=0), corners, area)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(1.0, 89.0),
    st.floats(-180.0, 180.0),
    st.floats(5.0, 200.0),
    st.floats(-30.0, 30.0),
)
def test_the_top_face_gives_the_elevation_whatever_the_yaw_scale_and_roll(
    el: float, yaw: float, scale: float, roll: float
) -> None:
    det = die_image(el, yaw, scale, roll)
    got = top_face_elevation_deg(det.corners)
    assert got == pytest.approx(el, abs=1e-6)
    # the corners in the other order around the face give the same
    assert top_face_elevation_deg(det.corners[::-1]) == pytest.approx(el, abs=1e-6)
    assert face_is_coherent(det)


def test_degenerate_faces_give_none() -> None:
    assert top_face_elevation_deg(np.zeros((4, 2))) is None
    assert top_face_elevation_deg(np.full((4, 2), np.nan)) is None
    assert top_face_elevation_deg(np.zeros((3, 2))) is None
    assert camera_elevation_deg([]) is None


def test_a_side_face_read_as_the_top_is_incoherent() -> None:
    # a camera along the table: the finder takes a nearly square side face for the top,
    # which would read 70°, but the silhouette is that face alone, far too small for it
    det = die_image(70.0, 10.0, 14.0)
    side = DiceDetection(det.color, det.center, det.corners, area_px=0.9 * 14.0**2)
    assert not face_is_coherent(side)
    assert camera_elevation_deg([side]) is None
    assert camera_elevation_deg([side, die_image(20.0, 5.0, 14.0)]) == pytest.approx(20.0)


def _codes(findings: list[dict[str, Any]]) -> dict[str, str]:
    return {w["details"]["camera"]: w["code"] for w in findings}


def test_elevation_warnings_name_the_camera_and_the_range() -> None:
    good = [die_image(25.0, y, 14.0) for y in (0.0, 20.0, 40.0)]
    low = [die_image(6.0, y, 14.0) for y in (0.0, 20.0, 40.0)]
    high = [die_image(85.0, y, 14.0) for y in (0.0, 20.0, 40.0)]
    assert elevation_warnings({"a": good, "b": good}) == []
    found = elevation_warnings({"a": good, "b": low, "c": high, "d": [], "e": good[:1]})
    assert _codes(found) == {
        "b": "CAMERA_ELEVATION_LOW",
        "c": "CAMERA_ELEVATION_HIGH",
        "d": "DICE_NOT_SEEN",
        "e": "CAMERA_ELEVATION_LOW",  # sees one of the three dice the others see
    }
    low_w = next(w for w in found if w["details"]["camera"] == "b")
    assert "'b'" in low_w["message"] and f"{MIN_ELEVATION_DEG:.0f}°" in low_w["message"]
    assert low_w["details"]["range_deg"] == [MIN_ELEVATION_DEG, MAX_ELEVATION_DEG]
    assert low_w["details"]["elevation_deg"] == pytest.approx(6.0, abs=0.1)
    # a cell whose cameras see no dice at all may not handle dice: nothing to say
    assert elevation_warnings({"a": [], "b": []}) == []


# --- on rendered images, and at calibration ----------------------------------------------

LOW_CAMERA = {"name": "low", "position": [3.6, 0.9, 0.6], "look_at": [0.9, 0.0, 0.7],
              "fov_deg": 30.0}  # fmt: skip
HIGH_ENOUGH = {"name": "left", "position": [3.2, -0.96, 1.3], "look_at": [0.9, 0.0, 0.8],
               "fov_deg": 30.0}  # fmt: skip


def test_on_rendered_images_only_the_low_camera_is_warned_about() -> None:
    with SimCell(parse_scene({"cameras": [HIGH_ENOUGH, LOW_CAMERA]})) as c:
        views = {cam: (c.render(cam), None) for cam in c.camera_names}
    found = camera_findings(views)
    assert _codes(found) == {"low": "CAMERA_ELEVATION_LOW"}, found
    with SimCell(parse_scene({})) as c:  # the default cameras, about 19° above the dice
        assert camera_findings({cam: (c.render(cam), None) for cam in c.camera_names}) == []


def test_calibration_warns_about_a_camera_too_low_for_the_dice(tmp_path: Path) -> None:
    # forward differences, 2 frames a stop and a joint servo without lag: a quick calibration
    small = {"resolution": [320, 240], "fov_deg": 20.0}  # a quarter of the pixels to draw
    raw = {
        "store": {"path": str(tmp_path / "cell.db")},
        "cameras": [{**HIGH_ENOUGH, **small}, {**LOW_CAMERA, **small}],
        "robot": {"driver": "sim", "motion": "instant"},
        "calibration": {"mode": "forward", "frames": 2},
    }

    async def main() -> tuple[Any, list[Any]]:
        rt = build_runtime(parse_config(raw)).runtime
        await rt.start()
        try:
            rec = await rt.wait_job(rt.start_calibration().id)
            return rec, [e for e in rt.events._recent if e.data.get("warning")]
        finally:
            await rt.close()

    rec, events = asyncio.run(main())
    assert rec.state == "succeeded", rec.error
    warnings = [w for w in rec.result["warnings"] if w["code"] == "CAMERA_ELEVATION_LOW"]
    assert [w["details"]["camera"] for w in warnings] == ["low"]
    assert [(e.data["warning"], e.data["camera"]) for e in events] == [
        ("CAMERA_ELEVATION_LOW", "low")
    ]


def test_the_dice_elevation_bench_measures_the_finder_at_and_below_the_range() -> None:
    from tools.bench.elevation import measure

    good = measure(20.0, seeds=(1,))
    assert good["detection_rate"] == 1.0
    assert good["centre_error_px_median"] < 1.0
    assert good["estimated_elevation_deg"] == pytest.approx(20.0, abs=4.0)
    assert good["warned"] == 0.0
    # below the warning's range the top face is a sliver, but the die's outline and side
    # faces still give it (cell.vision.dice._cube_fit): every die at 7°, most at 5°
    low = measure(7.0, seeds=(1,))
    assert low["detection_rate"] == 1.0
    assert low["centre_error_px_median"] < 1.0
    lower = measure(5.0, seeds=(1,))
    assert 0.5 < lower["detection_rate"] < 1.0
