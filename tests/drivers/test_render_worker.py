"""Realtime pacing renders in worker processes: same images, clean failure, no leaks."""

from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import sys
import textwrap
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.core.errors import DriverUnavailable
from drivers.sim import SimCell, inverse_kinematics, parse_scene
from drivers.sim.cell import DT

ROOT = Path(__file__).resolve().parents[2]


def _camera(name: str, y: float, resolution: list[int], **extra: Any) -> dict[str, Any]:
    return {
        "name": name,
        "position": [3.2, y, 1.3],
        "look_at": [0.9, 0.0, 0.8],
        "fov_deg": 30,
        "resolution": resolution,
        **extra,
    }


def _tool_down_over(pos: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    t = np.eye(4)
    t[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
    t[:3, 3] = pos
    return t


def _drive(c: SimCell, q: np.ndarray, duration: float = 0.4) -> None:
    """A point-to-point move run on the cell's own clock, whatever its pacing."""
    c.start_move(q, duration)
    while not c.move_done():
        c.step(DT)


def _grasp_and_lift(c: SimCell) -> None:
    """Tool onto dice1, close (the grasp forms), lift it 8 cm."""
    pose = c.truth()["dice"]["dice1"]["pose"]
    yaw = math.atan2(pose[1, 0], pose[0, 0])
    above = _tool_down_over(pose[:3, 3] + np.array([0.0, 0.0, 0.10]), yaw)
    on = _tool_down_over(pose[:3, 3], yaw)
    _drive(c, inverse_kinematics(above, c.joint_state()[0]))
    _drive(c, inverse_kinematics(on, c.joint_state()[0]))
    assert c.set_gripper(True).holding
    _drive(c, inverse_kinematics(above, c.joint_state()[0]))


def test_worker_images_are_identical_to_in_process_renders() -> None:
    # left: 640×480 with dot noise (its generator is drawn once per frame in both
    # processes); right: 320×240, brighter
    scene = parse_scene(
        {
            "cameras": [
                _camera("left", -0.96, [640, 480], noise_px=0.3),
                _camera("right", 0.96, [320, 240], brightness=1.4),
            ]
        }
    )
    with SimCell(scene) as local, SimCell(scene, pacing="realtime") as remote:
        assert set(remote._renderers) == {"left", "right"} and not local._renderers

        def same(what: str) -> None:
            for name in ("left", "right"):
                a, b = local.render(name), remote.render(name)
                assert a.shape == b.shape and a.dtype == b.dtype == np.uint8
                assert np.array_equal(a, b), f"{name} differs {what}"

        same("at home")
        for c in (local, remote):
            c.set_joints(c.home_q + np.radians([6.0, -4.0, 5.0, 20.0, 10.0, -15.0]))
        same("after a teleport")
        for c in (local, remote):
            c.command(c.home_q)
            c.advance_to(c.time + 7.4 * DT)  # between two physics steps: the arm is interpolated
        same("between physics steps")
        for c in (local, remote):
            _grasp_and_lift(c)
        assert remote.truth()["gripper"]["holding"] == "dice1"
        same("holding a lifted dice")
        for c in (local, remote):
            c.set_gripper(False)
            c.advance_to(c.time + 0.5)  # the dice falls back under physics
        same("after the release")
        for c in (local, remote):
            c.set_covered("right", True)
        same("with a covered lens")
        assert not remote.render("right").any()


def test_worker_frames_carry_the_snapshot_time() -> None:
    scene = parse_scene({"cameras": [_camera("left", -0.96, [160, 120], rate_hz=50)]})
    with SimCell(scene, pacing="realtime") as c:
        cam = c.cameras["left"]
        frames = [cam.capture() for _ in range(3)]
        assert [f.seq for f in frames] == [0, 1, 2]
        assert all(f.image.shape == (120, 160, 3) for f in frames)
        assert np.all(np.diff([f.t_capture for f in frames]) >= 1 / 50 - 0.005)
        assert frames[-1].t_capture <= c.time


def test_a_triggered_frame_is_exposed_at_the_time_asked() -> None:
    scene = parse_scene({"cameras": [_camera("left", -0.96, [160, 120])]})
    with SimCell(scene, pacing="virtual") as v:
        assert not v.cameras["left"].triggerable
        with pytest.raises(NotImplementedError):
            v.cameras["left"].capture_at(0.0)
    with SimCell(scene, pacing="realtime") as c:
        cam = c.cameras["left"]
        assert cam.triggerable
        first = cam.capture_at(0.0)
        due = first.t_capture + 0.05
        frame = cam.capture_at(due)
        assert frame.seq == first.seq + 1
        assert frame.t_capture >= due  # never before the trigger
        assert frame.image.shape == (120, 160, 3)


def test_a_killed_worker_makes_capture_raise_driver_unavailable() -> None:
    scene = parse_scene(
        {
            "cameras": [
                _camera("left", -0.96, [160, 120], rate_hz=60),
                _camera("right", 0.96, [160, 120], rate_hz=60),
            ]
        }
    )
    with SimCell(scene, pacing="realtime") as c:
        left, right = c.cameras["left"], c.cameras["right"]
        left.capture()
        proc = c._renderers["left"].process
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(timeout=10)
        with pytest.raises(DriverUnavailable, match=r"'left'.*render worker .* killed by signal 9"):
            left.capture()
        with pytest.raises(DriverUnavailable, match="killed"):  # and stays so
            c.render("left")
        assert right.capture().image.shape == (120, 160, 3)  # the other camera carries on


def test_close_stops_the_workers_and_frees_their_memory() -> None:
    scene = parse_scene(
        {
            "cameras": [
                _camera("left", -0.96, [160, 120]),
                _camera("right", 0.96, [160, 120]),
            ]
        }
    )
    c = SimCell(scene, pacing="realtime")
    workers = dict(c._renderers)
    names = {cam: w._shm.name for cam, w in workers.items() if w._shm is not None}
    assert len(names) == 2 and all(w.process.is_alive() for w in workers.values())
    c.cameras["left"].close()  # a camera's close stops its own worker only
    assert workers["left"].process.exitcode == 0
    assert workers["right"].process.is_alive()
    with pytest.raises(DriverUnavailable, match="closed"):
        c.render("left")
    c.close()
    for w in workers.values():
        assert not w.process.is_alive() and w.process.exitcode == 0  # stopped, not killed
    for name in names.values():
        with pytest.raises(FileNotFoundError):
            SharedMemory(name=name)
    with pytest.raises(DriverUnavailable):
        c.render("right")
    c.close()  # twice is fine


def test_a_script_without_a_main_guard_starts_a_realtime_cell(tmp_path: Path) -> None:
    # spawn would re-run an unguarded script in each worker; the workers must not need it
    script = tmp_path / "unguarded.py"
    script.write_text(
        textwrap.dedent(
            """
            from drivers.sim import SimCell, parse_scene
            cams = [{"name": "c", "position": [3.2, 0.0, 1.3], "resolution": [64, 48]}]
            with SimCell(parse_scene({"cameras": cams}), pacing="realtime") as cell:
                print("RENDERED", cell.render("c").shape)
            """
        ),
        encoding="utf-8",
    )
    out = subprocess.run(
        [sys.executable, str(script)],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("RENDERED") == 1 and "(48, 64, 3)" in out.stdout


def test_the_wall_time_runtime_sees_a_dead_worker_and_close_stops_them_all(
    tmp_path: Path,
) -> None:
    from cell.config import parse_config
    from cell.runtime.coordinator import build_runtime

    cfg = parse_config(
        {
            "store": {"path": str(tmp_path / "cell.db")},
            "robot": {"time": "wall"},
            "cameras": [
                _camera("left", -0.96, [160, 120]),
                _camera("right", 0.96, [160, 120]),
            ],
        }
    )
    cell = build_runtime(cfg)
    rt, sim = cell.runtime, cell.world
    assert sim is not None

    async def scenario() -> None:
        await rt.start()
        # simulated cameras take a trigger: their exposures are timed to the loop's ticks
        assert all(w.trigger is not None for w in rt._workers)
        procs = {name: w.process for name, w in sim._renderers.items()}
        os.kill(procs["left"].pid, signal.SIGKILL)
        left = next(w for w in rt._workers if w.camera == "left")
        for _ in range(200):  # the capture thread meets the dead worker within a frame or two
            if left.capture_errors:
                break
            await asyncio.sleep(0.05)
        assert left.capture_errors and "render worker" in (left.last_error or "")
        right = next(w for w in rt._workers if w.camera == "right")
        assert right.capture_errors == 0
        await rt.close()
        assert not any(p.is_alive() for p in procs.values())
        assert procs["right"].exitcode == 0

    asyncio.run(scenario())
