"""The pure geometry of teach-by-showing at a die: yaw from two top-face images, the held
die's point carried by the marker's image, the transferred goal."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.sim.optics import PinholeCamera, look_at_pose
from tasks.primitives import (
    carried_point,
    cos_elevation,
    face_yaw,
    grasp_goal,
    held_point,
    marker_basis,
    marker_scale,
    relative_yaw,
    tool_offset,
)

_SQUARE = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * 0.02  # m


def _camera(elevation: float, azimuth: float, scale: float) -> np.ndarray:
    """A weak-perspective camera's 2×3 matrix (px per m), image y down, looking down at
    ``elevation`` from the direction ``azimuth`` (rad)."""
    fwd = np.array([-math.cos(azimuth), -math.sin(azimuth), 0.0])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    view = math.cos(elevation) * fwd - math.sin(elevation) * np.array([0.0, 0.0, 1.0])
    down = np.cross(view, right)
    return scale * np.stack([right, down])


def _top_face(p: np.ndarray, yaw: float, centre: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.column_stack([_SQUARE @ np.array([[c, s], [-s, c]]), np.zeros(4)])
    return pts @ p.T + centre


@settings(max_examples=60, deadline=None)
@given(
    st.floats(math.radians(15), math.radians(70)),
    st.floats(-1.5, 1.5),
    st.floats(-0.7, 0.7),
    st.floats(-0.7, 0.7),
    st.integers(0, 3),
)
def test_relative_yaw_is_the_turn_modulo_90(
    elevation: float, azimuth: float, yaw0: float, turn: float, shift: int
) -> None:
    p = _camera(elevation, azimuth, 300.0)
    q0 = _top_face(p, yaw0, np.array([320.0, 240.0]))
    q1 = np.roll(_top_face(p, yaw0 + turn, np.array([250.0, 300.0])), shift, axis=0)
    theta, residual = relative_yaw(q0, q1)
    want = (turn + math.pi / 4) % (math.pi / 2) - math.pi / 4
    # a camera above the table sees a counter-clockwise turn as a negative image angle
    assert abs(-theta - want) < 1e-6 or abs(abs(want) - math.pi / 4) < 1e-6
    assert residual < 1e-6


def test_relative_yaw_of_a_noisy_small_face_stays_within_a_few_degrees() -> None:
    rng = np.random.default_rng(3)
    p = _camera(math.radians(20), 0.3, 350.0)  # a 4 cm die at ~2.5 m: 14 px wide, 5 px tall
    errs = []
    for _ in range(200):
        turn = float(rng.uniform(-0.7, 0.7))
        q0 = _top_face(p, 0.0, np.zeros(2)) + rng.normal(0, 0.1, (4, 2))
        q1 = _top_face(p, turn, np.zeros(2)) + rng.normal(0, 0.1, (4, 2))
        theta, _ = relative_yaw(q0, q1)
        errs.append(abs(-theta - turn))
    assert float(np.median(errs)) < math.radians(3.0)


@settings(max_examples=60, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(0.7, 1.4), st.floats(-0.3, 0.3))
def test_held_point_follows_the_marker_and_grasp_goal_inverts_it(
    dx: float, dy: float, scale: float, rot: float
) -> None:
    marker = np.array([[300.0, 100.0], [340.0, 100.0], [333.0, 118.0], [307.0, 118.0]])
    centre0 = np.array([318.0, 160.0])
    c, s = math.cos(rot), math.sin(rot)
    m = scale * np.array([[c, -s], [s, c]])
    moved = marker @ m.T + [dx, dy]
    assert np.allclose(held_point(marker, centre0, moved), m @ centre0 + [dx, dy])
    aim = np.array([200.0 + dx, 300.0 + dy])
    goal = grasp_goal(marker, centre0, aim, scale)
    assert np.allclose(held_point(marker, centre0, goal), aim)


def test_cos_elevation_from_a_cube_image() -> None:
    for el in (0.3, 0.6, 1.0):
        p = _camera(el, 0.4, 300.0)
        top = _top_face(p, 0.2, np.zeros(2))
        edge = p @ np.array([0.0, 0.0, -0.04])
        assert abs(cos_elevation(top, edge) - math.cos(el)) < 1e-9


_LAYOUT = np.array([[-44.0, -25.5], [44.0, -25.5], [31.0, 25.5], [-31.0, 25.5]])  # mm


def _plate(yaw: float) -> np.ndarray:
    """World axes (3×3, columns, m per layout mm) of a vertical plate turned by ``yaw``:
    layout x horizontal, layout y down, and their cross product, the plate's normal."""
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y = np.array([0.0, 0.0, -1.0])
    return 1e-3 * np.column_stack([x, y, np.cross(x, y)])


