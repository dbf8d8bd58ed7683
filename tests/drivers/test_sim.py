"""The simulated cell, checked against its parameter table, its renders and its contracts."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pybullet as p
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.core.errors import ConfigError, DriverUnavailable, LimitViolation
from cell.core.types import ControllerFault, Frame
from drivers.base import Camera, RobotDriver
from drivers.sim import (
    IRB2000,
    SceneConfig,
    SimCell,
    inverse_kinematics,
    load_scene,
    model,
    parse_scene,
)
from drivers.sim.gripper import CUBE_ROTATIONS, squareness_deg
from drivers.sim.optics import PinholeCamera
from drivers.sim.rendering import compose, tiny_render
from drivers.sim.timing import DT, PHYSICS_HZ

LEFT = {"name": "left", "position": [3.2, -0.96, 1.3], "look_at": [0.9, 0.0, 0.8], "fov_deg": 30}
RIGHT = {"name": "right", "position": [3.2, 0.96, 1.3], "look_at": [0.9, 0.0, 0.8], "fov_deg": 30}


def clean_scene(**extra: Any) -> SceneConfig:
    """The default set-up with noise-free cameras."""
    return parse_scene({"cameras": [LEFT, RIGHT], **extra})


@pytest.fixture(scope="module")
def cell() -> Iterator[SimCell]:
    with SimCell(clean_scene()) as c:
        yield c


def red_blobs(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (N×2, px) and areas of the saturated red blobs in a BGR image."""
    b, g, r = (img[:, :, i].astype(int) for i in range(3))
    mask = ((r > 120) & (g < 60) & (b < 60)).astype(np.uint8)
    n, _, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
    return cent[1:n], stats[1:n, cv2.CC_STAT_AREA]


