"""The tracker raises on a camera's frames, on wall time: the camera's threads survive,
the failures are counted and shown in ``/status``, and the camera tracks again after."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from tests.faults.conftest import WallCell

pytestmark = pytest.mark.serial  # the wall-time cell (faults/conftest.py)

_FAILURES = 5


def test_a_tracker_exception_is_counted_and_the_camera_thread_survives(
    wall_cell: WallCell,
) -> None:
    cell = wall_cell
    stage = cell.runtime.stages["right"]
    track = stage._detect
    raised = threading.Event()
    left = [_FAILURES]

    def failing(frame: Any) -> Any:
        # The real tracker, made to raise on the next few frames as a tracker bug would.
        if left[0] > 0:
            left[0] -= 1
            if left[0] == 0:
                raised.set()
            raise ZeroDivisionError("injected tracker bug")
        return track(frame)

    before = cell.server.get("/status").json()["cameras"]["right"]
    stage._detect = failing
    try:
        assert raised.wait(20), "the camera sent no frames"
        st = cell.server.get("/status").json()
        cam = st["cameras"]["right"]
        assert cam["tracker_errors"] == before["tracker_errors"] + _FAILURES
        assert cam["tracker_error"] == "ZeroDivisionError: injected tracker bug"
        assert st["state"] == "idle"  # a tracker failure is no motion fault
        # The threads carry on: frames are tracked again, and the error is cleared.
        end = time.monotonic() + 20
        while True:
            cam = cell.server.get("/status").json()["cameras"]["right"]
            if cam["marker_visible"] and cam["frames"] > before["frames"] + _FAILURES + 3:
                break
            assert time.monotonic() < end, "the camera stopped after the tracker's exceptions"
            time.sleep(0.05)
        assert cam["tracker_errors"] == before["tracker_errors"] + _FAILURES
        assert cam["tracker_error"] is None
        names = {t.name for t in threading.enumerate()}
        assert {"capture-right", "track-right"} <= names
    finally:
        stage._detect = track
