"""The asyncio client of the open RAPID server: the motion port and the state port.

One :class:`AbbClient` lives on one event loop (the driver gives it a thread of its own).
The state port's JOINT_POSITION and STATUS broadcasts (10 Hz) keep :attr:`AbbClient.latest`
fresh; the motion port takes trajectories as JOINT_TRAJ_PT REQUESTs, each answered by a
REPLY before the next is sent, as the RAPID server reads them.

The link is lost when either socket closes or errs, a frame cannot be read in step, a
reply does not come within ``reply_timeout_s`` or the state stream is silent for
``state_timeout_s``. Then both sockets are closed and the client reconnects by itself,
waiting ``reconnect.initial_s`` and doubling up to ``reconnect.max_s`` between tries. A
loss never re-sends anything: whoever was waiting on the link gets ``LinkLost``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cell.core.errors import DriverUnavailable, LinkLost
from cell.core.types import FloatArray
from drivers.abb import simple_message as sm
from drivers.abb.config import AbbRobotConfig
from drivers.abb.joints import from_controller, to_controller

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ControllerState:
    """What the state port last said.

    Attributes:
        q: joints (rad, the model's convention).
        dq: joint velocities (rad/s), from the last two readings.
        t: ``time.monotonic()`` when the joints arrived.
        status: the last STATUS, or None before the first.
        epoch: the connection it came on (counts up with every reconnection).
    """

    q: FloatArray
    dq: FloatArray
    t: float
    status: sm.Status | None
    epoch: int

    @property
    def in_motion(self) -> bool:
        """The controller says it is moving (unknown counts as moving)."""
        return self.status is None or self.status.in_motion != sm.TriState.FALSE

    @property
    def motion_possible(self) -> bool:
        """The controller says it can move (unknown counts as possible)."""
        return self.status is None or self.status.motion_possible != sm.TriState.FALSE


class AbbClient:
    """The two sockets of an IRC5's RAPID server, on the running event loop."""

    def __init__(self, config: AbbRobotConfig) -> None:
        self.config = config
        self.latest: ControllerState | None = None
        self.epoch = 0
        self.link_up = False
        self.last_error: str | None = None
        self.reconnects = 0
        self.stats = {"state": sm.ParserStats(), "motion": sm.ParserStats()}
        self._closed = False
        self._ever_up = False
        self._writers: dict[str, asyncio.StreamWriter] = {}
        self._tasks: set[asyncio.Task[Any]] = set()
        self._replies: asyncio.Queue[sm.Message] = asyncio.Queue()
        self._request_lock = asyncio.Lock()
        self._first_state = asyncio.Event()
        self._lost = asyncio.Event()
        self._reconnecting: asyncio.Task[None] | None = None
        self._state_times: list[float] = []

    # --- connecting --------------------------------------------------------------------

    async def connect(self) -> None:
        """Open both ports and wait for the first joint state.

        Raises:
            DriverUnavailable: the controller cannot be reached within ``connect_timeout_s``.
        """
        self._closed = False
        try:
            await asyncio.wait_for(self._open(), self.config.connect_timeout_s)
        except (TimeoutError, OSError) as err:
            self.epoch += 1  # the half-open connection's readers must not report a loss
            self._close_sockets()
            where = f"{self.config.host}:{self.config.motion_port}/{self.config.state_port}"
            raise DriverUnavailable(
                f"the ABB controller at {where} cannot be reached: {err or 'timed out'}",
                host=self.config.host,
            ) from None

    async def _open(self) -> None:
        c = self.config
        self._first_state.clear()
        self._lost.clear()
        state_r, state_w = await asyncio.open_connection(c.host, c.state_port)
        self._writers["state"] = state_w
        motion_r, motion_w = await asyncio.open_connection(c.host, c.motion_port)
        self._writers["motion"] = motion_w
        self.epoch += 1
        self._replies = asyncio.Queue()
        epoch = self.epoch
        self._spawn(self._read("state", state_r, epoch))
        self._spawn(self._read("motion", motion_r, epoch))
        await self._first_state.wait()
        self.link_up = self._ever_up = True
        self._spawn(self._watchdog(epoch))
        log.info("ABB controller %s connected (link %d)", c.host, epoch)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def close(self) -> None:
        """Close both sockets; no reconnection follows."""
        self._closed = True
        self.link_up = False
        self._close_sockets()
        for task in list(self._tasks):
            task.cancel()
        if self._reconnecting is not None:
            self._reconnecting.cancel()
        for task in [*self._tasks, *([self._reconnecting] if self._reconnecting else [])]:
            with contextlib.suppress(BaseException):
                await task

    def _close_sockets(self) -> None:
        for w in self._writers.values():
            w.close()
        self._writers.clear()

    def lose(self, reason: str) -> None:
        """The link is lost: close both sockets, wake every waiter, start reconnecting."""
        if self._closed or not self._ever_up:
            return
        if self.link_up or self._writers:
            log.warning("ABB link lost: %s", reason)
            self.last_error = reason
        self.link_up = False
        self._lost.set()
        self._close_sockets()
        if self._reconnecting is None or self._reconnecting.done():
            self._reconnecting = asyncio.ensure_future(self._reconnect())

    async def _reconnect(self) -> None:
        delay = self.config.reconnect.initial_s
        while not self._closed:
            await asyncio.sleep(delay)
            try:
                await self.connect()
            except DriverUnavailable as err:
                log.info("ABB reconnect failed (next try in %.1f s): %s", delay, err.message)
                delay = min(2 * delay, self.config.reconnect.max_s)
                continue
            self.reconnects += 1
            return

    # --- reading -----------------------------------------------------------------------

    async def _read(self, port: str, reader: asyncio.StreamReader, epoch: int) -> None:
        parser = sm.FrameParser(name=f"ABB {port}", stats=self.stats[port])
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    raise ConnectionError(f"the controller closed the {port} connection")
                for msg in parser.feed(data):
                    if port == "state":
                        self._on_state(msg, epoch)
                    elif msg.comm_type == sm.CommType.REPLY:
                        self._replies.put_nowait(msg)
                if parser.desynced:
                    raise ConnectionError(f"the {port} stream lost its framing")
        except (ConnectionError, OSError) as err:
            if epoch == self.epoch:
                self.lose(str(err) or type(err).__name__)

    def _on_state(self, msg: sm.Message, epoch: int) -> None:
        now = time.monotonic()
        prev = self.latest
        if isinstance(msg.body, sm.JointPosition):
            q = from_controller(msg.body.joints, self.config.j23_coupled)
            dq = np.zeros(6)
            if prev is not None and prev.epoch == epoch and now > prev.t:
                dq = (q - prev.q) / (now - prev.t)
            status = prev.status if prev is not None and prev.epoch == epoch else None
            self.latest = ControllerState(q, dq, now, status, epoch)
            self._state_times = [*self._state_times[-9:], now]
            self._first_state.set()
        elif isinstance(msg.body, sm.Status) and prev is not None:
            self.latest = ControllerState(prev.q, prev.dq, prev.t, msg.body, epoch)

    async def _watchdog(self, epoch: int) -> None:
        """A silent state stream is a lost link."""
        limit = self.config.state_timeout_s
        while epoch == self.epoch and self.link_up:
            await asyncio.sleep(min(0.05, limit / 4))
            age = self.state_age()
            if age is not None and age > limit and epoch == self.epoch:
                self.lose(f"no joint state for {age:.1f} s")
                return

    # --- the link's health ---------------------------------------------------------------

    def state_age(self) -> float | None:
        """Seconds since the last joint state arrived (None before the first)."""
        return None if self.latest is None else time.monotonic() - self.latest.t

    def state_rate(self) -> float | None:
        """The state stream's rate (Hz) over its last ten readings."""
        ts = self._state_times
        if len(ts) < 2 or ts[-1] <= ts[0]:
            return None
        return (len(ts) - 1) / (ts[-1] - ts[0])

    def check_link(self) -> None:
        """Raise ``LinkLost`` unless the link is up."""
        if not self.link_up:
            raise LinkLost(
                f"the link to the ABB controller is lost ({self.last_error or 'not connected'}); "
                "reconnecting",
                host=self.config.host,
            )

    # --- the motion port -----------------------------------------------------------------

    async def request(self, body: sm.Body) -> sm.Message:
        """Send ``body`` as a REQUEST and return its REPLY.

        Raises:
            LinkLost: the link is down, drops meanwhile, or no reply comes in time (the link
                is then dropped: a late reply would answer the wrong request).
        """
        async with self._request_lock:
            self.check_link()
            writer = self._writers.get("motion")
            if writer is None:
                self.check_link()
                raise LinkLost("the motion connection is closed")
            epoch = self.epoch
            writer.write(sm.encode(body, sm.CommType.REQUEST))
            get = asyncio.ensure_future(self._replies.get())
            lost = asyncio.ensure_future(self._lost.wait())
            try:
                done, _ = await asyncio.wait(
                    {get, lost},
                    timeout=self.config.reply_timeout_s,
                    return_when=asyncio.FIRST_COMPLETED,
                )
            finally:
                get.cancel()
                lost.cancel()
            if get in done and epoch == self.epoch:
                return get.result()
            if not done:
                self.lose(f"no reply within {self.config.reply_timeout_s:g} s")
            self.check_link()
            raise LinkLost("the link to the ABB controller dropped during a request")

    async def send_trajectory(self, points: Sequence[tuple[FloatArray, float]]) -> None:
        """Download a trajectory: (joints in rad, duration in s from the previous point).

        The first point must be where the arm stands (the controller skips it when it is);
        at most ``max_points`` points. Each point is acknowledged before the next is sent;
        the controller starts moving on the last (seq END).

        Raises:
            ValueError: fewer than two points or more than ``max_points``.
            DriverUnavailable: the controller refused a point (FAILURE).
            LinkLost: the link dropped; nothing is re-sent.
        """
        n = len(points)
        if n < 2 or n > self.config.max_points:
            raise ValueError(f"a trajectory has 2..{self.config.max_points} points, got {n}")
        vmax = np.radians(self.config.max_speed_deg_s)
        for i, (q, duration) in enumerate(points):
            seq = sm.SpecialSeq.START_DOWNLOAD if i == 0 else i
            if i == n - 1:
                seq = sm.SpecialSeq.END
            wire = to_controller(q, self.config.j23_coupled)
            prev = points[i - 1][0] if i else q
            speed = float(np.max(np.abs(q - prev) / vmax / max(duration, 1e-6)))
            pt = sm.JointTrajPt(int(seq), tuple(wire), min(speed, 1.0), float(duration))
            reply = await self.request(pt)
            if reply.reply_code != sm.ReplyCode.SUCCESS:
                raise DriverUnavailable(
                    f"the ABB controller refused trajectory point {i + 1} of {n} "
                    "(drives off, an error, or over its buffer)",
                    point=i,
                )

    async def stop_motion(self) -> None:
        """STOP: the arm stops where it is and the controller drops its trajectory."""
        here = self.latest.q if self.latest is not None else np.zeros(6)
        wire = to_controller(here, self.config.j23_coupled)
        await self.request(sm.JointTrajPt(sm.SpecialSeq.STOP, tuple(wire)))

    async def ping(self) -> float:
        """A PING round trip (s)."""
        t0 = time.perf_counter()
        await self.request(sm.Ping())
        return time.perf_counter() - t0