def tool_down_over(pos: np.ndarray, yaw_deg: float = 0.0) -> np.ndarray:
    """A TCP pose at ``pos`` with the tool pointing down, marker normal along +x turned by yaw."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    t = np.eye(4)
    t[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
    t[:3, 3] = pos
    return t


def run(coro: Any) -> Any:
    return asyncio.run(coro)


# --- the robot model against its table -------------------------------------------------


def test_kinematics_carry_the_published_figures() -> None:
    f = model.joint_frames(np.zeros(6))
    j2, j3, wc, flange = f[1][:3, 3], f[2][:3, 3], f[4][:3, 3], f[6][:3, 3]
    assert np.allclose(j2, [0.0, 0.0, 0.78])  # J2 axis 0.78 m above the base
    assert np.allclose(j3 - j2, [0.0, 0.0, 0.71])  # upper arm 0.71 m
    assert np.allclose(wc - j3, [0.85, 0.0, 0.125])  # forearm 0.85 m, elbow offset 0.125 m
    assert np.allclose(flange - wc, [0.15, 0.0, 0.0])  # wrist centre to flange 0.15 m
    assert np.allclose(np.degrees(IRB2000.max_speed), [150, 150, 150, 360, 360, 450])
    lo, hi = IRB2000.limits
    assert np.allclose(np.degrees(hi), [180, 100, 60, 200, 120, 200])
    assert np.allclose(lo, -hi)


def test_urdf_joints_match_the_table(cell: SimCell) -> None:
    rid, cid = cell.bodies.robot.body, cell.physics_client
    lo, hi = IRB2000.limits
    for k, j in enumerate(cell.bodies.robot.arm):
        info = p.getJointInfo(rid, j, physicsClientId=cid)
        assert info[1].decode() == model.ARM_JOINTS[k]
        assert info[8] == pytest.approx(lo[k]) and info[9] == pytest.approx(hi[k])
        assert info[11] == pytest.approx(IRB2000.max_speed[k])


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6))
def test_pybullet_model_matches_forward_kinematics(cell: SimCell, u: list[float]) -> None:
    lo, hi = cell.joint_limits
    q = lo + (np.asarray(u) + 1.0) / 2.0 * (hi - lo)
    cell.set_joints(q)
    frames = model.joint_frames(q)
    for link, frame in (
        ("link2", frames[1]),
        ("link3", frames[2]),
        ("link5", frames[4]),
        ("tcp", frames[7]),
    ):
        pose = cell.bodies.link_pose(link)
        assert np.allclose(pose[:3, 3], frame[:3, 3], atol=1e-6)
        assert np.allclose(pose[:3, :3], frame[:3, :3], atol=1e-6)
    assert np.allclose(cell.truth()["tool_pose"], cell.forward_kinematics(q), atol=1e-6)
    assert np.allclose(cell.truth()["joints"], q, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-0.4, 0.4), min_size=6, max_size=6))
def test_inverse_kinematics_inverts_forward_kinematics(d: list[float]) -> None:
    q = IRB2000.home + np.asarray(d)
    target = model.forward_kinematics(q)
    q_back = inverse_kinematics(target, IRB2000.home)
    assert np.allclose(model.forward_kinematics(q_back), target, atol=1e-6)


def test_home_pose_points_the_tool_down_and_the_marker_at_the_cameras(cell: SimCell) -> None:
    cell.set_joints(cell.home_q)
    truth = cell.truth()
    tool = truth["tool_pose"]
    assert np.allclose(tool[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)  # approach axis down
    assert np.allclose(truth["marker_normal"], [1.0, 0.0, 0.0], atol=1e-9)
    centre = truth["marker_world"].mean(axis=0)
    assert np.linalg.norm(centre - [0.9, 0.0, 0.8]) < 0.02
    # the long side on top, dot 0 on the viewer's left (−y, seen from +x)
    w = truth["marker_world"]
    assert w[0, 2] > w[3, 2] and w[1, 2] > w[2, 2]
    assert w[0, 1] < w[1, 1] and w[3, 1] < w[2, 1]
    assert abs(w[1, 1] - w[0, 1]) > abs(w[2, 1] - w[3, 1])


def test_marker_dots_sit_inside_the_trapezoid_with_blue_around() -> None:
    lay = model.marker_layout()
    corners = lay.corners_uv
    assert corners[1, 0] - corners[0, 0] == pytest.approx(0.12)
    for dot in lay.dots_uv:
        for i in range(4):
            a, b = corners[i], corners[(i + 1) % 4]
            edge = (b - a) / np.linalg.norm(b - a)
            normal = np.array([-edge[1], edge[0]])  # outward for a clockwise polygon
            dist_inside = -float((dot - a) @ normal)
            assert dist_inside >= lay.dot_radius + IRB2000.dot_margin - 1e-12


# --- cameras: ground truth against the rendered pixels --------------------------------


def test_default_scene_shows_the_marker_in_every_camera_at_home() -> None:
    with SimCell.from_scene(None) as c:
        assert c.camera_names == ["left", "right"]
        assert np.allclose(c.joint_state()[0], c.home_q)
        truth = c.truth()
        for name in c.camera_names:
            img = c.render(name)
            assert img.shape == (480, 640, 3) and img.dtype == np.uint8
            assert truth["marker_in_view"][name]
            blobs, areas = red_blobs(img)
            for uv in truth["marker_px"][name]:
                d = np.linalg.norm(blobs - uv, axis=1)
                assert d.min() < 1.0, f"{name}: no red dot at {uv}"
                assert areas[np.argmin(d)] >= 10  # resolved: well over a few pixels
            # the dots sit on the blue trapezoid: blue around each dot
            for uv in truth["marker_px"][name]:
                x, y = np.round(uv).astype(int)
                patch = img[y - 6 : y + 7, x - 6 : x + 7].reshape(-1, 3).astype(int)
                blue = (patch[:, 0] > 120) & (patch[:, 1] < 80) & (patch[:, 2] < 80)
                assert blue.sum() >= 20


def test_truth_projections_agree_with_rendered_dot_centroids(cell: SimCell) -> None:
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(8):
        cell.set_joints(cell.home_q + rng.normal(0.0, 0.05, 6))
        truth = cell.truth()
        for name in cell.camera_names:
            blobs, _ = red_blobs(cell.render(name))
            uv = truth["marker_px"][name]
            for i in range(4):
                worst = max(worst, float(np.linalg.norm(blobs - uv[i], axis=1).min()))
    assert worst < 0.5


def _full_frame_and_windowed(c: SimCell, name: str) -> tuple[np.ndarray, np.ndarray, Any]:
    """The camera's image drawn the reference way (the moving layer over the whole frame)
    and the fast way (windows around the moving bodies), and the reference layer."""
    cam = c.renderer.camera(name)
    state = cam.rng.bit_generator.state  # the same dot jitter for both draws
    ref_layer = c.renderer.draw_moving(cam, full_frame=True)
    ref = compose(cam, ref_layer)
    cam.rng.bit_generator.state = state
    fast = c.renderer.render(name)
    return ref, fast, ref_layer


def _check_windowed_render_equals_full_frame(c: SimCell, q: np.ndarray) -> None:
    c.set_joints(np.clip(q, *c.joint_limits))
    for name in c.camera_names:
        ref, fast, layer = _full_frame_and_windowed(c, name)
        # The windows' off-axis projections round differently in the TinyRenderer's
        # float32: a pixel centre that lies on a triangle's edge (about 1 in 10⁷) may
        # fall to the other side. Elsewhere the images are the same, bit for bit.
        differ = (ref != fast).any(axis=2)
        assert differ.sum() <= 1e-4 * differ.size, f"{name}: {int(differ.sum())} pixels differ"
        for y, x in zip(*np.nonzero(differ), strict=True):
            around = ref[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2].reshape(-1, 3)
            assert len(np.unique(around, axis=0)) > 1, f"{name}: ({x}, {y}) is on no edge"
        # and the window is a true bound: nothing moving is drawn outside it
        cam = c.renderer.camera(name)
        moving = layer.depth < cam.static_depth
        win = c.renderer.moving_window(cam)
        if win is None:
            assert not moving.any()
        else:
            x0, y0, x1, y1 = win
            moving[y0:y1, x0:x1] = False
            assert not moving.any()


@settings(max_examples=12, deadline=None)
@given(st.lists(st.floats(-0.6, 0.6), min_size=6, max_size=6))
def test_windowed_render_equals_the_full_frame_render(cell: SimCell, d: list[float]) -> None:
    _check_windowed_render_equals_full_frame(cell, cell.home_q + np.array(d))


def test_windowed_render_equals_full_frame_at_640x480_with_noise_and_near_cameras() -> None:
    """Both default cameras (noisy left) at 640×480, plus a camera so close to the wrist
    that parts of the arm lie behind it and others leave the image."""
    near = {"name": "near", "position": [1.5, -0.3, 1.0], "look_at": [0.9, 0.0, 0.8], "fov_deg": 40}
    scene = load_scene(None)
    cams = [cam.model_dump(exclude_none=True) for cam in scene.cameras] + [near]
    with SimCell(parse_scene({"cameras": cams})) as c:
        rng = np.random.default_rng(3)
        for k in range(4):
            q = c.home_q + (rng.normal(0.0, 0.3, 6) if k else 0.0)
            _check_windowed_render_equals_full_frame(c, q)


def _supersampled_reference(c: SimCell, name: str) -> np.ndarray:
    """Camera ``name``'s image with the whole frame drawn at ``antialias``² samples per
    pixel and area-averaged: what the dot patches stand in for around each dot."""
    cam = c.renderer.camera(name)
    s = int(cam.config.antialias)
    pin = cam.pinhole
    sub = PinholeCamera(
        pin.width * s,
        pin.height * s,
        pin.focal_px * s,
        s * (pin.cx + 0.5) - 0.5,
        s * (pin.cy + 0.5) - 0.5,
        pin.pose,
        pin.near,
        pin.far,
    )
    big, depth = tiny_render(
        c.renderer.bodies.cid, sub.width, sub.height, cam.view, sub.projection_matrix()
    )
    size = (sub.width, sub.height)
    back = cv2.resize(cam.static_bgr, size, interpolation=cv2.INTER_NEAREST)
    back_d = cv2.resize(cam.static_depth, size, interpolation=cv2.INTER_NEAREST)
    back[depth < back_d] = big[depth < back_d]
    return cv2.resize(back, (pin.width, pin.height), interpolation=cv2.INTER_AREA)


def test_dot_patches_show_what_a_supersampled_frame_shows_around_each_dot() -> None:
    """Only the dots' neighbourhoods are supersampled: there the image is the whole frame
    supersampled (up to a sample that the off-axis windows round to the other side of an
    edge), and the dots' weighted centroids agree with it to 0.01 px."""
    with SimCell(parse_scene({"cameras": [LEFT, {**RIGHT, "noise_px": 0.3}]})) as c:
        rng = np.random.default_rng(5)
        for k in range(3):
            c.set_joints(
                np.clip(c.home_q + (rng.normal(0.0, 0.1, 6) if k else 0.0), *c.joint_limits)
            )
            for name in c.camera_names:
                cam = c.renderer.camera(name)
                state = cam.rng.bit_generator.state  # the same dot jitter for both draws
                fast = c.renderer.render(name)
                cam.rng.bit_generator.state = state
                c.renderer.sync_marker(cam)
                ref = _supersampled_reference(c, name)
                windows = c.renderer.dot_windows(cam)
                assert len(windows) == 4
                for x0, y0, x1, y1 in windows:
                    a = fast[y0:y1, x0:x1].astype(int)
                    b = ref[y0:y1, x0:x1].astype(int)
                    differ = (a != b).any(axis=2)
                    assert differ.mean() <= 0.05, f"{name}: {int(differ.sum())} pixels differ"
                    # one sample of s² flipped moves a pixel by at most 1/s² of the contrast
                    assert np.abs(a - b).max() <= 255 // int(cam.config.antialias) ** 2 + 1
                    ca, cb = _red_centroid(a), _red_centroid(b)
                    assert np.linalg.norm(ca - cb) < 0.01, f"{name}: centroid {ca} vs {cb}"


