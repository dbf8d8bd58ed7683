"""Realtime pacing renders in worker processes (virtual time may too): same images, clean
failure, no leaks."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.core.errors import DriverUnavailable
from drivers.sim import SimCell, inverse_kinematics, parse_scene
from drivers.sim.timing import DT

pytestmark = pytest.mark.serial  # realtime pacing: render workers on the wall clock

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
    with SimCell(scene) as local, SimCell(scene, render_workers=True) as remote:
        assert set(remote.render_workers) == {"left", "right"} and not local.render_workers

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


def test_virtual_time_with_workers_renders_the_same_frames_side_by_side() -> None:
    # robot.render_workers: each moment's cameras are prepared (their workers start), then
    # captured; the frames are those of an in-process cell, noise included
    scene = parse_scene(
        {
            "cameras": [
                _camera("left", -0.96, [320, 240], noise_px=0.3),
                _camera("right", 0.96, [320, 240]),
            ]
        }
    )
    with SimCell(scene) as local, SimCell(scene, render_workers=True) as both:
        assert set(both.render_workers) == {"left", "right"} and not local.render_workers
        rng = np.random.default_rng(5)
        for k in range(6):
            q = local.home_q + rng.normal(0.0, 0.05, 6)
            for c in (local, both):
                c.command(q)
                c.advance_to(c.time + 0.1)
            if k % 2:  # and without a prepare: rendered on demand
                for name in ("left", "right"):
                    both.prepare(name)
            for name in ("left", "right"):
                a, b = local.capture(name), both.capture(name)
                assert b[1] == a[1] and np.array_equal(a[0], b[0]), f"{name} differs at {k}"
        # a frame prepared before the world changed is not the one captured after
        both.prepare("right")
        for c in (local, both):
            c.set_joints(c.home_q)
        assert np.array_equal(local.capture("right")[0], both.capture("right")[0])
        assert not both.render_workers["right"].pending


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


def test_a_triggered_camera_exposes_the_next_frames_while_one_is_in_flight() -> None:
    """delay_ms 300 beyond a 33 ms trigger spacing: each frame after the first is exposed
    before the one ahead of it reaches the host (a camera that waited for each frame
    would expose the next only after it), is handed out no earlier than its arrival, and
    frames come in order."""
    from cell.runtime.pipeline import TickAlignedTrigger, TriggerSchedule

    scene = parse_scene({"cameras": [_camera("left", -0.96, [160, 120], delay_ms=300)]})
    with SimCell(scene, pacing="realtime") as c:
        cam = c.cameras["left"]

        def now() -> float:
            return time.monotonic() - c.wall_origin

        schedule = TriggerSchedule(TickAlignedTrigger(30.0, 0.01), now)
        got = []
        for _ in range(4):
            frame = cam.capture_triggered(schedule)
            got.append((frame, now()))
        for frame, handed in got:
            assert frame.t_arrival is not None and handed >= frame.t_arrival
            assert frame.t_arrival >= frame.t_capture + 0.3 - 1e-9
        assert [f.seq for f, _ in got] == [0, 1, 2, 3]
        for (a, _), (b, _) in itertools.pairwise(got):
            assert a.t_arrival is not None and b.t_capture < a.t_arrival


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
        worker = c.render_workers["left"]
        os.kill(worker.pid, signal.SIGKILL)
        worker.process.wait(timeout=10)
        with pytest.raises(DriverUnavailable, match=r"'left'.*render worker .* killed by signal 9"):
            left.capture()
        with pytest.raises(DriverUnavailable, match="killed"):  # and stays so
            c.render("left")
        assert right.capture().image.shape == (120, 160, 3)  # the other camera carries on


def _memfds() -> dict[int, str]:
    """The render workers' memfds this process holds open (Linux), by descriptor (the
    mmap holds a second one): so that a cell still open elsewhere in the process, with
    cameras of the same names, does not hide this test's."""
    out = {}
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            target = os.readlink(f"/proc/self/fd/{fd}")
            if target.startswith("/memfd:sim-render-"):
                out[int(fd)] = target
    return out


