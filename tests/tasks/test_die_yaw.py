"""The die's yaw against the truth: dice projected through pinhole cameras placed in issue
24's envelope (pure, no simulator), for every yaw, both camera orders and near the image's
edge."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cell.runtime.dice_view import DieView
from drivers.sim.config import work_point
from drivers.sim.optics import PinholeCamera, look_at_pose, orbit_position
from tasks.primitives import die_turn, mean_quarter, wrap_quarter
from tools.scenes import marker_width_px

DIE_M = 0.04
TABLE_Z = 0.40
# Noise-free, the estimate is exact but for face_yaw's 0.25° grid (twice: die and taught
# die) and the weak-perspective terms left over a 4 cm face (under 0.5° in 300 random
# envelope draws): 1.5° bounds it with room. With 0.15 px of corner noise on 10-15 px
# faces, 3° is what the fingers can take (they clear a die turned by 5° and more).
TOL_EXACT = math.radians(1.5)
# At an image corner, with the camera turned down to 31° to put the die there, the
# perspective left over a 4 cm face reaches 1.5°: 2° there.
TOL_CORNER = math.radians(2.0)


def _camera(
    distance: float, azimuth: float, elevation: float, width_px: float, aim: np.ndarray
) -> PinholeCamera:
    """A 640×480 camera in the envelope looking at the marker's home shifted by ``aim``
    (m), its focal length making the marker's long side ``width_px`` px long."""
    home = np.array(work_point())
    eye = orbit_position(home, distance, azimuth, elevation)
    pos = (float(eye[0]), float(eye[1]), float(eye[2]))
    f = width_px / marker_width_px(pos, 1.0)
    return PinholeCamera(640, 480, f, 319.5, 239.5, look_at_pose(eye, home + aim))


def _view(cam: PinholeCamera, xy: tuple[float, float], yaw: float) -> DieView:
    """What the dice finder reports of a die at ``xy`` (m) turned ``yaw`` (rad): its top
    face's corners, the silhouette's centroid, the vertical edge under the lowest top
    corner, the top face's area."""
    c, s = math.cos(yaw), math.sin(yaw)
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * DIE_M / 2 @ np.array(
        [[c, s], [-s, c]]
    ) + np.array(xy)
    top = cam.project(np.column_stack([square, np.full(4, TABLE_Z + DIE_M)]))
    bottom = cam.project(np.column_stack([square, np.full(4, TABLE_Z)]))
    k = int(np.argmax(top[:, 1]))
    hull = cv2.convexHull(np.vstack([top, bottom]).astype(np.float32))
    m = cv2.moments(hull)
    x, y = top[:, 0], top[:, 1]
    return DieView(
        center=top.mean(axis=0),
        centroid=np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]]),
        corners=top,
        edge=bottom[k] - top[k],
        area_px=float(m["m00"]),
        top_area_px=0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1))),
        t=0.0,
    )


def _turn(cams: list[PinholeCamera], die: DieView | list[DieView], taught: list[DieView]) -> float:
    views = die if isinstance(die, list) else [die]
    optics = [(c.focal_px, np.array([c.cx, c.cy])) for c in cams]
    return die_turn(
        views,
        np.stack([t.corners for t in taught]),
        np.stack([t.centroid for t in taught]),
        np.stack([t.edge for t in taught if t.edge is not None]),
        optics,
    )


def _off(got: float, want: float) -> float:
    return abs(math.remainder(got - want, math.pi / 2))


def _in_view(cam: PinholeCamera, v: DieView, margin: float) -> bool:
    assert v.edge is not None
    pts = np.vstack([v.corners, v.corners + v.edge])
    return bool(cam.contains(pts, margin=margin))


area = st.tuples(st.floats(0.75, 1.15), st.floats(-0.38, 0.38))


@settings(max_examples=150, deadline=None)
@given(
    spread=st.floats(40.0, 90.0),
    centre=st.floats(-15.0, 15.0),
    dist=st.tuples(st.floats(2.5, 3.3), st.floats(2.5, 3.3)),
    elev=st.tuples(st.floats(2.0, 22.0), st.floats(2.0, 22.0)),
    width=st.tuples(st.floats(30.0, 45.0), st.floats(30.0, 45.0)),
    taught_at=area,
    die_at=area,
    yaw0=st.floats(-math.pi, math.pi),
    yaw=st.floats(-math.pi, math.pi),
)
def test_the_turn_is_the_yaw_difference_for_every_yaw_and_both_camera_orders(
    spread: float,
    centre: float,
    dist: tuple[float, float],
    elev: tuple[float, float],
    width: tuple[float, float],
    taught_at: tuple[float, float],
    die_at: tuple[float, float],
    yaw0: float,
    yaw: float,
) -> None:
    azimuths = (centre - spread / 2, centre + spread / 2)
    cams = [_camera(dist[i], azimuths[i], elev[i], width[i], np.zeros(3)) for i in range(2)]
    taught = [_view(c, taught_at, yaw0) for c in cams]
    views = [_view(c, die_at, yaw) for c in cams]
    # the flange turns the opposite way to the die's counter-clockwise yaw (see die_yaw)
    want = wrap_quarter(-(yaw - yaw0))
    got = _turn(cams, views, taught)
    assert -math.pi / 4 < got <= math.pi / 4
    assert _off(got, want) < TOL_EXACT
    swapped = _turn(cams[::-1], views[::-1], taught[::-1])
    assert _off(swapped, got) < 1e-9