def _red_centroid(img: np.ndarray) -> np.ndarray:
    """The centroid (x, y; px in the window) of an image weighted by its redness R − B."""
    red = np.clip(img[:, :, 2] - img[:, :, 0], 0, None).astype(float)
    ys, xs = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    out: np.ndarray = np.array([(red * xs).sum(), (red * ys).sum()]) / red.sum()
    return out


def test_camera_pose_by_orbit_matches_position_and_focal_matches_fov() -> None:
    by_pos = parse_scene({"cameras": [LEFT]}).cameras[0]
    eye = np.array(LEFT["position"]) - np.array(LEFT["look_at"])
    dist = float(np.linalg.norm(eye))
    orbit = {
        "name": "left",
        "look_at": LEFT["look_at"],
        "distance": dist,
        "azimuth": math.degrees(math.atan2(eye[1], eye[0])),
        "elevation": math.degrees(math.asin(eye[2] / dist)),
        "focal_px": 240.0 / math.tan(math.radians(15.0)),
    }
    by_orbit = parse_scene({"cameras": [orbit]}).cameras[0]
    a, b = by_pos.pinhole(), by_orbit.pinhole()
    assert np.allclose(a.pose, b.pose, atol=1e-9)
    assert a.focal_px == pytest.approx(b.focal_px)


def test_any_number_of_cameras_and_resolutions() -> None:
    cams = [
        {**LEFT, "resolution": [320, 240]},
        {
            "name": "top",
            "position": [1.2, 0.0, 3.0],
            "look_at": [0.9, 0.0, 0.8],
            "fov_deg": 40,
            "resolution": [200, 160],
        },
        {"name": "side", "distance": 2.0, "azimuth": 80.0, "elevation": 20.0, "fov_deg": 35},
    ]
    with SimCell(parse_scene({"cameras": cams})) as c:
        assert c.camera_names == ["left", "top", "side"]
        assert c.render("top").shape == (160, 200, 3)
        assert c.render("left").shape == (240, 320, 3)
        truth = c.truth()
        assert all(truth["marker_in_view"][n] for n in ("left", "side"))
        with pytest.raises(ConfigError, match="no camera named"):
            c.render("nope")


def test_brightness_scales_the_image() -> None:
    dim = {**RIGHT, "name": "dim", "brightness": 0.5}
    with SimCell(parse_scene({"cameras": [RIGHT, dim]})) as c:
        full = c.render("right").astype(float)
        half = c.render("dim").astype(float)
        assert np.abs(half - np.round(full * 0.5)).max() <= 1.0


def test_noise_px_jitters_each_dot_by_about_that_much() -> None:
    noisy = {**RIGHT, "name": "noisy", "noise_px": 0.5}
    with SimCell(parse_scene({"cameras": [RIGHT, noisy]})) as c:
        truth = c.truth()
        offsets = {"right": [], "noisy": []}  # type: dict[str, list[np.ndarray]]
        for _ in range(30):
            for name in offsets:
                blobs, _ = red_blobs(c.render(name))
                for uv in truth["marker_px"][name]:
                    d = np.linalg.norm(blobs - uv, axis=1)
                    offsets[name].append(blobs[np.argmin(d)] - uv)
        # per dot and axis, over the frames
        still = np.array(offsets["right"]).reshape(30, 4, 2).std(axis=0)
        moving = np.array(offsets["noisy"]).reshape(30, 4, 2).std(axis=0)
        assert np.all(still < 1e-9)  # noise-free frames repeat exactly
        assert 0.35 < float(np.sqrt((moving**2).mean())) < 0.7
        assert np.all(moving > 0.15)


