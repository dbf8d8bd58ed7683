"""The control loop's own thread: runs coroutines there, at SCHED_FIFO where allowed."""

from __future__ import annotations

import asyncio
import itertools
import os
import threading
import time

import numpy as np
import pytest

from cell.config import parse_config
from cell.core.types import Frame
from cell.runtime.pipeline import CameraWorker, Measurement, MeasurementStore, TrackerStage
from cell.runtime.rtthread import LoopThread
from cell.runtime.tracking import build_detector

pytestmark = pytest.mark.serial  # the loop thread's scheduling priority


def test_coroutines_run_on_the_loop_thread_and_report_its_priority() -> None:
    lt = LoopThread(name="test-loop")
    got = lt.start()
    try:
        assert got.startswith("SCHED_FIFO 50") or got.startswith("normal (SCHED_FIFO not allowed")

        async def where() -> tuple[str, int]:
            await asyncio.sleep(0.001)
            return threading.current_thread().name, os.sched_getscheduler(0)

        name, policy = asyncio.run(lt.run(where()))
        assert name == "test-loop"
        assert (policy == os.SCHED_FIFO) == got.startswith("SCHED_FIFO")
    finally:
        lt.stop()


def test_an_error_or_a_cancel_crosses_back_to_the_caller() -> None:
    lt = LoopThread(fifo_priority=None)
    assert lt.start() == "normal"
    try:

        async def fails() -> None:
            raise ValueError("from the loop thread")

        with pytest.raises(ValueError, match="from the loop thread"):
            asyncio.run(lt.run(fails()))

        cancelled = threading.Event()

        async def forever() -> None:
            try:
                await asyncio.sleep(60)
            except asyncio.CancelledError:
                cancelled.set()
                raise

        async def caller() -> None:
            task = asyncio.ensure_future(lt.run(forever()))
            await asyncio.sleep(0.05)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

        asyncio.run(caller())
        assert cancelled.wait(5.0)
    finally:
        lt.stop()


def test_interpreter_tuning_nests_and_the_last_release_restores() -> None:
    import gc
    import sys

    from cell.runtime.rtthread import tune_interpreter, untune_interpreter

    before = sys.getswitchinterval()
    tune_interpreter(0.0001)
    tune_interpreter(0.0001)  # a second wall-time runtime in the same process
    assert sys.getswitchinterval() == pytest.approx(0.0001)
    assert gc.get_freeze_count() > 0
    untune_interpreter()
    assert sys.getswitchinterval() == pytest.approx(0.0001)  # the other one still runs
    untune_interpreter()
    assert sys.getswitchinterval() == before
    assert gc.get_freeze_count() == 0
    untune_interpreter()  # one too many does nothing
    assert sys.getswitchinterval() == before


@pytest.mark.parametrize("fifo", [40, None])
def test_a_cameras_capture_and_tracker_threads_run_at_the_priority_asked(
    fifo: int | None,
) -> None:
    """With ``fifo_priority`` a camera's threads ask for SCHED_FIFO (the cell does so below
    the loop's 50 when ``control.realtime_priority`` is on); ``priority`` says what they
    got, and the frames still flow through the real tracker."""
    policies: dict[str, set[int]] = {"capture": set(), "track": set()}
    seq = itertools.count()

    def capture() -> Frame:
        time.sleep(0.01)
        policies["capture"].add(os.sched_getscheduler(0))
        return Frame("cam", next(seq), time.monotonic(), np.zeros((120, 160, 3), np.uint8))

    def seen(frame: Frame, m: Measurement) -> None:
        policies["track"].add(os.sched_getscheduler(0))

    cfg = parse_config({})
    store = MeasurementStore(["cam"])
    stage = TrackerStage(
        "cam", build_detector(cfg, "cam", camera_rate_hz=30.0), store, time.monotonic, seen
    )
    worker = CameraWorker(capture, stage, fifo_priority=fifo)
    worker.start()
    try:
        limit = time.monotonic() + 5.0
        while store.newest_seq("cam") < 5 and time.monotonic() < limit:
            time.sleep(0.01)
    finally:
        worker.stop()
    assert store.newest_seq("cam") >= 5
    latest = store.latest("cam")
    assert latest is not None and latest.points is None  # a blank image: no marker
    if fifo is None:
        assert worker.priority == "normal"
        expected = os.SCHED_OTHER
    else:
        assert worker.priority == "SCHED_FIFO 40" or worker.priority.startswith(
            "normal (SCHED_FIFO not allowed"
        )
        expected = os.SCHED_FIFO if worker.priority.startswith("SCHED_FIFO") else os.SCHED_OTHER
    # the first frame may have been taken before the priority was set
    assert expected in policies["capture"] and expected in policies["track"]
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the caller's own thread is untouched
