"""Realtime pacing: each simulated camera renders in a process of its own.

A real camera is a separate device; a simulated one must not steal the controller's
interpreter either. pybullet's TinyRenderer holds the GIL for the whole frame (about 21 ms
at 640×480 with the marker's supersampled patch), so rendering in the main process stalls
the control loop behind every frame.

:class:`RenderWorker` starts one ``spawn`` process per camera. The process builds its own
:class:`~drivers.sim.cell.SimCell` from the same scene and seed (virtual pacing: the same
static layer, body ids and noise generator as the main cell), then serves frames::

    main process                                 render worker (one per camera)
    SimCell._snapshot() under the lock  ─pipe─▶  SimCell._show_snapshot(state)
      (joints as shown, object poses)            _render_now(camera) into shared memory
    copy the image out of shared memory ◀─pipe─  b"k" (or b"e" + the error)

The snapshot is a few hundred bytes through a pipe; the 921,600-byte image comes back
through ``multiprocessing.shared_memory``: 0.16 ms per round trip against 1.1 ms for
sending the image through the pipe (measured on the development machine). The main
process blocks in ``Connection.poll``, which releases the GIL, so the control loop runs
while a frame renders.

Workers keep the controller's scheduling priority: niced ones starved when the cores were
busy (a 320×240 frame took 18–24 ms instead of 7 ms at nice +5 with a load of 2.5 on two
cores). To protect the control loop from them, use ``control.realtime_priority``.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import sys
import threading
import time
import traceback
import types
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from multiprocessing.shared_memory import SharedMemory
from typing import Final

import numpy as np

from cell.core.errors import DriverUnavailable
from cell.core.types import Image
from drivers.sim.scene import SceneConfig

READY_TIMEOUT_S: Final = 120.0  # building a cell in a fresh interpreter: ~1–2 s, more when loaded
FRAME_TIMEOUT_S: Final = 10.0  # a frame takes ~20 ms; beyond this the worker is hung
STOP_TIMEOUT_S: Final = 2.0

_OK: Final = b"k"
_ERROR: Final = b"e"
_READY: Final = b"r"
_STOP: Final = b""


class RenderWorker:
    """One camera's renderer in a ``spawn`` process; see the module docstring.

    Args:
        scene: the main cell's scene (the worker rebuilds the same world from it).
        seed: the main cell's seed (the worker's noise generator for this camera matches).
        camera: the camera this worker renders.
    """

    def __init__(self, scene: SceneConfig, seed: int, camera: str) -> None:
        cfg = next((c for c in scene.cameras if c.name == camera), None)
        if cfg is None:
            raise KeyError(camera)
        self.camera = camera
        w, h = int(cfg.resolution[0]), int(cfg.resolution[1])
        self.shape = (h, w, 3)
        self._lock = threading.Lock()
        self._dead: str | None = None  # why the worker cannot render any more
        self._shm: SharedMemory | None = SharedMemory(create=True, size=h * w * 3)
        shm_name = self._shm.name
        self._image: Image = np.ndarray(self.shape, dtype=np.uint8, buffer=self._shm.buf)
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(
            target=_serve,
            args=(child, scene, seed, camera, shm_name),
            name=f"sim-render-{camera}",
            daemon=True,  # never outlives the controller
        )
        try:
            _start_without_main(self.process)
        except BaseException:
            self._release_memory()
            raise
        finally:
            child.close()  # the worker's end: only the worker holds it, so its death is EOF

    @property
    def alive(self) -> bool:
        """Whether the worker process runs and can render."""
        return self._dead is None and self.process.is_alive()

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> None:
        """Wait until the worker has built its cell; raises ``DriverUnavailable`` if it fails."""
        with self._lock:
            reply = self._receive(timeout, "to start")
            if reply[:1] != _READY:
                self._fail(f"did not start: {reply[1:].decode(errors='replace')}")

    def render(self, snapshot: bytes) -> Image:
        """Render the camera for ``snapshot`` (from ``SimCell._snapshot``): H×W×3 BGR uint8.

        Blocks without the GIL until the frame is ready. Raises ``DriverUnavailable`` when
        the worker has died, hangs or fails.
        """
        with self._lock:
            if self._dead is not None:
                raise DriverUnavailable(self._dead, camera=self.camera)
            try:
                self._conn.send_bytes(snapshot)
            except OSError:
                self._fail(self._death())
            reply = self._receive(FRAME_TIMEOUT_S, "to render a frame")
            if reply[:1] != _OK:
                self._fail(f"failed to render: {reply[1:].decode(errors='replace')}")
            out: Image = self._image.copy()  # the next frame overwrites the shared buffer
            return out

    def _receive(self, timeout: float, what: str) -> bytes:
        """The worker's next reply; a dead or hung worker becomes ``DriverUnavailable``."""
        deadline = time.monotonic() + timeout
        while True:
            # Poll in short slices so a worker that dies without closing its pipe (it
            # cannot: the kernel closes it) or hangs is noticed; poll releases the GIL.
            try:
                if self._conn.poll(min(0.5, max(0.0, deadline - time.monotonic()))):
                    return self._conn.recv_bytes()
            except (EOFError, OSError):
                self._fail(self._death())
            if not self.process.is_alive():
                self._fail(self._death())
            if time.monotonic() >= deadline:
                self._kill()
                self._fail(f"did not answer within {timeout:g} s {what}; it was stopped")

    def _death(self) -> str:
        self.process.join(timeout=1.0)
        code = self.process.exitcode
        how = (
            f"was killed by signal {-code}"
            if code is not None and code < 0
            else f"exited with code {code}"
            if code is not None
            else "closed its pipe"
        )
        return f"its render worker process (pid {self.process.pid}) {how}"

    def _fail(self, why: str) -> None:
        if self._dead is None:
            self._dead = f"simulated camera {self.camera!r} is unavailable: {why}"
        raise DriverUnavailable(self._dead, camera=self.camera)

    def _kill(self) -> None:
        with contextlib.suppress(Exception):
            self.process.kill()
            self.process.join(timeout=STOP_TIMEOUT_S)

    def close(self) -> None:
        """Stop the worker process and free the shared memory; safe to call twice."""
        got = self._lock.acquire(timeout=FRAME_TIMEOUT_S)
        try:
            if self._dead is None:
                self._dead = f"simulated camera {self.camera!r} has been closed"
            with contextlib.suppress(OSError):
                self._conn.send_bytes(_STOP)
            self.process.join(timeout=STOP_TIMEOUT_S)
            if self.process.is_alive():
                self._kill()
            with contextlib.suppress(Exception):
                self._conn.close()
            self._release_memory()
        finally:
            if got:
                self._lock.release()

    def _release_memory(self) -> None:
        shm = self._shm
        if shm is None:
            return
        self._shm = None
        self._image = np.zeros(self.shape, np.uint8)  # drop the view before closing
        with contextlib.suppress(Exception):
            shm.close()
        with contextlib.suppress(FileNotFoundError):
            shm.unlink()