def test_clutter_boxes_are_rendered_in_their_colour() -> None:
    objects = [
        {
            "name": "bluebox",
            "kind": "clutter",
            "size_m": [0.08, 0.06, 0.05],
            "color": "blue",
            "position": [0.8, -0.25, 0.425],
        },
        {
            "name": "redbox",
            "kind": "clutter",
            "size_m": 0.05,
            "color": "red",
            "position": [1.0, 0.25, 0.425],
        },
    ]
    with SimCell(clean_scene(objects=objects)) as c:
        truth = c.truth()
        assert set(truth["clutter"]) == {"bluebox", "redbox"} and truth["dice"] == {}
        img = c.render("left")
        pin = c.camera_model("left")
        for name, channel in (("bluebox", 0), ("redbox", 2)):
            x, y = np.round(pin.project(truth["clutter"][name]["pose"][:3, 3])[0]).astype(int)
            bgr = img[y, x].astype(int)
            assert bgr[channel] > 120 and bgr[channel] > 2 * max(np.delete(bgr, channel))


# --- motion -------------------------------------------------------------------------


def _record(c: SimCell, seconds: float) -> np.ndarray:
    qs = []
    for _ in range(round(seconds / DT)):
        c.step(DT)
        qs.append(c.joint_state()[0])
    return np.array(qs)


def test_speed_and_acceleration_limits_are_honoured() -> None:
    with SimCell(clean_scene()) as c:
        lo, hi = c.joint_limits
        far = np.clip(c.home_q + np.radians([120, -60, -50, 190, -100, 190]), lo, hi)
        c.command(far)  # one huge set-point step
        qs = _record(c, 1.5)
        c.command(c.home_q)  # and reverse mid-flight
        qs = np.vstack([qs, _record(c, 2.5)])
        v = np.diff(qs, axis=0) / DT
        a = np.diff(v, axis=0) / DT
        assert np.all(np.abs(v) <= c.max_joint_speed * (1 + 1e-6))
        assert np.all(np.abs(a) <= c.max_joint_accel * (1 + 1e-6))
        # and the limits are reached on the long moves, not merely respected by a sluggish servo
        long_moves = [0, 3, 5]
        assert np.all(np.abs(v).max(axis=0)[long_moves] > 0.99 * c.max_joint_speed[long_moves])


def test_move_joints_takes_at_least_its_duration_and_arrives() -> None:
    with SimCell(clean_scene()) as c:
        target = c.home_q + np.radians([30, 10, -10, 45, 20, -60])
        t0 = c.time
        run(c.robot.move_joints(target, 0.2))  # far too short for the speed limits
        took = c.time - t0
        slowest = float(np.max(np.abs(target - c.home_q) / c.max_joint_speed))
        assert took >= slowest
        assert np.allclose(c.joint_state()[0], target, atol=1e-5)
        t1 = c.time
        run(c.robot.move_joints(target + 0.01, 3.0))  # a short move, slow on request
        assert c.time - t1 >= 3.0


def test_first_order_lag_has_its_time_constant() -> None:
    scene = clean_scene(robot={"time_constant_s": 0.05, "max_accel_deg_s2": [1e5] * 6})
    with SimCell(scene) as c:
        step = np.zeros(6)
        step[5] = math.radians(1.0)  # a small step: the limiter passes it at once
        c.command(c.home_q + step)
        c.advance_to(0.05)
        frac = (c.joint_state()[0][5] - c.home_q[5]) / step[5]
        assert frac == pytest.approx(1 - math.exp(-1.0), abs=0.03)


def test_instant_motion_jumps_to_the_set_point() -> None:
    with SimCell(clean_scene(robot={"motion": "instant"})) as c:
        target = c.home_q + np.radians([40, 5, 5, 90, -30, 120])
        c.command(target)
        c.step(DT)
        assert np.allclose(c.joint_state()[0], target)
        t0 = c.time
        run(c.robot.move_joints(c.home_q, 0.5))
        assert np.allclose(c.joint_state()[0], c.home_q)
        assert c.time - t0 == pytest.approx(0.5, abs=DT)


def test_cameras_render_at_the_exact_time_between_physics_steps() -> None:
    with SimCell(clean_scene()) as c:
        c.command(c.home_q + np.radians([60, 0, 0, 0, 0, 0]))
        c.advance_to(10 * DT)
        q10 = c.joint_state()[0][0]
        c.advance_to(10.5 * DT)
        q_half = c.joint_state()[0][0]
        assert c.truth()["time"] == pytest.approx(10.5 * DT)
        c.advance_to(11 * DT)
        q11 = c.joint_state()[0][0]
        assert q10 < q_half < q11
        with pytest.raises(ValueError, match="must not go back"):
            c.advance_to(5 * DT)


# --- determinism --------------------------------------------------------------------


def _session(seed: int) -> list[np.ndarray]:
    with SimCell.from_scene(None, seed=seed) as c:  # the default left camera is noisy
        images = [c.render("left"), c.render("right")]
        run(c.robot.move_joints(c.home_q + np.radians([5, 3, -4, 10, 8, -12]), 0.5))
        run(c.robot.set_gripper(True))
        c.advance_to(c.time + 0.3)
        images += [c.render("left"), c.render("right")]
        truth = c.truth()
        images.append(np.array([d["pose"] for d in truth["dice"].values()]))
        return images


def test_same_seed_gives_identical_images_and_state() -> None:
    a, b = _session(3), _session(3)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)
    c = _session(4)
    assert not np.array_equal(a[0], c[0])  # the noisy camera differs with the seed
    assert np.array_equal(a[1], c[1])  # the noise-free one does not