@settings(max_examples=60, deadline=None)
@given(
    elevation=st.floats(math.radians(20), math.radians(80)),
    azimuth=st.floats(math.radians(-70), math.radians(70)),
    yaw=st.floats(-0.5, 0.5),
)
def test_marker_basis_completes_the_plates_normal_under_weak_perspective(
    elevation: float, azimuth: float, yaw: float
) -> None:
    p = _camera(elevation, azimuth, 900.0 / 2.5)
    axes = p @ _plate(yaw)  # px per layout unit of the three axes
    dots = _LAYOUT @ axes[:, :2].T + np.array([300.0, 200.0])
    assert np.allclose(marker_basis(_LAYOUT, dots), axes, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(
    turn=st.floats(math.radians(-15), math.radians(15)),
    offset=st.tuples(*[st.floats(-150.0, 150.0)] * 3),
)
def test_the_taught_offset_is_seen_along_turned_lines_of_sight(
    turn: float, offset: tuple[float, float, float]
) -> None:
    # Taught with two cameras 90° apart; seen again when both lines of sight have turned
    # (the tool elsewhere): the marker's affine map alone misses the normal's part.
    frame = _plate(0.0)
    v = frame @ np.array(offset)  # the die's centre from the marker's centroid, m

    def views(turned: float) -> tuple[np.ndarray, np.ndarray]:
        cams = [_camera(math.radians(35), a + turned, 360.0) for a in (-0.8, 0.8)]
        marker = np.stack([(_LAYOUT @ frame[:, :2].T) @ c.T for c in cams])
        centre = np.stack([c @ v for c in cams])
        return marker, centre

    marker0, centre0 = views(0.0)
    coef = tool_offset(_LAYOUT, marker0, centre0)
    marker, centre = views(turn)
    for i in range(2):
        seen = marker[i].mean(axis=0) + marker_basis(_LAYOUT, marker[i]) @ coef
        assert np.allclose(seen, centre[i], atol=1e-6)


_F = 900.0  # px: a 30° field of view over 480 rows


def _pinhole(azimuth: float, elevation: float, distance: float) -> PinholeCamera:
    """A 640×480 pinhole camera aimed at the marker's home position (m, rad)."""
    target = np.array([0.9, 0.0, 0.8])
    eye = target + distance * np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )
    return PinholeCamera(640, 480, _F, 319.5, 239.5, look_at_pose(eye, target))


def _tool(yaw: float, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The marker's dots (4, 3) and the held die's centre (3,), m, for a tool pointing
    down at ``at`` turned by ``yaw``: the plate 35 mm in front of the tool's axis and its
    centre 110 mm above the die's, as on the simulated arm."""
    normal = np.array([math.cos(yaw), math.sin(yaw), 0.0])  # towards the cameras
    across = np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # layout x, the viewer's right
    down = np.array([0.0, 0.0, -1.0])  # layout y
    centre = at + 0.035 * normal + np.array([0.0, 0.0, 0.11])
    return centre + 1e-3 * _LAYOUT @ np.stack([across, down]), at


_CENTRE = np.array([319.5, 239.5])


def _taught(cams: list[PinholeCamera], dots: np.ndarray, die: np.ndarray) -> tuple[Any, ...]:
    """Per camera the taught marker image (k, 4, 2) and die centre (k, 2), px."""
    marker0 = np.stack([c.project(dots) for c in cams])
    p0 = np.stack([c.project(die[None])[0] for c in cams])
    return marker0, p0


def _carried(marker0: Any, p0: Any, marker: Any, focal: float | None) -> np.ndarray:
    k = len(marker0)
    return carried_point(_LAYOUT, marker0, p0, [focal] * k, np.stack([_CENTRE] * k), marker)


@settings(max_examples=40, deadline=None)
@given(
    azimuth=st.floats(math.radians(-45), math.radians(0)),
    apart=st.floats(math.radians(30), math.radians(90)),
    elevation=st.floats(math.radians(10), math.radians(35)),
    yaw=st.floats(math.radians(-40), math.radians(40)),
    move=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.45, 0.45), st.floats(-0.05, 0.2)),
)
def test_a_translated_tool_carries_the_held_point_with_its_parallax(
    azimuth: float,
    apart: float,
    elevation: float,
    yaw: float,
    move: tuple[float, float, float],
) -> None:
    # Real pinhole cameras 30-90° apart: the tool translated anywhere over the table, its
    # orientation kept. The point carried with the parallax (κ from the taught images and
    # the focal length) lands within 0.75 px of the die's true image (0.1 px rms; the worst,
    # 0.65 px, at the domain's corners: 0.45 m sideways and 0.2 m up, cameras 10° up), and
    # never much worse than weak perspective (which misses by a few % of the marker's motion:
    # 3 % and more at 0.44 m sideways with a camera 32° up, hypothesis found).
    cams = [_pinhole(azimuth, elevation, 2.8), _pinhole(azimuth + apart, elevation, 3.0)]
    dots0, die0 = _tool(yaw, np.array([1.0, 0.1, 0.42]))
    marker0, p0 = _taught(cams, dots0, die0)
    d = np.array(move)
    marker = np.stack([c.project(dots0 + d) for c in cams])
    want = np.stack([c.project((die0 + d)[None])[0] for c in cams])
    got, weak = _carried(marker0, p0, marker, _F), _carried(marker0, p0, marker, None)
    shift = np.linalg.norm(marker.mean(axis=1) - marker0.mean(axis=1), axis=1)
    assert (np.linalg.norm(got - want, axis=1) < 0.75).all()
    assert (np.linalg.norm(weak - want, axis=1) < 0.06 * shift + 0.1).all()
    err, err_weak = np.linalg.norm(got - want, axis=1), np.linalg.norm(weak - want, axis=1)
    assert (err <= err_weak + 0.15).all()