def test_close_stops_the_workers_and_frees_their_memory() -> None:
    scene = parse_scene(
        {
            "cameras": [
                _camera("left", -0.96, [160, 120]),
                _camera("right", 0.96, [160, 120]),
            ]
        }
    )
    before = _memfds()
    c = SimCell(scene, pacing="realtime")
    workers = c.render_workers
    assert all(w.alive for w in workers.values())
    now = _memfds()
    held = {fd: name for fd, name in now.items() if before.get(fd) != name}
    # one shared image buffer per camera
    assert {n.split()[0] for n in held.values()} == {
        "/memfd:sim-render-left",
        "/memfd:sim-render-right",
    }
    c.cameras["left"].close()  # a camera's close stops its own worker only
    assert workers["left"].exitcode == 0 and not workers["left"].alive
    assert workers["right"].alive
    with pytest.raises(DriverUnavailable, match="closed"):
        c.render("left")
    c.close()
    for w in workers.values():
        assert w.exitcode == 0 and not w.alive  # stopped, not killed
    after = _memfds()
    assert [fd for fd in held if after.get(fd) == held[fd]] == []  # the buffers are let go of
    with pytest.raises(DriverUnavailable):
        c.render("right")
    c.close()  # twice is fine


_SCRIPT = """
import sys
sys.path.insert(0, {root!r})  # as pytest or an IDE would: the package is not installed
print("IMPORTED")
from drivers.sim import SimCell, parse_scene

def run():
    cams = [{{"name": "c", "position": [3.2, 0.0, 1.3], "resolution": [64, 48]}}]
    with SimCell(parse_scene({{"cameras": cams}}), pacing="realtime") as cell:
        print("RENDERED", cell.render("c").shape, sorted(cell.render_workers))
"""


@pytest.mark.parametrize("guarded", [False, True])
def test_a_script_starts_a_realtime_cell_without_being_rerun(tmp_path: Path, guarded: bool) -> None:
    # multiprocessing's spawn re-runs the parent's script in each worker: an unguarded one
    # fails, a guarded one prints IMPORTED once per worker. The workers run a main module
    # of their own, and find the package from another directory without PYTHONPATH.
    script = tmp_path / "script.py"
    body = _SCRIPT.format(root=str(ROOT))
    body += 'if __name__ == "__main__":\n    run()\n' if guarded else "run()\n"
    script.write_text(body, encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("IMPORTED") == 1, out.stdout
    assert out.stdout.count("RENDERED") == 1 and "(48, 64, 3) ['c']" in out.stdout


def _gone(pid: int) -> bool:
    """Whether process ``pid`` has ended (no such process, or a zombie nobody reaped)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text(encoding="utf-8")
    except (FileNotFoundError, ProcessLookupError):
        return True
    return "\nState:\tZ" in status


def test_workers_end_when_their_controller_is_killed(tmp_path: Path) -> None:
    # SIGKILL runs no clean-up at all: the workers see their pipe close and stop
    script = tmp_path / "controller.py"
    script.write_text(
        textwrap.dedent(
            """
            import sys, time
            from drivers.sim import SimCell, parse_scene
            cams = [{"name": n, "position": [3.2, y, 1.3], "resolution": [64, 48]}
                    for n, y in (("a", -0.5), ("b", 0.5))]
            cell = SimCell(parse_scene({"cameras": cams}), pacing="realtime")
            print(*(w.pid for w in cell.render_workers.values()), flush=True)
            time.sleep(60)
            """
        ),
        encoding="utf-8",
    )
    with subprocess.Popen(
        [sys.executable, str(script)],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        text=True,
    ) as proc:
        try:
            assert proc.stdout is not None
            pids = [int(x) for x in proc.stdout.readline().split()]
            assert len(pids) == 2 and not any(_gone(pid) for pid in pids)
        finally:
            proc.kill()
            proc.wait(timeout=10)
    deadline = time.monotonic() + 10.0
    while not all(_gone(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(_gone(pid) for pid in pids)


def test_the_worker_main_module_refuses_a_bad_command_line() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "drivers.sim.render_main"],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "usage: python -m drivers.sim.render_main" in out.stderr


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
        assert set(rt.capture_leads()) == {"left", "right"}  # the bench prints them
        procs = dict(sim.render_workers)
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
        assert not any(w.alive for w in procs.values())
        assert procs["right"].exitcode == 0

    asyncio.run(scenario())


def test_a_render_after_an_uncollected_submit_returns_its_own_frame() -> None:
    """A frame submitted and never collected (a triggered capture given up) does not
    answer the next blocking render: that render shows its own snapshot."""
    scene = parse_scene({"cameras": [_camera("left", -0.96, [160, 120])]})
    with SimCell(scene, pacing="realtime") as c:
        worker = c.render_workers["left"]
        home = c.renderer.snapshot()
        moved = np.frombuffer(home, dtype=np.float64).copy()
        moved[0] += 0.5  # J1 turned: the arm is drawn elsewhere
        expected = worker.render(moved.tobytes())
        worker.submit(home)
        assert worker.pending
        got = worker.render(moved.tobytes())
        assert not worker.pending
        np.testing.assert_array_equal(got, expected)
