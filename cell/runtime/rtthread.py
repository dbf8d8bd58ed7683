"""A dedicated thread with its own event loop for the control loop, at SCHED_FIFO if allowed.

On wall time the servo loop can run here instead of on the main loop, so that API traffic
and job bookkeeping on the main loop cannot delay a tick. Real-time priority needs
CAP_SYS_NICE (or root); without it the thread runs at normal priority and ``priority``
says why.
"""

from __future__ import annotations

import asyncio
import gc
import os
import sys
import threading
from collections.abc import Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


def set_fifo(priority: int, thread_id: int = 0) -> str:
    """Put a thread (its native id; 0: the calling one) at SCHED_FIFO ``priority``;
    returns ``SCHED_FIFO n``, or ``normal (...)`` saying why the OS refused (it then stays
    at normal priority)."""
    try:
        # on Linux a thread's native id is the pid that sched_setscheduler takes
        os.sched_setscheduler(thread_id, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return f"normal (SCHED_FIFO not allowed: {exc})"
    return f"SCHED_FIFO {priority}"


class LoopThread:
    """An asyncio loop in its own thread; ``run`` executes a coroutine there."""

    def __init__(self, name: str = "control-loop", fifo_priority: int | None = 50) -> None:
        self.name = name
        self.fifo_priority = fifo_priority
        self.priority = "normal"
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name=name, daemon=True)

    def start(self) -> str:
        """Start the thread; returns the priority it got (``SCHED_FIFO n`` or why not)."""
        self._thread.start()
        self._ready.wait(5.0)
        return self.priority

    def _main(self) -> None:
        if self.fifo_priority is not None:
            self.priority = set_fifo(self.fifo_priority)
        loop = asyncio.new_event_loop()
        self._loop = loop
        self._ready.set()
        loop.run_forever()
        loop.close()

    async def run(self, coro: Coroutine[Any, Any, T]) -> T:
        """Run ``coro`` on the thread's loop; cancelling the caller cancels it there."""
        assert self._loop is not None, "start() the loop thread first"
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        return await asyncio.wrap_future(fut)

    def stop(self) -> None:
        """Stop the loop and join the thread."""
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5.0)


_tuning_lock = threading.Lock()
_tuning_users = 0
_saved_switch_s = 0.005


def tune_interpreter(switch_s: float) -> None:
    """Process-wide settings for a wall-time control loop; undo with ``untune_interpreter``.

    - The GIL switch interval drops to ``switch_s`` (s): a thread waiting for the GIL
      otherwise waits out the holder's interval, 5 ms by default, half a 100 Hz period.
    - The objects alive now (modules, the simulator, the app, which live as long as the
      process) are frozen out of the garbage collector: a full collection of them took
      15–30 ms with the GIL held, a stall of several ticks.

    Calls nest (several runtimes in one process): the last ``untune_interpreter`` restores.
    """
    global _tuning_users, _saved_switch_s
    with _tuning_lock:
        if _tuning_users == 0:
            _saved_switch_s = sys.getswitchinterval()
        _tuning_users += 1
        sys.setswitchinterval(min(_saved_switch_s, switch_s))
        gc.collect()
        gc.freeze()


def untune_interpreter() -> None:
    """Undo one ``tune_interpreter``; the last one restores the interval and the collector."""
    global _tuning_users
    with _tuning_lock:
        if _tuning_users == 0:
            return
        _tuning_users -= 1
        if _tuning_users == 0:
            sys.setswitchinterval(_saved_switch_s)
            gc.unfreeze()
