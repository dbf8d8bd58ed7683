"""The faulted cell: the real API server on the simulated cell on wall time, with its loop
thread, and the driver's commands timestamped on their way to the simulated arm.

The wall-time cell is shared by the fault tests that are about time (a stop, a stalled
camera, a failing tracker); each test leaves it reset and idle.
"""

from __future__ import annotations

import asyncio
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from api.app import create_app
from api.auth import ApiToken
from api.server import ServerThread
from cell.config import CellConfig
from cell.core.types import FloatArray, JointState
from cell.runtime.coordinator import BuiltCell, CellRuntime, build_runtime
from drivers.base import DriverCapabilities, GripperResult, RobotDriver
from tests.api.conftest import TOKEN, Server, cell_config

WALL_STALE_MS = 2000.0


class RecordingRobot(RobotDriver):
    """The real driver, every motion command it passes on logged as (cell time s, kind).

    Not a stand-in: each call goes to ``inner`` (the simulated arm), under a lock so that
    the log's order is the order the arm received them in. ``before_stream``, when set, is
    called on the loop's thread just before a set-point is passed on (fault injection: what
    arrives between the loop's halt check and the set-point reaching the robot).
    ``stop_fails``, when set, is raised by every stop instead of passing it on (a driver
    whose stop fails), logged as ``stop refused``.
    """

    def __init__(self, inner: RobotDriver) -> None:
        self.inner = inner
        self.calls: list[tuple[float, str]] = []
        self.before_stream: Callable[[], None] | None = None
        self.stop_fails: Exception | None = None
        self.now: Callable[[], float] = time.monotonic  # the cell clock, once it is known
        self._lock = threading.Lock()

    @property
    def capabilities(self) -> DriverCapabilities:
        return self.inner.capabilities

    @property
    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        return self.inner.joint_limits

    @property
    def max_joint_speed(self) -> FloatArray:
        return self.inner.max_joint_speed

    @property
    def link_up(self) -> bool:
        return self.inner.link_up

    def link_report(self) -> dict[str, Any] | None:
        return self.inner.link_report()

    async def connect(self) -> None:
        await self.inner.connect()

    async def close(self) -> None:
        await self.inner.close()

    async def state(self) -> JointState:
        return await self.inner.state()

    async def move_joints(self, q: FloatArray, duration: float) -> None:
        with self._lock:
            self.calls.append((self.now(), "move_joints"))
        await self.inner.move_joints(q, duration)

    async def stream(self, q: FloatArray) -> None:
        hook = self.before_stream
        if hook is not None:
            hook()
        with self._lock:  # the simulated arm's stream does not await: no lock is held long
            await self.inner.stream(q)
            self.calls.append((self.now(), "stream"))

    async def stop(self) -> None:
        failure = self.stop_fails
        if failure is not None:  # fault injection: the controller refuses the stop
            with self._lock:
                self.calls.append((self.now(), "stop refused"))
            raise failure
        with self._lock:
            await self.inner.stop()
            self.calls.append((self.now(), "stop"))

    async def set_gripper(self, closed: bool) -> GripperResult:
        return await self.inner.set_gripper(closed)

    def since(self, t: float) -> list[tuple[float, str]]:
        """The commands passed on after ``t`` (cell time s), oldest first."""
        with self._lock:
            return [c for c in self.calls if c[0] > t]


@dataclass
class WallCell:
    """The wall-time server, its runtime, the recording driver and the simulated world."""

    server: Server
    runtime: CellRuntime
    robot: RecordingRobot
    world: Any
    loop: asyncio.AbstractEventLoop  # the server's event loop (the runtime's main loop)
    notes: dict[str, Any] = field(default_factory=dict)

    def call(self, coro: Any, timeout_s: float = 30.0) -> Any:
        """Run a runtime coroutine on the server's loop from the test thread."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def now(self) -> float:
        """The cell clock (s)."""
        return self.runtime.clock.now()

    def joints(self) -> JointState:
        """The arm's joint state now, read through the driver (which brings the simulated
        arm up to the wall clock; the world's truth shows it as of its last update)."""
        js: JointState = self.call(self.robot.inner.state())
        return js

    def assert_stays_at_rest(self, brake_s: float = 2.0, watch_s: float = 0.3) -> None:
        """The arm comes to rest within ``brake_s`` (it brakes within its limits) and then
        does not move for ``watch_s``."""
        end = time.monotonic() + brake_s
        while (js := self.joints()).moving:
            assert time.monotonic() < end, "the arm is still moving"
            time.sleep(0.02)
        time.sleep(watch_s)
        later = self.joints()
        assert not later.moving, "the arm moved while holding"
        assert np.allclose(later.q, js.q, atol=1e-6), "the arm moved while holding"

    def reset(self) -> None:
        """Back to idle, the fault injection undone."""
        self.robot.before_stream = None
        self.robot.stop_fails = None
        resp = self.server.post("/reset")
        assert resp.status_code == 200, resp.text
        assert self.server.get("/status").json()["state"] == "idle"


def wall_config(tmp: Path, calibrated_db: Path, **sections: Any) -> CellConfig:
    """The built-in cell on wall time, on a copy of the session's calibrated store."""
    shutil.copy(calibrated_db, tmp / "cell.db")
    robot = {"time": "wall", **sections.pop("robot", {})}
    return cell_config(tmp, robot=robot, **sections)


@pytest.fixture(scope="session")
def wall_cell(calibrated_db: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[WallCell]:
    # stale_ms: on the shared 2-core test machine the two 640×480 renders run 100–700 ms
    # behind (measured); the stall test reads the bound from the config.
    config = wall_config(
        tmp_path_factory.mktemp("wall"), calibrated_db, control={"stale_ms": WALL_STALE_MS}
    )
    made: dict[str, Any] = {}

    def factory(cfg: CellConfig) -> BuiltCell:
        built = build_runtime(cfg)
        robot = RecordingRobot(built.runtime.robot)
        robot.now = built.runtime.clock.now
        built.runtime.robot = robot
        made.update(robot=robot, loop=asyncio.get_running_loop(), built=built)
        return built

    app = create_app(config, runtime_factory=factory, token=ApiToken(TOKEN, "config"))
    thread = ServerThread(app).start()
    client = httpx.Client(base_url=thread.url, timeout=60.0)
    built = made["built"]
    cell = WallCell(
        Server(thread, client, config), built.runtime, made["robot"], built.world, made["loop"]
    )
    try:
        yield cell
    finally:
        client.close()
        thread.stop()
