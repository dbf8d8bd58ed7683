"""The dice tower and pick-and-place jobs on the simulated cell, on virtual time.

The tests play the operator: they teach the two poses at the stand-in's joints and judge
the result from the simulator's truth. The jobs see only the images. The default scene's
calibration is the session's (``calibrated_db``); the other scenes, each calibrated on its
own, are in test_tower_scenes.py.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.runtime.coordinator import CellRuntime
from cell.runtime.store import JobRecord
from tasks.registry import start_task
from tests.tasks.towercell import copy_store, home, report, run, teach_two_poses, tower, world


async def _job(rt: CellRuntime, task: str, params: dict[str, Any]) -> JobRecord:
    job = start_task(rt, task, params)
    return await rt.wait_job(job.id)


def _taught(db: Path, scene: dict[str, Any] | None, die: str, calibrate: bool) -> Path:
    async def prepare(rt: CellRuntime) -> None:
        if calibrate:
            rec = await rt.wait_job(rt.start_calibration().id)
            assert rec.state == "succeeded", rec.error
        await teach_two_poses(rt, die)

    run(prepare, db, scene)
    return db


@pytest.fixture(scope="module")
def default_taught(calibrated_db: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's calibration with the two poses taught at dice1 and the pad."""
    db = copy_store(calibrated_db, tmp_path_factory.mktemp("tower") / "cell.db")
    return _taught(db, None, "dice1", calibrate=False)


def _build(db: Path, scene: dict[str, Any] | None, count: int) -> dict[str, Any]:
    async def build(rt: CellRuntime) -> dict[str, Any]:
        rec = await _job(rt, "dice_tower", {"count": count})
        return {"job": rec, "truth": world(rt).truth()}

    return dict(run(build, db, scene))


def _assert_tower(out: dict[str, Any], count: int) -> None:
    rec: JobRecord = out["job"]
    truth = out["truth"]
    assert rec.state == "succeeded", (rec.error, report(truth))
    assert rec.result is not None
    assert rec.result["count"] == count
    assert [p["level"] for p in rec.result["placed"]] == list(range(count))
    assert all(g["holding"] == g["die"] for g in rec.result["grasps"])
    # The grasp and the tower are judged from the truth below. The moves onto a die to
    # grasp, and onto the place, settle on it; the others (raised points, short lifts) are
    # cut off after a few steps, within a few px.
    moves = [(m["step"], round(m["residual_px"], 2)) for m in rec.result["moves"]]
    assert max(r for s, r in moves if s in ("descend", "to_place")) < 1.5, moves
    assert max(r for _, r in moves) < 6.0, moves
    stack = tower(truth)
    assert len(stack) == count, f"tower of {len(stack)}: {report(truth)}"


def test_pick_place_puts_the_taught_die_on_the_pad(default_taught: Path, tmp_path: Path) -> None:
    db = copy_store(default_taught, tmp_path / "cell.db")

    async def go(rt: CellRuntime) -> dict[str, Any]:
        rec = rt.store.get_target("grasp")
        assert rec is not None and rec.object is not None
        job = await _job(rt, "pick_place", {"die": rec.object["label"]})
        return {"job": job, "truth": world(rt).truth()}

    out = run(go, db, None)
    _assert_tower(out, 1)
    assert out["truth"]["gripper"]["holding"] is None
    assert tower(out["truth"])[0][0] == "dice1"


@pytest.mark.slow
def test_tower_stands_on_the_default_scene(default_taught: Path, tmp_path: Path) -> None:
    db = copy_store(default_taught, tmp_path / "cell.db")
    _assert_tower(_build(db, None, 3), 3)


FAR: dict[str, Any] = {
    "world": {
        "table": {"position": [1.1, 0.0], "size_m": [1.2, 1.4]},
        "objects": [
            {"name": "dice1", "kind": "dice", "color": "green", "position": [0.9, -0.3, 0.42]},
            {"name": "far", "kind": "dice", "color": "yellow", "position": [1.55, 0.0, 0.42]},
            {"name": "pad", "kind": "place", "position": [0.75, 0.0, 0.40]},
        ],
    }
}