# --- the grasp ----------------------------------------------------------------------


def _go(c: SimCell, pose: np.ndarray) -> None:
    q = inverse_kinematics(pose, c.joint_state()[0])
    run(c.robot.move_joints(q, 0.5))


def _approach(c: SimCell, dice: str, dx: float = 0.0, dz: float = 0.0, yaw: float = 0.0) -> None:
    pose = c.truth()["dice"][dice]["pose"]
    centre = pose[:3, 3]
    dice_yaw = math.degrees(math.atan2(pose[1, 0], pose[0, 0]))
    _go(c, tool_down_over(centre + np.array([dx, 0.0, 0.12]), dice_yaw + yaw))
    _go(c, tool_down_over(centre + np.array([dx, 0.0, dz]), dice_yaw + yaw))


@pytest.mark.parametrize(
    ("dx", "dz", "yaw", "holds", "reason"),
    [
        (0.0, 0.0, 0.0, True, ""),
        (0.004, 0.0, 6.0, True, ""),
        (0.0, 0.003, -7.0, True, ""),
        (0.007, 0.0, 0.0, False, "mm from the grasp point"),
        (0.0, 0.0, 12.0, False, "from square to the fingers"),
        (0.0, 0.0, -10.0, False, "from square to the fingers"),
    ],
)
def test_grasp_forms_only_within_tolerance(
    dx: float, dz: float, yaw: float, holds: bool, reason: str
) -> None:
    with SimCell(clean_scene()) as c:
        _approach(c, "dice1", dx=dx, dz=dz, yaw=yaw)
        res = run(c.robot.set_gripper(True))
        assert res.closed and res.holding is holds
        assert reason in res.reason
        z0 = c.truth()["dice"]["dice1"]["pose"][2, 3]
        _go(c, c.truth()["tool_pose"] @ model.transform(None, (0.0, 0.0, -0.10)))
        z1 = c.truth()["dice"]["dice1"]["pose"][2, 3]
        if holds:
            assert z1 - z0 == pytest.approx(0.10, abs=0.003)
            assert c.truth()["gripper"]["holding"] == "dice1"
            state = run(c.robot.state())
            assert state.holding and state.gripper_closed
        else:
            assert abs(z1 - z0) < 0.002  # a miss leaves the dice on the table


def test_release_puts_the_dice_down_under_physics() -> None:
    with SimCell(clean_scene()) as c:
        _approach(c, "dice1")
        assert run(c.robot.set_gripper(True)).holding
        _go(c, c.truth()["tool_pose"] @ model.transform(None, (0.0, 0.0, -0.05)))
        assert c.truth()["dice"]["dice1"]["pose"][2, 3] > 0.465
        # a teleport carries the held dice along
        held = np.linalg.inv(c.truth()["tool_pose"]) @ c.truth()["dice"]["dice1"]["pose"]
        c.set_joints(c.joint_state()[0] + np.radians([3.0, -2.0, 2.0, 0.0, 0.0, 10.0]))
        c.step(DT)
        moved = np.linalg.inv(c.truth()["tool_pose"]) @ c.truth()["dice"]["dice1"]["pose"]
        assert np.allclose(moved, held, atol=1e-3)
        res = run(c.robot.set_gripper(False))
        assert not res.closed and not res.holding
        c.advance_to(c.time + 1.0)
        pose = c.truth()["dice"]["dice1"]["pose"]
        assert pose[2, 3] == pytest.approx(0.42, abs=0.002)  # fell 5 cm back onto the table
        tilt = math.degrees(math.acos(min(1.0, float(np.abs(pose[2, :3]).max()))))
        assert tilt < 3.0  # and lies flat on a face


def test_closing_on_nothing_says_so(cell: SimCell) -> None:
    cell.set_joints(cell.home_q)
    res = cell.set_gripper(True)
    assert res.closed and res.holding is False and res.reason == "nothing between the fingers"
    assert cell.truth()["gripper"]["opening_m"] == 0.0
    assert not cell.set_gripper(False).closed


# --- the driver interfaces ----------------------------------------------------------


def test_sim_robot_and_cameras_implement_the_interfaces(cell: SimCell) -> None:
    assert isinstance(cell.robot, RobotDriver)
    assert all(isinstance(cam, Camera) for cam in cell.cameras.values())
    caps = cell.robot.capabilities
    assert caps.streaming and caps.virtual_time and caps.gripper and caps.max_rate_hz == 240
    assert np.allclose(cell.robot.max_joint_speed, cell.max_joint_speed)


def test_state_stream_stop_and_limit_violations() -> None:
    with SimCell(clean_scene()) as c:
        r = c.robot
        run(r.connect())
        s0 = run(r.state())
        assert np.allclose(s0.q, c.home_q) and not s0.moving and s0.t == c.time
        bad = c.home_q.copy()
        bad[2] = math.radians(75.0)  # J3 beyond ±60°
        with pytest.raises(LimitViolation, match="J3"):
            run(r.move_joints(bad, 1.0))
        with pytest.raises(LimitViolation):
            run(r.stream(np.full(6, np.nan)))
        assert c.time == s0.t  # nothing moved, no time passed
        run(r.stream(c.home_q + 0.3))
        c.advance_to(c.time + 0.2)
        s1 = run(r.state())
        assert s1.moving and np.all(np.abs(s1.dq) > 0)
        run(r.stop())
        c.advance_to(c.time + 1.0)
        s2 = run(r.state())
        assert not s2.moving and np.allclose(s2.dq, 0.0)
        assert np.all(np.abs(s2.q - c.home_q)[:3] < 0.29)  # J1..J3 stopped short of the set-point
        run(r.close())
        with pytest.raises(DriverUnavailable):
            run(r.state())