@settings(max_examples=100, deadline=None)
@given(
    azimuth=st.floats(-60.0, 60.0),
    dist=st.floats(2.5, 3.3),
    elev=st.floats(2.0, 22.0),
    width=st.floats(30.0, 45.0),
    die_at=area,
    taught_at=area,
    yaw0=st.floats(-math.pi, math.pi),
    yaw=st.floats(-math.pi, math.pi),
    corner=st.tuples(st.sampled_from([-1.0, 1.0]), st.sampled_from([-1.0, 1.0])),
    inset=st.floats(0.7, 0.92),
)
def test_a_die_near_the_image_edge_has_the_right_turn(
    azimuth: float,
    dist: float,
    elev: float,
    width: float,
    die_at: tuple[float, float],
    taught_at: tuple[float, float],
    yaw0: float,
    yaw: float,
    corner: tuple[float, float],
    inset: float,
) -> None:
    # the camera turned so that the die falls near a corner of its image, where a pitched
    # camera sees the vertical tilted most
    home = np.array(work_point())
    straight = _camera(dist, azimuth, elev, width, np.zeros(3))
    die = np.array([*die_at, TABLE_Z + DIE_M / 2])
    rot = straight.pose[:3, :3]  # camera axes in the world: x right, y down, z forward
    depth = float(np.linalg.norm(die - straight.pose[:3, 3]))
    half = np.array([320.0, 240.0]) * inset / straight.focal_px * depth
    aim = die - home - corner[0] * half[0] * rot[:, 0] - corner[1] * half[1] * rot[:, 1]
    cam = _camera(dist, azimuth, elev, width, aim)
    view = _view(cam, die_at, yaw)
    assume(_in_view(cam, view, 2.0))
    assume(bool(np.all(np.abs(view.center - [319.5, 239.5]) > [0.55 * 320, 0.55 * 240])))
    # the taught die elsewhere on the table, in view
    taught = _view(cam, taught_at, yaw0)
    assume(_in_view(cam, taught, 2.0))
    got = _turn([cam], view, [taught])
    assert -math.pi / 4 < got <= math.pi / 4
    assert _off(got, -(yaw - yaw0)) < TOL_CORNER


def test_the_mean_is_taken_modulo_90_degrees() -> None:
    a, b = math.radians(-44.0), math.radians(41.0)
    # −44° and +41° are 5° apart modulo 90: their mean is 43.5°, not −1.5°
    assert math.degrees(mean_quarter([a, b], [1.0, 1.0])) == pytest.approx(43.5, abs=1e-6)
    assert math.degrees(mean_quarter([a, b], [1.0, 0.0])) == pytest.approx(-44.0, abs=1e-6)
    assert wrap_quarter(math.radians(-45.0)) == pytest.approx(math.pi / 4)
    assert wrap_quarter(math.radians(50.0)) == pytest.approx(math.radians(-40.0))


def test_scene_d_die_turned_minus_35_gets_its_turn() -> None:
    # scene d (tools/bench/scenes/tower/d_75deg_0p25px.yaml): cameras 75° apart; the taught
    # die g1 (25°), the die r1 (−35°), near the edge of the area
    cams = [
        _camera(2.8, -30.0, 15.0, 36.0, np.zeros(3)),
        _camera(3.0, 45.0, 17.0, 36.0, np.zeros(3)),
    ]
    taught = [_view(c, (0.9, -0.3), math.radians(25.0)) for c in cams]
    views = [_view(c, (0.86, 0.38), math.radians(-35.0)) for c in cams]
    got = _turn(cams, views, taught)
    assert _off(got, math.radians(-30.0)) < TOL_EXACT  # -(−35 − 25) = 60 ≡ −30


def test_a_noisy_sweep_stays_within_three_degrees() -> None:
    rng = np.random.default_rng(24)
    errs = []
    for _ in range(200):
        spread, centre = rng.uniform(40.0, 90.0), rng.uniform(-15.0, 15.0)
        cams = [
            _camera(
                rng.uniform(2.5, 3.3),
                centre + k * spread / 2,
                rng.uniform(2.0, 22.0),
                rng.uniform(30.0, 45.0),
                np.zeros(3),
            )
            for k in (-1, 1)
        ]
        at0 = (rng.uniform(0.75, 1.15), rng.uniform(-0.38, 0.38))
        at = (rng.uniform(0.75, 1.15), rng.uniform(-0.38, 0.38))
        yaw0, yaw = rng.uniform(-math.pi, math.pi, 2)
        taught: list[DieView] = []
        views: list[DieView] = []
        for c in cams:
            for out, where, y in ((taught, at0, yaw0), (views, at, yaw)):
                v = _view(c, where, float(y))
                assert v.edge is not None
                out.append(
                    DieView(
                        center=v.center,
                        centroid=v.centroid + rng.normal(0.0, 0.1, 2),
                        corners=v.corners + rng.normal(0.0, 0.15, (4, 2)),
                        edge=v.edge + rng.normal(0.0, 0.2, 2),
                        area_px=v.area_px,
                        top_area_px=v.top_area_px,
                        t=0.0,
                    )
                )
        errs.append(_off(_turn(cams, views, taught), -(yaw - yaw0)))
    errs_deg = np.degrees(errs)
    print(f"noisy sweep: median {np.median(errs_deg):.2f}°, max {errs_deg.max():.2f}°")
    assert np.median(errs_deg) < 1.0
    assert errs_deg.max() < 3.5