def test_a_die_out_of_reach_fails_before_any_motion(calibrated_db: Path, tmp_path: Path) -> None:
    db = copy_store(calibrated_db, tmp_path / "cell.db")
    # a short teach: the job fails before any motion, the poses' precision plays no part
    _taught(db, {**FAR, "calibration": {"teach_frames": 20}}, "dice1", calibrate=False)

    async def go(rt: CellRuntime) -> None:
        assert world(rt).truth()["dice"]["far"]["grasp_joints_deg"] is None
        q0 = world(rt).truth()["joints"].copy()
        rec = await _job(rt, "dice_tower", {"count": 2})
        assert rec.state == "failed"
        assert rec.error is not None and rec.error["code"] == "TARGET_UNREACHABLE"
        assert "out of reach" in rec.error["message"]
        await rt.wait_now(0.5)
        assert np.allclose(world(rt).truth()["joints"], q0, atol=1e-6)  # held, never moved
        assert rt.state.value == "idle"

    run(go, db, FAR)


# A blue die behind a grey box, as both cameras (at +x, low) see it: no camera sees it.
HIDDEN: dict[str, Any] = {
    "world": {
        "objects": [
            {"name": "dice1", "kind": "dice", "color": "green", "position": [0.9, -0.3, 0.42]},
            {"name": "dice3", "kind": "dice", "color": "orange", "position": [1.1, 0.1, 0.42]},
            {"name": "hidden", "kind": "dice", "color": "blue", "position": [0.72, 0.45, 0.42]},
            {
                "name": "box",
                "kind": "clutter",
                "color": "grey",
                "size_m": [0.06, 0.3, 0.16],
                "position": [0.86, 0.42, 0.48],
            },
            {"name": "pad", "kind": "place", "position": [1.2, -0.12, 0.40]},
        ]
    }
}


def test_a_die_no_camera_sees_fails_before_any_motion(default_taught: Path, tmp_path: Path) -> None:
    db = copy_store(default_taught, tmp_path / "cell.db")

    async def go(rt: CellRuntime) -> None:
        await home(rt)
        truth = world(rt).truth()
        assert truth["dice"]["hidden"]["grasp_joints_deg"] is not None  # in reach
        assert not [d for d in await _seen(rt) if d.color == "blue"]  # but seen by no camera
        q0 = truth["joints"].copy()
        rec = await _job(rt, "dice_tower", {"count": 3})
        assert rec.state == "failed"
        assert rec.error is not None and rec.error["code"] == "OBJECT_NOT_FOUND"
        assert "found 2 dice" in rec.error["message"]
        await rt.wait_now(0.5)
        assert np.allclose(world(rt).truth()["joints"], q0, atol=1e-6)  # held, never moved
        assert rt.state.value == "idle"

    run(go, db, HIDDEN)


async def _seen(rt: CellRuntime) -> list[Any]:
    await rt.look_for_dice()
    return list(rt.dice_view.dice())


def test_too_few_dice_seen_fails_before_any_motion(default_taught: Path, tmp_path: Path) -> None:
    db = copy_store(default_taught, tmp_path / "cell.db")

    async def go(rt: CellRuntime) -> None:
        await home(rt)
        q0 = world(rt).truth()["joints"].copy()
        rec = await _job(rt, "dice_tower", {"count": 4})
        assert rec.state == "failed"
        assert rec.error is not None and rec.error["code"] == "OBJECT_NOT_FOUND"
        assert "found 3 dice" in rec.error["message"]
        assert np.allclose(world(rt).truth()["joints"], q0, atol=1e-6)

    run(go, db, None)


def test_stop_during_the_job_halts_it_and_keeps_the_die(
    default_taught: Path, tmp_path: Path
) -> None:
    db = copy_store(default_taught, tmp_path / "cell.db")

    async def go(rt: CellRuntime) -> None:
        rec = rt.store.get_target("grasp")
        assert rec is not None and rec.object is not None
        job = start_task(rt, "pick_place", {"die": rec.object["label"]})
        while rt._job is None or rt._job.progress.get("step") != "lift":
            assert rt._job is None or not rt._job.task.done(), rt.store.get_job(job.id)
            await asyncio.sleep(0)
        await rt.wait_now(0.3)  # lifting, a die in the fingers
        await rt.halt("stop requested by the test")
        rec = await rt.wait_job(job.id)
        assert rec.state in ("cancelled", "failed")
        assert rec.error is not None and "stop requested by the test" in rec.error["message"]
        await rt.wait_now(0.5)  # the arm's own deceleration after the stop
        truth = world(rt).truth()
        assert truth["gripper"]["holding"] == "dice1"
        q = truth["joints"].copy()
        await rt.wait_now(1.0)
        assert np.allclose(world(rt).truth()["joints"], q, atol=math.radians(0.01))
        assert world(rt).truth()["gripper"]["holding"] == "dice1"

    run(go, db, None)