def test_the_simulated_pendant_stops_the_arm_and_shows_in_the_state() -> None:
    with SimCell(_small_cams()) as c:
        r = c.robot
        s0 = run(r.state())
        ok = s0.controller
        assert (ok.e_stopped, ok.motors_on, ok.manual, ok.motion_possible) == (
            False,
            True,
            False,
            True,
        )
        assert ok.faults == () and ok.source == "simulated controller"
        run(r.stream(c.home_q + 0.3))
        c.advance_to(c.time + 0.2)
        assert run(r.state()).moving
        r.pendant.press_estop()
        c.advance_to(c.time + 1.0)
        s1 = run(r.state())
        assert not s1.moving and np.allclose(s1.dq, 0.0)
        assert s1.controller.e_stopped and s1.controller.motors_on is False
        assert s1.controller.faults == (
            ControllerFault.ESTOP,
            ControllerFault.MOTORS_OFF,
            ControllerFault.MOTION_IMPOSSIBLE,
        )
        run(r.stream(c.home_q))  # ignored: the controller takes no set-point
        c.advance_to(c.time + 0.5)
        assert np.allclose(run(r.state()).q, s1.q)
        with pytest.raises(DriverUnavailable, match="e-stop is engaged"):
            run(r.move_joints(c.home_q, 1.0))
        with pytest.raises(DriverUnavailable, match="release it first"):
            r.pendant.motors(True)
        r.pendant.release_estop()
        with pytest.raises(DriverUnavailable, match="drives are off"):
            run(r.move_joints(c.home_q, 1.0))
        r.pendant.motors(True)
        r.pendant.set_manual(True)
        s2 = run(r.state())
        assert s2.controller.manual and s2.controller.motion_possible
        run(r.move_joints(c.home_q, 1.0))
        assert np.allclose(run(r.state()).q, c.home_q, atol=1e-4)
        r.pendant.set_error(4711)
        assert run(r.state()).controller.faults == (
            ControllerFault.CONTROLLER_ERROR,
            ControllerFault.MOTION_IMPOSSIBLE,
        )
        assert run(r.state()).controller.error_code == 4711


def test_drives_going_off_mid_move_end_the_move_with_driver_unavailable() -> None:
    with SimCell(_small_cams()) as c:
        r = c.robot

        async def main() -> None:
            move = asyncio.ensure_future(r.move_joints(c.home_q + 0.4, 3.0))
            await asyncio.sleep(0)  # the move has started and advances the clock
            r.pendant.motors(False)
            with pytest.raises(DriverUnavailable, match="drives are off"):
                await move

        run(main())
        q = run(r.state()).q
        assert not np.allclose(q, c.home_q + 0.4, atol=1e-3)  # it stopped short


def test_camera_capture_gives_frames_on_the_cell_clock(cell: SimCell) -> None:
    cam = cell.cameras["left"]
    assert cam.resolution == (640, 480) and cam.rate_hz == 30.0
    f0 = cam.capture()
    cell.step(1 / 30)
    f1 = cam.capture()
    assert isinstance(f0, Frame) and f0.camera == "left"
    assert (f0.seq, f1.seq) == (f1.seq - 1, f0.seq + 1)
    assert f1.t_capture - f0.t_capture == pytest.approx(1 / 30)
    assert f1.image.shape == (480, 640, 3) and f1.image.dtype == np.uint8


@pytest.mark.serial  # paced to the wall clock
def test_realtime_pacing_follows_the_wall_clock() -> None:
    scene = parse_scene({"cameras": [{**LEFT, "rate_hz": 20, "resolution": [160, 120]}]})
    with SimCell(scene, pacing="realtime") as c:
        assert not c.robot.capabilities.virtual_time
        cam = c.cameras["left"]
        w0 = time.monotonic()
        frames = [cam.capture() for _ in range(4)]
        wall = time.monotonic() - w0
        gaps = np.diff([f.t_capture for f in frames])
        assert np.all(gaps >= 1 / 20 - 0.005)  # paced to rate_hz, never faster
        assert wall >= 3 / 20 - 0.005
        assert c.time >= frames[-1].t_capture  # the clock went on after the last frame


def _small_cams() -> SceneConfig:
    return parse_scene({"cameras": [{**LEFT, "rate_hz": 10, "resolution": [160, 120]}]})


@pytest.mark.serial  # paced to the wall clock
def test_realtime_physics_steps_on_its_own_as_wall_time_passes() -> None:
    # a robot's servo does not wait for someone to read its joints
    with SimCell(_small_cams(), pacing="realtime") as c:
        steps0 = c.physics.steps
        time.sleep(0.2)  # nothing is asked of the cell meanwhile
        stepped = c.physics.steps - steps0
        assert 0.15 * PHYSICS_HZ <= stepped <= 0.3 * PHYSICS_HZ
        assert c.time == pytest.approx(time.monotonic() - c.wall_origin, abs=0.05)
        c.close()
        after = c.physics.steps
        time.sleep(0.05)
        assert c.physics.steps == after  # the physics thread stopped with the cell


