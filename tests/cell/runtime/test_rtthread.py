"""The control loop's own thread: runs coroutines there, at SCHED_FIFO where allowed."""

from __future__ import annotations

import asyncio
import os
import threading

import pytest

from cell.runtime.rtthread import LoopThread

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
