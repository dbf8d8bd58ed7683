"""The pure geometry of teach-by-showing at a die: yaw from two top-face images, the held
die's point carried by the marker's image, the transferred goal."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tasks.primitives import cos_elevation, grasp_goal, held_point, relative_yaw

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