_START_LOCK = threading.Lock()


def _start_without_main(process: BaseProcess) -> None:
    """Start a ``spawn`` process that does not re-import the ``__main__`` module.

    ``spawn`` normally re-runs the parent's main script in the child, which fails (or
    recurses) for a script that builds a realtime cell at module level without an
    ``if __name__ == "__main__"`` guard. The worker needs nothing from ``__main__``: its
    target and arguments live in importable modules. So the preparation data is taken
    with a bare stand-in for ``__main__``, put back at once.
    """
    with _START_LOCK:
        main = sys.modules["__main__"]
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:
            process.start()
        finally:
            sys.modules["__main__"] = main


def _serve(conn: Connection, scene: SceneConfig, seed: int, camera: str, shm_name: str) -> None:
    """The worker process: build the cell, then render one frame per snapshot received."""
    try:
        from drivers.sim.cell import SimCell

        cell = SimCell(scene, seed=seed, pacing="virtual")
        shm = SharedMemory(name=shm_name)
        pin = cell.camera_model(camera)
        out: Image = np.ndarray((pin.height, pin.width, 3), dtype=np.uint8, buffer=shm.buf)
    except BaseException:
        with contextlib.suppress(OSError):
            conn.send_bytes(_ERROR + traceback.format_exc(limit=4).encode())
        raise
    conn.send_bytes(_READY)
    try:
        while True:
            try:
                msg = conn.recv_bytes()
            except (EOFError, OSError):
                break  # the controller has gone
            if msg == _STOP:
                break
            try:
                cell._show_snapshot(np.frombuffer(msg, dtype=np.float64))
                cell._render_now(camera, out)
            except Exception as exc:  # tell the controller; the next frame may still work
                conn.send_bytes(_ERROR + f"{type(exc).__name__}: {exc}".encode())
                continue
            conn.send_bytes(_OK)
    finally:
        del out
        shm.close()
        cell.close()
        conn.close()
