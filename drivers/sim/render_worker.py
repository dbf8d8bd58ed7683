"""Realtime pacing: each simulated camera renders in a process of its own (on virtual time
too with ``robot.render_workers``).

A real camera is a separate device; a simulated one must not steal the controller's
interpreter either. pybullet's TinyRenderer holds the GIL for the whole frame (about 21 ms
at 640×480 with the marker's supersampled patch), so rendering in the main process stalls
the control loop behind every frame. On virtual time the frames due at one moment are
:meth:`RenderWorker.submit`-ted together and then collected, so the cameras draw side by
side (``SimCell.prepare``): about half the wall time of drawing them one after another,
with two cameras on two cores, for the same images.

:class:`RenderWorker` starts one process per camera, ``python -m
drivers.sim.render_main`` (:mod:`drivers.sim.render_main`): a main module of its own,
so the controller's ``__main__`` script is never re-run in the worker (``multiprocessing``
would re-import it, guarded or not). The worker builds the same bodies and static layers
from the same scene and seed (:func:`~drivers.sim.rendering.build_scene`), then serves
frames::

    main process                                 render worker (one per camera)
    Renderer.snapshot() under the cell's lock ─pipe─▶ Renderer.show_snapshot(state)
      (joints as shown, object poses)                 Renderer.render(camera) into the buffer
    copy the image out of the shared buffer  ◀─pipe─  b"k" (or b"e" + the error)

The snapshot is a few hundred bytes through a pipe; the 921,600-byte image comes back
through a shared buffer, an anonymous ``memfd`` both processes map: 0.16 ms per round
trip against 1.1 ms for sending the image through the pipe (measured on the development
machine). The kernel frees the buffer when both processes have let go of it, however
they end. The main process blocks in ``Connection.poll``, which releases the GIL, so the
control loop runs while a frame renders.

Workers keep the controller's scheduling priority: niced ones starved when the cores were
busy (a 320×240 frame took 18–24 ms instead of 7 ms at nice +5 with a load of 2.5 on two
cores). To protect the control loop from them, use ``control.realtime_priority``.
"""

from __future__ import annotations

import contextlib
import mmap
import multiprocessing
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Final

import numpy as np

from cell.core.errors import DriverUnavailable
from cell.core.types import Image
from drivers.sim.config import SceneConfig

READY_TIMEOUT_S: Final = 120.0  # building a world in a fresh interpreter: ~1–2 s, more when loaded
FRAME_TIMEOUT_S: Final = 10.0  # a frame takes ~20 ms; beyond this the worker is hung
STOP_TIMEOUT_S: Final = 2.0

OK: Final = b"k"
ERROR: Final = b"e"
READY: Final = b"r"
STOP: Final = b""
WORKER_MODULE: Final = "drivers.sim.render_main"
# The directory that holds the ``drivers`` package: the worker must import it as we do.
_ROOT: Final = str(Path(__file__).resolve().parents[2])


@dataclass(frozen=True)
class WorkerSpec:
    """What a worker is told first (pickled): the world to build and the camera to draw."""

    scene: SceneConfig
    seed: int
    camera: str
    shape: tuple[int, int, int]  # the image, H×W×3 uint8, in the shared buffer


