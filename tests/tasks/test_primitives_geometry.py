"""The pure geometry of teach-by-showing at a die: yaw from two top-face images, the held
die's point carried by the marker's image, the transferred goal."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tasks.primitives import (
    cos_elevation,
    grasp_goal,
    held_point,
    marker_basis,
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