@pytest.mark.serial  # paced to the wall clock
def test_realtime_streaming_reads_and_commands_the_arm_without_stepping_it() -> None:
    """In realtime pacing ``state()`` reads what the physics thread published, moved on
    to now, and ``stream`` hands the set-point to its next step: the same arm as the
    cell's locked read, a set-point that moves it, a stop that drops a streamed one, and
    a set-point beyond the limits refused before anything moves."""
    with SimCell(_small_cams(), pacing="realtime") as c:
        robot = c.robot
        goal = c.home_q + np.radians([4.0, -2.0, 2.0, 5.0, 3.0, 6.0])
        run(robot.stream(goal))
        time.sleep(0.1)
        for _ in range(20):  # moving: the lock-free read is the locked one, to a step
            js = run(robot.state())
            q_locked, dq_locked = c.joint_state()
            step_deg = np.degrees(np.abs(dq_locked)) * 2 * DT + 1e-6
            assert js.moving
            assert np.all(np.abs(np.degrees(js.q - q_locked)) <= step_deg)
            time.sleep(0.003)
        deadline = time.monotonic() + 5.0
        while run(robot.state()).moving and time.monotonic() < deadline:
            time.sleep(0.02)
        js = run(robot.state())
        assert not js.moving and np.allclose(js.q, goal, atol=1e-6)
        # a streamed set-point, then a stop at once: the arm holds near where it was
        far = goal + np.radians([20.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        run(robot.stream(far))
        run(robot.stop())
        time.sleep(0.3)
        assert np.degrees(abs(run(robot.state()).q[0] - goal[0])) < 1.0
        hi = c.joint_limits[1]
        with pytest.raises(LimitViolation):
            run(robot.stream(np.where(np.arange(6) == 0, hi + 0.1, goal)))
        time.sleep(0.05)
        assert np.degrees(abs(run(robot.state()).q[0] - goal[0])) < 1.0


def test_cells_are_independent_and_close_cleanly() -> None:
    a = SimCell(clean_scene())
    b = SimCell(clean_scene())
    a.set_joints(a.home_q + 0.2)
    assert np.allclose(b.joint_state()[0], b.home_q)
    a.close()
    with pytest.raises(DriverUnavailable):
        a.render("left")
    assert b.render("left").shape == (480, 640, 3)
    b.close()
    a.close()  # twice is fine


# --- bad scenes ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("scene", "key", "words"),
    [
        ({"camera": []}, "camera", "unknown key"),
        ({"cameras": [{**LEFT, "fov": 30}]}, "cameras[0].fov", "unknown key"),
        ({"cameras": [{**LEFT, "fov_deg": 170}]}, "cameras[0].fov_deg", "less than or equal"),
        ({"cameras": [{**LEFT, "resolution": [8, 8]}]}, "cameras[0].resolution[0]", "greater"),
        ({"cameras": [{**LEFT, "noise_px": -1}]}, "cameras[0].noise_px", "greater"),
        ({"cameras": [{**LEFT, "look_at": [5.0, -0.96, 1.3]}]}, "cameras[0]", "looks away"),
        (
            {
                "cameras": [
                    {
                        "name": "x",
                        "distance": 2.5,
                        "azimuth": 180,
                        "elevation": 10,
                        "look_at": [4.0, 0.0, 0.8],
                    }
                ]
            },
            "cameras[0]",
            "looks away",
        ),
        ({"cameras": [LEFT, LEFT]}, "cameras", "unique"),
        (
            {"objects": [{"name": "d", "kind": "dice", "position": [2.0, 0.0, 0.42]}]},
            "objects[0].position",
            "off the table",
        ),
        (
            {"objects": [{"name": "d", "kind": "dice", "position": [0.9, 0.0, 0.3]}]},
            "objects[0].position",
            "inside the table",
        ),
        (
            {"objects": [{"name": "d", "kind": "dice", "position": [0.86, 0.0, 0.7]}]},
            "objects[0].position",
            "inside the robot",
        ),
        (
            {"objects": [{"name": "d", "kind": "dice", "size_m": 0.2, "position": [0.9, 0, 0.6]}]},
            "objects[0].size_m",
            "does not fit the gripper",
        ),
        (
            {
                "objects": [
                    {
                        "name": "d",
                        "kind": "dice",
                        "size_m": [0.04, 0.04, 0.05],
                        "position": [0.9, 0, 0.5],
                    }
                ]
            },
            "objects[0]",
            "cube",
        ),
        (
            {"objects": [{"name": "d", "kind": "ball", "position": [0.9, 0, 0.5]}]},
            "objects[0].kind",
            "dice",
        ),
        ({"objects": [], "table": {"position": [0.3, 0.0]}}, "table.position", "robot's base"),
        ({"robot": {"motion": "teleport"}}, "robot.motion", "dynamic"),
        ({"robot": {"time_constant_s": 5}}, "robot.time_constant_s", "less than"),
    ],
)
def test_bad_scenes_name_the_key_and_the_reason(
    scene: dict[str, Any], key: str, words: str
) -> None:
    with pytest.raises(ConfigError) as info:
        parse_scene(scene)
    assert info.value.details["key"] == key
    assert info.value.message.startswith(key + ":")
    assert words in info.value.message
    assert info.value.code == "VALIDATION_ERROR"


def test_scene_files_load_and_bad_files_are_refused(tmp_path: Path) -> None:
    design = tmp_path / "cell.yaml"
    design.write_text(
        "robot: {driver: sim}\n"
        "cameras:\n"
        "  - {name: left, source: sim, position: [3.2, -0.96, 1.3], look_at: [0.9, 0, 0.8],\n"
        "     fov_deg: 30, resolution: [640, 480], rate_hz: 30, noise_px: 0.1}\n"
        "objects:\n"
        "  - {name: dice1, kind: dice, size_m: 0.04, color: green, position: [0.9, -0.3, 0.42]}\n"
        "control: {rate_hz: 50, gains: {p: 4.0}, stale_ms: 150}\n"
        "api: {host: 127.0.0.1, port: 8000}\n",
        encoding="utf-8",
    )
    scene = load_scene(design)
    assert [c.name for c in scene.cameras] == ["left"] and scene.cameras[0].noise_px == 0.1
    assert [o.name for o in scene.objects] == ["dice1"]
    assert scene.table == SceneConfig().table  # what the file leaves out is the default
    with SimCell.from_scene(design) as c:
        assert c.camera_names == ["left"] and list(c.truth()["dice"]) == ["dice1"]
    broken = tmp_path / "broken.yaml"
    broken.write_text("cameras: [\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid YAML at line"):
        load_scene(broken)
    with pytest.raises(ConfigError, match="cannot be read"):
        load_scene(tmp_path / "missing.yaml")
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_scene(listy)


def test_default_scene_is_the_thesis_set_up() -> None:
    scene = SceneConfig()
    assert [o.kind for o in scene.objects] == ["dice"] * 3
    left, right = (c.pinhole() for c in scene.cameras)
    tool = np.array([0.9, 0.0, 0.8])
    for cam in (left, right):
        assert np.linalg.norm(cam.pose[:3, 3] - tool) == pytest.approx(2.5, abs=0.1)
    a, b = left.pose[:3, 3] - tool, right.pose[:3, 3] - tool
    angle = math.degrees(math.acos(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))
    assert angle == pytest.approx(45.0, abs=2.0)


# --- the command line ---------------------------------------------------------------


def test_cli_snapshot_writes_one_png_per_camera(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "tools.cli", "sim", "snapshot", "--out", str(tmp_path / "snap")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    for name in ("left", "right"):
        img = cv2.imread(str(tmp_path / "snap" / f"{name}.png"))
        assert img is not None and img.shape == (480, 640, 3)
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "cameras: [{name: a, position: [3, 0, 1], look_at: [5, 0, 1]}]\n", encoding="utf-8"
    )
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "sim",
            "snapshot",
            "--scene",
            str(bad),
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "looks away from the robot" in out.stderr


def test_bench_sim_is_registered_and_prints_figures(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from tools.bench import BENCHMARKS

    assert BENCHMARKS["sim"] == "tools.sim:bench_sim"
    from tools import sim as tools

    # the figures, each from fewer renders than the benchmark's (its numbers are not checked)
    monkeypatch.setattr(
        tools, "_renders_per_s", partial(tools._renders_per_s, batches=1, per_batch=10)
    )
    monkeypatch.setattr(
        tools, "_frame_split_ms", partial(tools._frame_split_ms, poses=3, repeats=2)
    )
    figures = tools.bench_sim()
    split = {
        f"{k}_ms_{res}"
        for k in ("moving", "patch", "total", "full_frame")
        for res in ("320x240", "640x480")
    }
    rates = {"renders_per_s_320x240", "renders_per_s_640x480", "physics_steps_per_s"}
    assert set(figures) == rates | split
    assert all(v > 0 for v in figures.values())
    out = capsys.readouterr().out
    assert "renders/s at 640×480" in out and "dot patches" in out


def test_a_scene_round_trips_through_a_plain_dict() -> None:
    scene = SceneConfig()
    data = scene.model_dump()
    data["world"]["objects"].append(
        {
            "name": "box",
            "kind": "clutter",
            "size_m": 0.05,
            "color": "blue",
            "position": [1.2, 0.5, 0.425],
        }
    )
    again = parse_scene(data)
    assert again.cameras == scene.cameras and again.objects[:3] == scene.objects
    assert again.objects[3].color == (0.10, 0.20, 0.90)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).filter(
        lambda v: float(np.linalg.norm(v)) > 1e-3
    ),
    st.floats(0.0, 30.0),
    st.integers(0, 23),
)
def test_squareness_is_the_angle_to_the_nearest_cube_symmetry(
    axis: list[float], angle_deg: float, k: int
) -> None:
    from scipy.spatial.transform import Rotation

    tilt = Rotation.from_rotvec(np.asarray(axis) / np.linalg.norm(axis) * math.radians(angle_deg))
    r = tilt.as_matrix() @ CUBE_ROTATIONS[k]
    ang, sym = squareness_deg(r)
    assert ang == pytest.approx(angle_deg, abs=1e-6)
    assert np.allclose(sym, CUBE_ROTATIONS[k])


