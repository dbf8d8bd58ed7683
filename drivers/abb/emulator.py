"""An IRC5 running the open RAPID server, emulated: ``cell emulate-abb``.

:class:`AbbControllerEmulator` listens where that server does (127.0.0.1, motion port
11000, state port 11002) and behaves as it does:

- each port serves one client at a time; a second one waits in the backlog until the
  first leaves, and the port listens again after a disconnect;
- the motion port reads JOINT_TRAJ_PT messages (a body of exactly 52 bytes), buffers the
  points of a download (at most ``max_points``, the RAPID buffer) and, on the END point,
  executes them one after the other as MoveAbsJ moves: each joint-interpolated with a
  smooth (zero-velocity) start and end, taking the point's duration or longer where the
  joint speed limits of the arm (:mod:`drivers.sim.model`) ask for it. A first point that
  is already where the arm stands is skipped. A new trajectory replaces the one running,
  and STOP stops the arm where it is. Only REQUESTs get a REPLY;
- the state port broadcasts JOINT_POSITION and STATUS at 10 Hz (TOPIC);
- a few Robot Web Services endpoints over HTTP (:class:`RwsEmulator`): the controller
  state, the operating mode and digital signals (the gripper's output).

The arm's joints (``q``, rad, the model's convention) and the drives' flags
(``drives_powered``, ``e_stopped``, ``error_code``) are plain attributes, so that another
part of the emulated controller (the EGM robot) shares them.

Fault injection (:class:`Faults`, settable while running): drop the connections after N
messages, delay every reply and broadcast, corrupt sent bytes, stall the state stream,
power the drives off.

What it does not reproduce is listed in docs/abb.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import random
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from cell.core.types import FloatArray
from drivers.abb import simple_message as sm
from drivers.abb.joints import from_controller, move_time, to_controller
from drivers.sim.model import IRB2000, ArmParameters

log = logging.getLogger(__name__)

MOTION_TICK_S = 0.004  # the emulated servo's update period (the IRC5's 4 ms)
#: A first trajectory point this close (rad, every joint) to where the arm stands is skipped,
#: as the RAPID motion task does (0.1°).
FIRST_POINT_NEAR_RAD = math.radians(0.1)


@dataclass
class Faults:
    """Fault injection; every field may change while the emulator runs.

    Attributes:
        drop_after: close the motion connection after it has read this many messages
            (None: never); counted per connection.
        delay_s: added before every reply and every state broadcast.
        corrupt_every: corrupt one random byte in every n-th frame sent (None: never).
        stall_state: the state port stops broadcasting (its connection stays open).
    """

    drop_after: int | None = None
    delay_s: float = 0.0
    corrupt_every: int | None = None
    stall_state: bool = False


@dataclass
class Segment:
    """One MoveAbsJ: from ``q0`` to ``q1`` (rad, model joints) over ``duration`` s."""

    q0: FloatArray
    q1: FloatArray
    duration: float


def _smoothstep(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


@dataclass
class EmulatorStats:
    """What the emulator has done (the tests read it)."""

    trajectories: int = 0  # trajectories started (END received)
    points_received: int = 0  # JOINT_TRAJ_PT messages read, STOP included
    points_executed: int = 0  # MoveAbsJ moves finished
    stops: int = 0
    refused: int = 0  # frames or trajectories not taken
    dropped_points: int = 0  # points past the buffer's size
    connections: dict[str, int] = field(default_factory=lambda: {"motion": 0, "state": 0})
    executed: list[list[tuple[float, ...]]] = field(default_factory=list)


class AbbControllerEmulator:
    """The emulated controller. ``await start()``, then connect to ``motion_port`` and
    ``state_port`` (0 picks free ports; read the attributes after ``start``).

    Args:
        host: where to listen.
        motion_port, state_port, rws_port: the ports (0: any free port; None: no RWS).
        max_points: the RAPID trajectory buffer's size.
        state_rate_hz: the state broadcast's rate.
        j23_coupled: the controller reports J3 against the horizontal (J2 + J3).
        params: the arm whose joint limits and speeds the moves respect.
        signals: the digital signals the I/O system has (name -> value).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        motion_port: int = 11000,
        state_port: int = 11002,
        rws_port: int | None = 8080,
        *,
        max_points: int = 200,
        state_rate_hz: float = 10.0,
        j23_coupled: bool = False,
        params: ArmParameters = IRB2000,
        signals: dict[str, int] | None = None,
        faults: Faults | None = None,
    ) -> None:
        self.host = host
        self.motion_port = motion_port
        self.state_port = state_port
        self.rws_port = rws_port
        self.max_points = max_points
        self.state_rate_hz = state_rate_hz
        self.coupled = j23_coupled
        self.params = params
        self.faults = faults or Faults()
        self.stats = EmulatorStats()
        # --- the shared controller state ---
        self.q: FloatArray = params.home.copy()
        self.drives_powered = True
        self.e_stopped = False
        self.error_code = 0
        self.signals: dict[str, int] = dict(signals or {"DO_GRIPPER": 0})
        # ---
        self._lo, self._hi = params.limits
        self._vmax = params.max_speed
        self._plan: list[Segment] = []
        self._motion_event = asyncio.Event()
        self._servers: list[asyncio.Server] = []
        self._tasks: set[asyncio.Task[Any]] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self._handlers: set[asyncio.Task[Any]] = set()
        self._locks = {"motion": asyncio.Lock(), "state": asyncio.Lock()}
        self._sent = 0
        self._rng = random.Random(0)
        self.rws: RwsEmulator | None = None

    # --- the controller ---------------------------------------------------------------

    @property
    def in_motion(self) -> bool:
        """Whether a move is executing."""
        return bool(self._plan)

    @property
    def motion_possible(self) -> bool:
        """Drives on, no emergency stop, no error."""
        return self.drives_powered and not self.e_stopped and self.error_code == 0

    def power_off(self) -> None:
        """Fault injection: the drives go off; the arm stops where it is."""
        self.drives_powered = False
        self._plan.clear()

    def power_on(self) -> None:
        """The drives come back on."""
        self.drives_powered = True

    def status(self) -> sm.Status:
        """The STATUS message the controller broadcasts now."""
        t = sm.TriState
        return sm.Status(
            drives_powered=t.TRUE if self.drives_powered else t.FALSE,
            e_stopped=t.TRUE if self.e_stopped else t.FALSE,
            error_code=self.error_code,
            in_error=t.TRUE if self.error_code else t.FALSE,
            in_motion=t.TRUE if self.in_motion else t.FALSE,
            mode=sm.Mode.AUTO,
            motion_possible=t.TRUE if self.motion_possible else t.FALSE,
        )

    def execute(self, points: list[sm.JointTrajPt]) -> None:
        """Replace the running motion with ``points`` (controller joints), MoveAbsJ by
        MoveAbsJ from where the arm stands."""
        segs: list[Segment] = []
        here = self.q.copy()
        for i, pt in enumerate(points):
            target = np.clip(from_controller(pt.joints, self.coupled), self._lo, self._hi)
            if i == 0 and float(np.max(np.abs(target - here))) <= FIRST_POINT_NEAR_RAD:
                continue  # the first point is the current position
            dur = move_time(here, target, max(float(pt.duration), 0.0), self._vmax)
            segs.append(Segment(here, target, dur))
            here = target
        self.stats.trajectories += 1
        self.stats.executed.append(tuple(tuple(p.joints[:6]) for p in points))  # type: ignore[arg-type]
        self._plan[:] = segs
        self._motion_event.set()

    def stop_motion(self) -> None:
        """STOP: the arm stops where it is, the trajectory is dropped."""
        self._plan.clear()
        self.stats.stops += 1

    async def _motion(self) -> None:
        """The motion task: runs the plan's MoveAbsJ moves at the 4 ms servo tick."""
        while True:
            await self._motion_event.wait()
            self._motion_event.clear()
            while self._plan:
                seg = self._plan[0]
                t0 = time.monotonic()
                while self._plan and self._plan[0] is seg:
                    s = (time.monotonic() - t0) / seg.duration if seg.duration > 0 else 1.0
                    self.q = seg.q0 + (seg.q1 - seg.q0) * _smoothstep(s)
                    if s >= 1.0:
                        self._plan.pop(0)
                        self.stats.points_executed += 1
                        break
                    await asyncio.sleep(MOTION_TICK_S)
                if self._plan and self._plan[0] is not seg:
                    # replaced mid-move: the new plan starts where the arm is now
                    self._plan[0] = Segment(self.q.copy(), self._plan[0].q1, self._plan[0].duration)

    # --- the sockets --------------------------------------------------------------------

    async def start(self) -> None:
        """Start listening (and the motion task)."""
        motion = await asyncio.start_server(self._serve_motion, self.host, self.motion_port)
        state = await asyncio.start_server(self._serve_state, self.host, self.state_port)
        self._servers += [motion, state]
        self.motion_port = motion.sockets[0].getsockname()[1]
        self.state_port = state.sockets[0].getsockname()[1]
        if self.rws_port is not None:
            self.rws = RwsEmulator(self, self.host, self.rws_port)
            await self.rws.start()
            self.rws_port = self.rws.port
        self._spawn(self._motion())
        log.info(
            "emulated IRC5 on %s: motion %d, state %d, RWS %s",
            self.host,
            self.motion_port,
            self.state_port,
            self.rws_port,
        )

    def _spawn(self, coro: Awaitable[Any]) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def close(self) -> None:
        """Stop listening and drop every client."""
        for server in self._servers:
            server.close()
        self.drop_connections()
        for task in [*self._tasks, *self._handlers]:
            task.cancel()
        for task in list(self._handlers):
            with contextlib.suppress(BaseException):
                await task
        for task in list(self._tasks):
            with contextlib.suppress(BaseException):
                await task
        if self.rws is not None:
            await self.rws.close()
        for server in self._servers:
            with contextlib.suppress(Exception):
                await server.wait_closed()

    def drop_connections(self) -> None:
        """Fault injection: close every client connection now (the ports keep listening)."""
        for w in list(self._writers):
            w.close()

    def url(self) -> str:
        """The RWS base URL (for the driver's ``rws.url``)."""
        return f"http://{self.host}:{self.rws_port}"

    async def _send(self, writer: asyncio.StreamWriter, frame: bytes) -> None:
        if self.faults.delay_s > 0:
            await asyncio.sleep(self.faults.delay_s)
        self._sent += 1
        n = self.faults.corrupt_every
        if n is not None and self._sent % n == 0:
            buf = bytearray(frame)
            i = self._rng.randrange(len(buf))
            buf[i] ^= 1 + self._rng.randrange(255)
            frame = bytes(buf)
        writer.write(frame)
        await writer.drain()

    async def _one_client(
        self,
        port: str,
        writer: asyncio.StreamWriter,
        body: Callable[[], Awaitable[None]],
    ) -> None:
        """Serve one client at a time on ``port``: the next one waits for the lock."""
        self._writers.add(writer)
        me = asyncio.current_task()
        if me is not None:
            self._handlers.add(me)
        try:
            async with self._locks[port]:
                self.stats.connections[port] += 1
                await body()
        except (ConnectionError, asyncio.IncompleteReadError, OSError) as err:
            log.info("%s client left: %s", port, err)
        except asyncio.CancelledError:
            # the emulator is shutting down; asyncio's stream server would log a
            # cancelled handler as an error
            pass
        finally:
            self._writers.discard(writer)
            if me is not None:
                self._handlers.discard(me)
            writer.close()

    async def _serve_motion(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        parser = sm.FrameParser(name="emulator motion")
        buffer: list[sm.JointTrajPt] = []
        count = 0

        async def body() -> None:
            nonlocal count
            while True:
                data = await reader.read(4096)
                if not data:
                    return
                msgs = parser.feed(data)
                # A frame the server cannot read (wrong type, a body that is not 52 bytes)
                # is logged and gets no reply, as the RAPID server raises and skips it.
                self.stats.refused += len(parser.rejected)
                if parser.desynced:
                    log.warning("motion: stream lost; closing the connection")
                    return
                for msg in msgs:
                    count += 1
                    await self._on_motion(writer, msg, buffer)
                    drop = self.faults.drop_after
                    if drop is not None and count >= drop:
                        log.warning("fault injection: dropping the motion link after %d", count)
                        return

        await self._one_client("motion", writer, body)

    async def _on_motion(
        self, writer: asyncio.StreamWriter, msg: sm.Message, buffer: list[sm.JointTrajPt]
    ) -> None:
        pt = msg.body
        if isinstance(pt, sm.Ping):
            # an extension: the RAPID server reads trajectory points only
            if msg.comm_type == sm.CommType.REQUEST:
                await self._send(writer, sm.encode(pt, sm.CommType.REPLY, sm.ReplyCode.SUCCESS))
            return
        if not isinstance(pt, sm.JointTrajPt):
            self.stats.refused += 1
            log.warning("motion: a %s message is not a trajectory point", msg.msg_type.name)
            return
        ok = self._on_point(pt, buffer)
        if msg.comm_type == sm.CommType.REQUEST:
            code = sm.ReplyCode.SUCCESS if ok else sm.ReplyCode.FAILURE
            await self._send(writer, sm.encode_reply(sm.MsgType.JOINT_TRAJ_PT, code))

    def _on_point(self, pt: sm.JointTrajPt, buffer: list[sm.JointTrajPt]) -> bool:
        self.stats.points_received += 1
        seq = pt.seq
        if seq == sm.SpecialSeq.STOP:
            buffer.clear()
            self.stop_motion()
            return True
        if seq == sm.SpecialSeq.START_STREAMING:
            # not a code the RAPID server knows: it is taken as a plain point there; the
            # emulator refuses it so that a client that tries to stream finds out
            log.warning("motion: streaming is not supported by this server")
            self.stats.refused += 1
            return False
        if seq == sm.SpecialSeq.START_DOWNLOAD:
            buffer.clear()
        if len(buffer) >= self.max_points:
            # as the RAPID server: the point is dropped with a warning, the reply is SUCCESS
            log.warning("motion: trajectory is at its maximum of %d points", self.max_points)
            self.stats.dropped_points += 1
        else:
            buffer.append(pt)
        if seq == sm.SpecialSeq.END:
            points = list(buffer)
            buffer.clear()
            if not self.motion_possible:
                log.warning("motion: motors off; the trajectory is not executed")
                self.stats.refused += 1
                return True
            self.execute(points)
        return True

    async def _serve_state(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        async def body() -> None:
            period = 1.0 / self.state_rate_hz
            next_t = time.monotonic()
            while not reader.at_eof():
                if not self.faults.stall_state:
                    q = to_controller(self.q, self.coupled)
                    await self._send(writer, sm.encode(sm.JointPosition(0, tuple(q))))
                    await self._send(writer, sm.encode(self.status()))
                next_t += period
                await asyncio.sleep(max(0.0, next_t - time.monotonic()))

        await self._one_client("state", writer, body)


class RwsEmulator:
    """The Robot Web Services endpoints the driver uses, over plain HTTP/1.1.

    ``GET /rw/panel/ctrlstate``, ``GET /rw/panel/opmode``,
    ``GET /rw/iosystem/signals/{network}/{unit}/{name}`` and the same with
    ``POST ...?action=set`` (form body ``lvalue=0|1``). Answers in RWS's JSON
    (``?json=1``). Authentication is not checked.
    """

    def __init__(self, controller: AbbControllerEmulator, host: str, port: int) -> None:
        self.controller = controller
        self.host = host
        self.port = port
        self.requests = 0
        self._server: asyncio.Server | None = None
        self._clients: dict[asyncio.Task[Any], asyncio.StreamWriter] = {}

    async def start(self) -> None:
        """Listen."""
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]

    async def close(self) -> None:
        """Stop listening and close every client connection (RWS clients keep theirs open)."""
        if self._server is not None:
            self._server.close()
        for task, writer in list(self._clients.items()):
            writer.close()
            task.cancel()
        for task in list(self._clients):
            with contextlib.suppress(BaseException):
                await task

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        me = asyncio.current_task()
        if me is not None:
            self._clients[me] = writer
        try:
            while True:
                line = await reader.readline()
                if not line:
                    return
                method, target, _ = line.decode("latin-1").split(" ", 2)
                headers: dict[str, str] = {}
                while (h := await reader.readline()) not in (b"\r\n", b"\n", b""):
                    k, _, v = h.decode("latin-1").partition(":")
                    headers[k.strip().lower()] = v.strip()
                body = await reader.readexactly(int(headers.get("content-length", "0")))
                status, payload = self.handle(method, target, body.decode("latin-1"))
                self.requests += 1
                data = b"" if payload is None else json.dumps(payload).encode()
                reason = {200: "OK", 204: "No Content", 400: "Bad Request", 404: "Not Found"}
                head = f"HTTP/1.1 {status} {reason.get(status, 'Error')}\r\n"
                if payload is not None:
                    head += "Content-Type: application/json\r\n"
                head += f"Content-Length: {len(data)}\r\n\r\n"
                writer.write(head.encode() + data)
                await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError, ValueError):
            return
        except asyncio.CancelledError:
            return  # shutting down (see AbbControllerEmulator._one_client)
        finally:
            if me is not None:
                self._clients.pop(me, None)
            writer.close()

    def handle(self, method: str, target: str, body: str) -> tuple[int, Any]:
        """(status, JSON payload or None) for one request."""
        url = urlsplit(target)
        parts = [p for p in url.path.split("/") if p]
        query = parse_qs(url.query)
        c = self.controller
        if method == "GET" and parts == ["rw", "panel", "ctrlstate"]:
            state = (
                "emergencystop" if c.e_stopped else "motoron" if c.drives_powered else "motoroff"
            )
            return 200, {"_embedded": {"_state": [{"ctrlstate": state}]}}
        if method == "GET" and parts == ["rw", "panel", "opmode"]:
            return 200, {"_embedded": {"_state": [{"opmode": "AUTO"}]}}
        if len(parts) == 6 and parts[:3] == ["rw", "iosystem", "signals"]:
            name = parts[5]
            if name not in c.signals:
                return 400, _rws_error(-1073445865, f"signal {name} does not exist")
            if method == "GET":
                return 200, {
                    "_embedded": {"_state": [{"name": name, "lvalue": str(c.signals[name])}]}
                }
            if method == "POST" and query.get("action") == ["set"]:
                value = parse_qs(body).get("lvalue", [""])[0]
                if value not in ("0", "1"):
                    return 400, _rws_error(-1073445859, "lvalue must be 0 or 1")
                c.signals[name] = int(value)
                return 204, None
        return 404, _rws_error(-1073442810, f"no resource {url.path}")


def _rws_error(code: int, msg: str) -> dict[str, Any]:
    return {"_embedded": {"status": {"code": code, "msg": msg}}}


async def run_emulator(emulator: AbbControllerEmulator, stop: asyncio.Event | None = None) -> None:
    """Start ``emulator`` and serve until ``stop`` is set (or forever)."""
    await emulator.start()
    try:
        await (stop or asyncio.Event()).wait()
    finally:
        await emulator.close()
