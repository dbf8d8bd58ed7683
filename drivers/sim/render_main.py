"""A simulated camera's render worker: ``python -m drivers.sim.render_main CONN_FD IMAGE_FD``.

Started by :class:`~drivers.sim.render_worker.RenderWorker`, never by hand. ``CONN_FD``
is this process's end of the pipe to the controller, ``IMAGE_FD`` the shared image
buffer (a ``memfd``). The first message is a pickled
:class:`~drivers.sim.render_worker.WorkerSpec`; the worker builds that world's bodies and
static layers (:func:`~drivers.sim.rendering.build_scene`: no physics, no drivers), says
it is ready, then renders one frame into the buffer per snapshot received, until the
controller says stop or goes away.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import signal
import sys
import traceback
from collections.abc import Sequence
from multiprocessing.connection import Connection
from typing import Final

import numpy as np
import pybullet as p

from cell.core.types import Image
from drivers.sim import model
from drivers.sim.render_worker import ERROR, OK, READY, STOP, WorkerSpec
from drivers.sim.rendering import build_scene

# A real camera's readout costs the host no CPU, so the simulated one yields to the
# controller: on 2 cores two 640×480 renders otherwise preempt its tracker (tracking p99
# 10 ms at 100 Hz, for a 1 ms tracker).
RENDER_NICE: Final = 10


def serve(conn: Connection, image_fd: int) -> None:
    """Build the world the controller describes, then render one frame per snapshot,
    at ``RENDER_NICE`` below the controller's priority."""
    cid = -1
    with contextlib.suppress(OSError):
        os.nice(RENDER_NICE)
    try:
        spec = conn.recv()
        if not isinstance(spec, WorkerSpec):
            raise TypeError(f"expected a WorkerSpec first, got {type(spec).__name__}")
        cid = p.connect(p.DIRECT)
        _, renderer = build_scene(cid, spec.scene, model.IRB2000, spec.seed)
        h, w, c = spec.shape
        mem = mmap.mmap(image_fd, h * w * c)
        out: Image = np.ndarray(spec.shape, dtype=np.uint8, buffer=mem)
    except BaseException:
        with contextlib.suppress(OSError):
            conn.send_bytes(ERROR + traceback.format_exc(limit=4).encode())
        raise
    conn.send_bytes(READY)
    try:
        while True:
            try:
                msg = conn.recv_bytes()
            except (EOFError, OSError):
                break  # the controller has gone
            if msg == STOP:
                break
            try:
                renderer.show_snapshot(np.frombuffer(msg, dtype=np.float64))
                renderer.render(spec.camera, out)
            except Exception as exc:  # tell the controller; the next frame may still work
                conn.send_bytes(ERROR + f"{type(exc).__name__}: {exc}".encode())
                continue
            conn.send_bytes(OK)
    finally:
        del out
        mem.close()
        p.disconnect(physicsClientId=cid)
        conn.close()


def main(argv: Sequence[str] | None = None) -> int:
    """The worker process's entry point; returns its exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 2:
        print("usage: python -m drivers.sim.render_main CONN_FD IMAGE_FD", file=sys.stderr)
        return 2
    # The controller decides when its workers stop; a Ctrl-C at the terminal reaches the
    # whole process group, and a worker that died of it would only be reported as lost.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    serve(Connection(int(args[0])), int(args[1]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