def test_joint_state_is_what_pybullet_holds_through_steps_presents_and_teleports() -> None:
    # joint_state() answers without calling pybullet; it must never differ from it
    with SimCell(clean_scene()) as c:
        ph, rob, cid = c.physics, c.bodies.robot, c.bodies.cid

        def pybullet_state() -> tuple[np.ndarray, np.ndarray]:
            states = p.getJointStates(rob.body, rob.arm, physicsClientId=cid)
            return np.array([s[0] for s in states]), np.array([s[1] for s in states])

        def same() -> None:
            q, dq = c.joint_state()
            q_pb, dq_pb = pybullet_state()
            np.testing.assert_allclose(q, q_pb, atol=1e-12)
            np.testing.assert_allclose(dq, dq_pb, atol=1e-12)

        same()
        ph.start_move(c.home_q + np.radians([10, -5, 5, 20, 10, 15]), 0.5)
        for _ in range(40):
            c.step(DT)
            same()
        c.advance_to(c.time + DT / 3)  # off the grid: the arm is presented in between
        same()
        assert np.any(c.joint_state()[1] != 0.0)  # moving: the velocities count too
        c.set_joints(c.home_q + 0.1)
        same()
        q, _ = c.joint_state()
        q[0] += 1.0  # a copy: the caller cannot change the cell's state
        same()


@pytest.mark.serial  # paced to the wall clock
def test_realtime_state_never_serves_a_stale_or_overtaken_publication() -> None:
    """A teleport is seen by the very next read, not one step later; and with the physics
    thread stopped (a starved one), a read steps the cell itself to now."""
    with SimCell(_small_cams(), pacing="realtime") as c:
        time.sleep(0.05)
        q2 = c.home_q + np.radians([3.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        c.set_joints(q2)
        assert np.allclose(run(c.robot.state()).q, q2, atol=1e-9)
        c._stop_stepping.set()  # the physics thread starves
        time.sleep(0.1)
        steps = c.physics.steps
        js = run(c.robot.state())
        assert c.physics.steps > steps  # the read stepped the cell itself
        assert js.t == pytest.approx(time.monotonic() - c.wall_origin, abs=0.01)
        assert np.allclose(js.q, q2, atol=1e-9) and not js.moving