class RenderWorker:
    """One camera's renderer in a process of its own; see the module docstring.

    Args:
        scene: the main cell's scene (the worker rebuilds the same world from it).
        seed: the main cell's seed (the worker's noise generator for this camera matches).
        camera: the camera this worker renders.

    Raises ``DriverUnavailable`` when the process cannot be started.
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
        self._pending = False  # a frame was submitted and not yet collected
        if not hasattr(os, "memfd_create"):
            raise DriverUnavailable(
                f"simulated camera {camera!r}: realtime pacing renders in worker processes "
                "that share an anonymous memory file (os.memfd_create), which only Linux has",
                camera=camera,
            )
        self.memory_fd = os.memfd_create(f"sim-render-{camera}", os.MFD_CLOEXEC)
        self._mem: mmap.mmap | None = None
        self._conn: Connection | None = None
        try:
            os.ftruncate(self.memory_fd, h * w * 3)
            self._mem = mmap.mmap(self.memory_fd, h * w * 3)
            self._image: Image = np.ndarray(self.shape, dtype=np.uint8, buffer=self._mem)
            self._conn, child = multiprocessing.Pipe()
            try:
                self.process = self._start(child.fileno())
            finally:
                child.close()  # only the worker holds its end now: its death is EOF here
            self._conn.send(WorkerSpec(scene, int(seed), camera, self.shape))
        except BaseException as exc:
            if hasattr(self, "process"):
                self._kill()
            self._release()
            if isinstance(exc, OSError):
                raise DriverUnavailable(
                    f"simulated camera {camera!r}: its render worker could not start: {exc}",
                    camera=camera,
                ) from exc
            raise

    def _start(self, conn_fd: int) -> subprocess.Popen[bytes]:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [_ROOT, *(x for x in env.get("PYTHONPATH", "").split(os.pathsep) if x)]
        )
        fds = (conn_fd, self.memory_fd)
        return subprocess.Popen(
            [sys.executable, "-m", WORKER_MODULE, str(conn_fd), str(self.memory_fd)],
            pass_fds=fds,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,  # pybullet's banner; errors come back on the pipe
        )

    @property
    def pid(self) -> int:
        """The worker process's id."""
        return self.process.pid

    @property
    def exitcode(self) -> int | None:
        """The worker's exit status (negative: the signal that ended it); None while it runs."""
        return self.process.poll()

    @property
    def alive(self) -> bool:
        """Whether the worker process runs and can render."""
        return self._dead is None and self.process.poll() is None

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> None:
        """Wait until the worker has built its world; raises ``DriverUnavailable`` if it fails."""
        with self._lock:
            reply = self._receive(timeout, "to start")
            if reply[:1] != READY:
                self._fail(f"did not start: {reply[1:].decode(errors='replace')}")

    def render(self, snapshot: bytes) -> Image:
        """Render the camera for ``snapshot`` (from ``Renderer.snapshot``): H×W×3 BGR uint8.

        Blocks without the GIL until the frame is ready. A frame still pending from
        :meth:`submit` is collected (and dropped) first, so its reply is not taken for this
        one's. Raises ``DriverUnavailable`` when the worker has died, hangs or fails.
        """
        with self._lock:
            if self._pending:
                self._collect()
            self._submit(snapshot)
            return self._collect()

    def submit(self, snapshot: bytes) -> None:
        """Start rendering ``snapshot`` and return at once; :meth:`collect` takes the frame.

        A frame still pending is collected (and dropped) first. Raises
        ``DriverUnavailable`` when the worker has died."""
        with self._lock:
            if self._pending:
                self._collect()
            self._submit(snapshot)

    def collect(self) -> Image:
        """The frame :meth:`submit` started: H×W×3 BGR uint8, blocking without the GIL until
        it is ready. Raises ``DriverUnavailable`` as :meth:`render` does, and
        ``RuntimeError`` when no frame was submitted."""
        with self._lock:
            if not self._pending:
                raise RuntimeError(f"camera {self.camera!r}: no frame was submitted")
            return self._collect()

    def ready(self, timeout: float) -> bool:
        """Whether the submitted frame is ready within ``timeout`` (s), waiting without the
        GIL; :meth:`collect` then takes it at once. False when none is pending. Raises
        ``DriverUnavailable`` when the worker has died."""
        with self._lock:
            if not self._pending or self._conn is None:
                return False
            try:
                return bool(self._conn.poll(max(0.0, timeout)))
            except (EOFError, OSError):
                self._fail(self._death())
            return False  # pragma: no cover - _fail raises

    @property
    def pending(self) -> bool:
        """Whether a submitted frame has not been collected yet."""
        return self._pending

    def _submit(self, snapshot: bytes) -> None:
        if self._dead is not None or self._conn is None:
            raise DriverUnavailable(self._dead or "closed", camera=self.camera)
        try:
            self._conn.send_bytes(snapshot)
        except OSError:
            self._fail(self._death())
        self._pending = True

    def _collect(self) -> Image:
        self._pending = False  # whatever comes back, or fails, ends this frame
        reply = self._receive(FRAME_TIMEOUT_S, "to render a frame")
        if reply[:1] != OK:
            self._fail(f"failed to render: {reply[1:].decode(errors='replace')}")
        out: Image = self._image.copy()  # the next frame overwrites the shared buffer
        return out

    def _receive(self, timeout: float, what: str) -> bytes:
        """The worker's next reply; a dead or hung worker becomes ``DriverUnavailable``."""
        assert self._conn is not None
        deadline = time.monotonic() + timeout
        while True:
            # Poll in short slices so a worker that dies or hangs is noticed; poll
            # releases the GIL.
            try:
                if self._conn.poll(min(0.5, max(0.0, deadline - time.monotonic()))):
                    return self._conn.recv_bytes()
            except (EOFError, OSError):
                self._fail(self._death())
            if self.process.poll() is not None:
                self._fail(self._death())
            if time.monotonic() >= deadline:
                self._kill()
                self._fail(f"did not answer within {timeout:g} s {what}; it was stopped")

    def _death(self) -> str:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=1.0)
        code = self.process.returncode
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
            self.process.wait(timeout=STOP_TIMEOUT_S)

    def close(self) -> None:
        """Stop the worker process and free the shared buffer; safe to call twice."""
        got = self._lock.acquire(timeout=FRAME_TIMEOUT_S)
        try:
            if self._dead is None:
                self._dead = f"simulated camera {self.camera!r} has been closed"
            if self._conn is not None:
                with contextlib.suppress(OSError):
                    self._conn.send_bytes(STOP)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=STOP_TIMEOUT_S)
            if self.process.poll() is None:
                self._kill()
            self._release()
        finally:
            if got:
                self._lock.release()

    def _release(self) -> None:
        """Close the pipe and unmap the buffer (the kernel frees it with the worker's map)."""
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None
        if self._mem is not None:
            self._image = np.zeros(self.shape, np.uint8)  # drop the view before unmapping
            with contextlib.suppress(Exception):
                self._mem.close()
            self._mem = None
        if self.memory_fd >= 0:
            os.close(self.memory_fd)
            self.memory_fd = -1