def test_weak_perspective_misses_a_far_die_by_millimetres() -> None:
    # The cause of the 7 mm grasps: 0.45 m from the taught die, weak perspective puts the
    # held point ~2 px (6 mm at the die) off; the parallax term brings it within 0.4 px.
    cams = [_pinhole(math.radians(a), math.radians(15), 2.8) for a in (-15, 15)]
    dots0, die0 = _tool(0.0, np.array([1.0, -0.2, 0.42]))
    marker0, p0 = _taught(cams, dots0, die0)
    d = np.array([0.1, 0.45, 0.0])
    marker = np.stack([c.project(dots0 + d) for c in cams])
    want = np.stack([c.project((die0 + d)[None])[0] for c in cams])
    assert np.linalg.norm(_carried(marker0, p0, marker, None) - want, axis=1).max() > 1.5
    assert np.linalg.norm(_carried(marker0, p0, marker, _F) - want, axis=1).max() < 0.4
    assert marker_scale(_LAYOUT, marker0[0]) == pytest.approx(_F / 2.8e3, rel=0.1)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(math.radians(10), math.radians(40)),
    st.floats(-1.0, 1.0),
    st.floats(-0.78, 0.78),
    st.integers(0, 3),
    st.booleans(),
)
def test_face_yaw_reads_the_turn_from_the_unforeshortened_widths(
    elevation: float, azimuth: float, yaw: float, shift: int, flip: bool
) -> None:
    p = _camera(elevation, azimuth, 330.0)  # a 4 cm die at ~2.7 m: 13 px wide
    q = np.roll(_top_face(p, yaw, np.array([320.0, 240.0])), shift, axis=0)
    q0 = _top_face(p, 0.0, np.array([300.0, 250.0]))
    if flip:
        q = q[::-1]
    got = -math.remainder(face_yaw(q) - face_yaw(q0), math.pi / 2)  # the image angle
    want = math.remainder(yaw, math.pi / 2)
    # a camera above the table sees a counter-clockwise turn as a negative image angle
    assert abs(math.remainder(-got - want, math.pi / 2)) < math.radians(0.5)


def test_face_yaw_of_a_noisy_low_view_beats_the_free_map() -> None:
    rng = np.random.default_rng(4)
    p = _camera(math.radians(15), 0.2, 330.0)  # 13 px wide, 3 px tall
    free, fitted = [], []
    for _ in range(200):
        turn = float(rng.uniform(-0.7, 0.7))
        q0 = _top_face(p, 0.0, np.zeros(2)) + rng.normal(0, 0.15, (4, 2))
        q1 = _top_face(p, turn, np.zeros(2)) + rng.normal(0, 0.15, (4, 2))
        free.append(abs(math.remainder(-relative_yaw(q0, q1)[0] - turn, math.pi / 2)))
        mine = -math.remainder(face_yaw(q1) - face_yaw(q0), math.pi / 2)
        fitted.append(abs(math.remainder(-mine - turn, math.pi / 2)))
    assert np.percentile(fitted, 90) < math.radians(4.0)
    assert np.percentile(fitted, 90) < np.percentile(free, 90)
