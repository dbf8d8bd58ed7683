"""Running the API under uvicorn: in the foreground (``cell serve``) or in a background thread
(the demo, the API benchmark, the integration tests), always on a socket bound up front so
that port 0 gives a free port whose number is known before the first request.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import socket
import sys
import threading
import time
from types import FrameType

import uvicorn
from fastapi import FastAPI

from api.app import create_app
from api.auth import describe_token
from cell.config import CellConfig
from cell.core.errors import ConfigError

# A stream (/events) that stays open must not hold shutdown up for long.
GRACEFUL_SHUTDOWN_S = 3

log = logging.getLogger(__name__)


class CellServer(uvicorn.Server):
    """uvicorn's server, which on SIGTERM or SIGINT first has the cell hold the robot and
    fail its job (:meth:`~cell.runtime.coordinator.CellRuntime.shutdown`), at once: uvicorn
    itself waits up to ``GRACEFUL_SHUTDOWN_S`` for open connections before the lifespan
    closes the runtime, and the arm must not go on moving meanwhile."""

    def __init__(self, config: uvicorn.Config, app: FastAPI) -> None:
        super().__init__(config)
        self._app = app
        self._stopping: set[asyncio.Task[None]] = set()

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        super().handle_exit(sig, frame)
        runtime = getattr(self._app.state, "runtime", None)
        if runtime is None:
            return  # not started yet: nothing moves
        try:
            loop = asyncio.get_running_loop()  # a signal handler runs on the loop's thread
        except RuntimeError:
            return
        name = signal.Signals(sig).name

        def begin() -> None:
            log.warning("%s: holding the robot and ending any job before the server stops", name)
            task = loop.create_task(runtime.shutdown(name))
            self._stopping.add(task)
            task.add_done_callback(self._stopping.discard)

        with contextlib.suppress(RuntimeError):  # the loop has closed
            loop.call_soon_threadsafe(begin)


def bind(host: str, port: int) -> socket.socket:
    """A listening-ready TCP socket on ``host:port`` (port 0: a free one).

    Raises:
        ConfigError: naming api.host / api.port when the address cannot be bound.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto must say TCP: asyncio sets TCP_NODELAY on accepted connections only then.
    # Without it every answer on a kept-alive connection waited ~40 ms for Nagle and the
    # client's delayed ACK.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ConfigError(
            f"cannot listen on {host}:{port} (api.host, api.port): {exc.strerror}",
            key="api.port",
        ) from exc
    sock.set_inheritable(True)
    return sock


def _url(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def _uvicorn_config(app: FastAPI, log_level: str) -> uvicorn.Config:
    return uvicorn.Config(
        app,
        log_level=log_level,
        lifespan="on",
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
        access_log=False,
    )


def serve(config: CellConfig) -> int:
    """Run the API for ``config`` in the foreground until Ctrl-C; returns an exit code."""
    app = create_app(config)
    sock = bind(config.api.host, config.api.port)
    print(f"cell api: listening on {_url(sock)} (docs at {_url(sock)}/docs)", flush=True)
    print(f"cell api: {describe_token(app.state.token)}", file=sys.stderr, flush=True)
    server = CellServer(_uvicorn_config(app, "info"), app)
    server.run(sockets=[sock])
    return 0 if server.started else 1


class ServerThread:
    """uvicorn serving ``app`` in a background thread, on 127.0.0.1 and a free port.

    ::

        with ServerThread(create_app(config)) as srv:
            httpx.get(srv.url + "/health")
    """

    def __init__(self, app: FastAPI, host: str = "127.0.0.1", port: int = 0) -> None:
        self.app = app
        self._sock = bind(host, port)
        self.url = _url(self._sock)
        self._server = uvicorn.Server(_uvicorn_config(app, "warning"))
        self._thread = threading.Thread(target=self._run, name="api-server", daemon=True)
        self._error: BaseException | None = None

    def _run(self) -> None:
        try:
            self._server.run(sockets=[self._sock])
        except BaseException as exc:  # reported by start()
            self._error = exc

    def start(self, timeout_s: float = 120.0) -> ServerThread:
        """Start serving; returns once the lifespan (the runtime's start) has finished.

        Raises:
            RuntimeError: when the server or the runtime failed to start.
        """
        self._thread.start()
        end = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > end:
                self.stop()
                err = self._error or self.app.state.startup_error
                why = f": {err}" if err else " (see the log above)"
                raise RuntimeError(f"the API server did not start{why}")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        """Shut down (the lifespan closes the runtime) and wait for the thread."""
        self._server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout=GRACEFUL_SHUTDOWN_S + 30)
        self._sock.close()

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def main() -> int:  # pragma: no cover - `python -m api.server` is `cell serve` without the CLI
    from cell.config import load_config

    return serve(load_config(sys.argv[1] if len(sys.argv) > 1 else None))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
