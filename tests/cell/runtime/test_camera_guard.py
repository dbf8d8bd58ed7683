"""The camera guard on a real store: references kept per calibration, a move recorded once,
what it invalidates (the calibration before it, the targets taught before it) and what
clears it (a new calibration, a target taught again); the tables made idempotently."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from cell.core.errors import CameraMoved, NotCalibrated
from cell.runtime.camera_guard import CameraGuard, recalibrates
from cell.runtime.store import Store, TargetRecord
from tests.cell.vision.test_camera_shift import scene, shifted

VIEW = scene(11)


def _target(store: Store, name: str, cameras: list[str]) -> TargetRecord:
    rec = TargetRecord(name, time.time(), None, cameras, [0.0] * 12, [], [0.0] * 6)
    return store.save_target(rec)


def test_a_move_invalidates_the_calibration_and_older_targets_until_redone(
    tmp_path: Path,
) -> None:
    store = Store(tmp_path / "cell.db")
    guard = CameraGuard(store, 2.0)
    cal = store.save_calibration(["left", "right"], [0.0] * 6, {})
    assert guard.remember(cal.id, {"left": VIEW, "right": VIEW}) == ["left", "right"]
    old = _target(store, "a", ["left", "right"])
    assert guard.check({"left": VIEW, "right": VIEW}) == []  # unmoved
    guard.require_calibration()
    guard.require_target(old)

    (err,) = guard.check({"left": VIEW, "right": shifted(VIEW, 0.0, 5.0)})
    assert isinstance(err, NotCalibrated) and err.code == "CAMERA_MOVED"
    assert err.details["camera"] == "right"
    assert err.details["dy_px"] == pytest.approx(5.0, abs=0.35)
    # found once: the same move against the same reference is not a new fault
    assert guard.check({"right": shifted(VIEW, 0.0, 5.0)}) == []
    with pytest.raises(CameraMoved, match="camera 'right' moved since calibration"):
        guard.require_calibration()
    with pytest.raises(CameraMoved, match="target 'a' was taught before camera 'right' moved"):
        guard.require_target(old)
    guard.require_target(_target(store, "b", ["left"]))  # without that camera: valid
    store.close()

    # persisted: a new process (a new guard on the same file) sees it
    store = Store(tmp_path / "cell.db")
    guard = CameraGuard(store, 2.0)
    with pytest.raises(CameraMoved):
        guard.require_calibration()
    # re-calibrated where the camera is now: valid again, against the new reference
    new = store.save_calibration(["left", "right"], [0.0] * 6, {})
    guard.remember(new.id, {"left": VIEW, "right": shifted(VIEW, 0.0, 5.0)})
    guard.require_calibration()
    assert guard.check({"left": VIEW, "right": shifted(VIEW, 0.0, 5.0)}) == []
    with pytest.raises(CameraMoved):  # taught before the move: still invalid
        guard.require_target(old)
    guard.require_target(_target(store, "a", ["left", "right"]))  # taught again
    store.close()


def test_the_bound_and_the_resolution_decide_what_is_compared(tmp_path: Path) -> None:
    store = Store(tmp_path / "cell.db")
    cal = store.save_calibration(["left"], [0.0] * 6, {})
    CameraGuard(store, 2.0).remember(cal.id, {"left": VIEW})
    store.submit(store.cell_state).result()  # the writer thread has stored the reference
    bumped = {"left": shifted(VIEW, 1.0, -1.0)}  # 1.4 px: within a 2 px bound
    assert CameraGuard(store, 2.0).check(bumped) == []
    assert len(CameraGuard(store, 1.0).check(bumped)) == 1
    assert CameraGuard(store, None).check({"left": shifted(VIEW, 9.0, 0.0)}) == []  # off
    # another resolution (the camera was reconfigured): nothing to compare it with
    small = np.ascontiguousarray(VIEW[::2, ::2])
    assert CameraGuard(store, 0.5).compare({"left": small}) == {}
    assert CameraGuard(store, 0.5).compare({"other": VIEW}) == {}  # never calibrated
    store.close()


def test_the_tables_are_made_once_and_a_store_reopens(tmp_path: Path) -> None:
    path = tmp_path / "cell.db"
    Store(path).close()
    store = Store(path)  # CREATE TABLE IF NOT EXISTS: a second open changes nothing
    store.save_camera_reference("c1", "left", 640, 480, b"png")
    assert store.camera_reference("left") == ("c1", 640, 480, b"png")
    assert store.camera_reference("right") is None
    t = store.mark_camera_moved("left", "c1", None, None)
    assert store.camera_moves() == {"left": ("c1", None, None, t)}
    store.close()


def test_only_a_job_that_begins_by_calibrating_skips_the_check() -> None:
    assert recalibrates("calibrate", {})
    assert recalibrates("steps", {"steps": [{"step": "calibrate"}, {"step": "teach"}]})
    assert not recalibrates("steps", {"steps": [{"step": "move"}, {"step": "calibrate"}]})
    assert not recalibrates("steps", {"steps": []})
    assert not recalibrates("move", {"target": "a"})
    assert not recalibrates("dice_tower", {"steps": [{"step": "calibrate"}]})
