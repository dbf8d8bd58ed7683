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
messages, delay every reply and broadcast, corrupt sent bytes, stall the state stream.
The controller's own faults (:meth:`AbbControllerEmulator.set_fault`, also over HTTP at
``POST /emulator/fault`` on the RWS port, emulator-only): an e-stop, the drives off,
manual mode, a controller error, a joint that stalls or lags. See :data:`FAULT_NAMES`.

What it does not reproduce is listed in docs/abb.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import random
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Final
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
        stalled_joints: joints (1..6) that do not move when commanded (a seized axis or
            a brake that did not release); the others follow.
        lag_s: joint (1..6) -> extra delay (s) with which it follows its commanded
            position (a drive that lags).
    """

    drop_after: int | None = None
    delay_s: float = 0.0
    corrupt_every: int | None = None
    stall_state: bool = False
    stalled_joints: set[int] = field(default_factory=set)
    lag_s: dict[int, float] = field(default_factory=dict)


#: The controller faults of :meth:`AbbControllerEmulator.set_fault` (and ``--fault``).
FAULT_NAMES: Final = (
    "estop",
    "motors-off",
    "manual",
    "controller-error",
    "stall-joint",
    "lag-joint",
)
#: The error number a ``controller-error`` raises unless given one (an IRC5 motion
#: supervision error's number, as an example).
DEFAULT_ERROR_CODE: Final = 50204
#: The longest lag a joint may be given (s): the history kept for it.
MAX_LAG_S: Final = 5.0


class FaultError(ValueError):
    """A fault request the emulator cannot take (unknown name, bad joint or value)."""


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
        self._q: FloatArray = params.home.copy()  # where the arm is (measured)
        self.drives_powered = True
        self.e_stopped = False
        self.error_code = 0
        self.manual = False
        # what the servo commands; the arm follows it unless a joint stalls or lags
        self._desired: FloatArray = self._q.copy()
        self._history: deque[tuple[float, FloatArray]] = deque()
        self._catching_up: set[int] = set()  # 0-based joints released from a fault
        self._t_follow = time.monotonic()
        self._follow_lock = threading.Lock()  # the EGM robot drives from its own thread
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

    @property
    def rapid_running(self) -> bool:
        """The RAPID program executes: it stops on an e-stop, with the drives off or on an
        error, until the operator starts it again (here: the fault cleared)."""
        return self.motion_possible

    def power_off(self) -> None:
        """Fault injection: the drives go off; the arm stops where it is."""
        self.drives_powered = False
        self._halt_hard()

    def power_on(self) -> bool:
        """The drives come back on (refused while the e-stop is engaged, as the IRC5's
        motors-on button is); whether they are on now."""
        if not self.e_stopped:
            self.drives_powered = True
        return self.drives_powered

    def _halt_hard(self) -> None:
        """A category 0 stop: the trajectory is dropped and the brakes hold every joint
        where it is now; the commanded position becomes the measured one."""
        self._plan.clear()
        with self._follow_lock:
            self._desired = self._q.copy()
            self._history.clear()
            self._catching_up.clear()

    # --- the controller's faults ---------------------------------------------------------

    def set_fault(
        self, name: str, on: bool, *, joint: int | None = None, value: float | None = None
    ) -> None:
        """Inject (``on``) or clear a controller fault (one of :data:`FAULT_NAMES`).

        - ``estop``: e-stop engaged, drives off, the arm stops at once (category 0, the
          IRC5's default for its emergency stop). Clearing it releases the button only:
          the drives stay off until ``motors-off`` is cleared.
        - ``motors-off``: the drives go off and the arm stops at once; clearing it
          switches them on (refused while the e-stop is engaged).
        - ``manual``: the operating mode is manual (the key switch); the emulator does
          not reduce the speed itself.
        - ``controller-error``: an error (``value``: its number, default
          :data:`DEFAULT_ERROR_CODE`); the arm stops, motion is not possible.
        - ``stall-joint`` (``joint`` 1..6): that joint no longer moves when commanded.
        - ``lag-joint`` (``joint`` 1..6, ``value`` the lag in s, up to ``MAX_LAG_S``): it
          follows its commanded position that much later.

        Raises:
            FaultError: an unknown name, a joint outside 1..6, a bad value, or motors on
                while the e-stop is engaged.
        """
        if name == "estop":
            if on:
                self.e_stopped = True
                self.drives_powered = False
                self._halt_hard()
            else:
                self.e_stopped = False
        elif name == "motors-off":
            if on:
                self.power_off()
            elif self.e_stopped:
                raise FaultError("the drives cannot be switched on while the e-stop is engaged")
            else:
                self.drives_powered = True
        elif name == "manual":
            self.manual = on
        elif name == "controller-error":
            code = DEFAULT_ERROR_CODE if value is None else int(value)
            if on and code == 0:
                raise FaultError("a controller error needs a non-zero error number")
            self.error_code = code if on else 0
            if on:
                self._halt_hard()
        elif name in ("stall-joint", "lag-joint"):
            if joint is None or not 1 <= joint <= len(self.q):
                raise FaultError(f"{name} needs a joint 1..{len(self.q)}, got {joint!r}")
            with self._follow_lock:
                if name == "stall-joint":
                    self._set_stall(joint, on)
                else:
                    self._set_lag(joint, on, value)
        else:
            raise FaultError(f"unknown fault {name!r}; one of {', '.join(FAULT_NAMES)}")

    def _set_stall(self, joint: int, on: bool) -> None:
        if on:
            self.faults.stalled_joints.add(joint)
        elif joint in self.faults.stalled_joints:
            self.faults.stalled_joints.discard(joint)
            self._catching_up.add(joint - 1)  # it resumes within its speed limit

    def _set_lag(self, joint: int, on: bool, value: float | None) -> None:
        if on:
            lag = 0.0 if value is None else float(value)
            if not (math.isfinite(lag) and 0.0 < lag <= MAX_LAG_S):
                raise FaultError(f"lag-joint needs a lag in (0, {MAX_LAG_S:g}] s, got {value!r}")
            if not self.faults.lag_s:  # the history is kept only while a joint lags
                self._history.clear()
                self._history.append((time.monotonic(), self._desired.copy()))
            self.faults.lag_s[joint] = lag
        elif self.faults.lag_s.pop(joint, None) is not None:
            self._catching_up.add(joint - 1)

    def active_faults(self) -> dict[str, Any]:
        """The faults injected now (``GET /emulator/faults``)."""
        f = self.faults
        return {
            "estop": self.e_stopped,
            "motors_off": not self.drives_powered,
            "manual": self.manual,
            "controller_error": self.error_code or None,
            "stalled_joints": sorted(f.stalled_joints),
            "lag_ms": {str(j): round(lag * 1e3, 3) for j, lag in sorted(f.lag_s.items())},
            "drop_after": f.drop_after,
            "delay_ms": round(f.delay_s * 1e3, 3),
            "corrupt_every": f.corrupt_every,
            "stall_state": f.stall_state,
        }

    # --- the arm's joints ------------------------------------------------------------------

    @property
    def q(self) -> FloatArray:
        """Where the arm is (rad, model joints)."""
        return self._q

    @q.setter
    def q(self, value: FloatArray) -> None:
        """Put the arm at ``value`` (rad) at once, commanded there too (a teleport)."""
        with self._follow_lock:
            self._q = np.array(value, dtype=float)
            self._desired = self._q.copy()
            self._history.clear()
            self._catching_up.clear()

    def commanded(self) -> FloatArray:
        """Where the servo commands the arm (rad, model joints); ``q`` is where it is."""
        with self._follow_lock:
            return self._desired.copy()

    def drive(self, q_des: FloatArray) -> None:
        """The servo's output: command ``q_des`` (rad); the arm follows it, except a
        stalled joint (which stays) and a lagging one (which follows late)."""
        with self._follow_lock:
            now = time.monotonic()
            self._desired = np.array(q_des, dtype=float)
            if self.faults.lag_s:
                self._history.append((now, self._desired.copy()))
            self._follow(now)

    def _follow(self, now: float) -> None:
        """Move the measured joints after the commanded ones (under ``_follow_lock``)."""
        f = self.faults
        dt = max(now - self._t_follow, 0.0)
        self._t_follow = now
        if not f.stalled_joints and not f.lag_s and not self._catching_up:
            self._q = self._desired.copy()
            return
        target = self._desired.copy()
        if f.lag_s:
            horizon = now - max(f.lag_s.values()) - 0.1
            while len(self._history) > 1 and self._history[1][0] <= horizon:
                self._history.popleft()
            for j, lag in f.lag_s.items():
                target[j - 1] = self._desired_at(now - lag)[j - 1]
        q = self._q
        for j in f.stalled_joints:
            target[j - 1] = q[j - 1]
        for j in list(self._catching_up):
            step = self._vmax[j] * max(dt, MOTION_TICK_S)
            target[j] = q[j] + min(max(target[j] - q[j], -step), step)
            if abs(target[j] - self._desired[j]) < 1e-9:
                self._catching_up.discard(j)
        self._q = target  # one reference swap: readers on other threads see old or new

    def _desired_at(self, t: float) -> FloatArray:
        """The commanded joints at time ``t`` (the latest entry not after it)."""
        best = self._history[0][1] if self._history else self._desired
        for ti, qi in self._history:
            if ti > t:
                break
            best = qi
        return best

    async def _joint_faults(self) -> None:
        """While a joint lags or catches up, its position moves on with no new command."""
        while True:
            await asyncio.sleep(MOTION_TICK_S)
            if self.faults.lag_s or self._catching_up:
                with self._follow_lock:
                    self._follow(time.monotonic())

    def status(self) -> sm.Status:
        """The STATUS message the controller broadcasts now."""
        t = sm.TriState
        return sm.Status(
            drives_powered=t.TRUE if self.drives_powered else t.FALSE,
            e_stopped=t.TRUE if self.e_stopped else t.FALSE,
            error_code=self.error_code,
            in_error=t.TRUE if self.error_code else t.FALSE,
            in_motion=t.TRUE if self.in_motion else t.FALSE,
            mode=sm.Mode.MANUAL if self.manual else sm.Mode.AUTO,
            motion_possible=t.TRUE if self.motion_possible else t.FALSE,
        )

    def execute(self, points: list[sm.JointTrajPt]) -> None:
        """Replace the running motion with ``points`` (controller joints), MoveAbsJ by
        MoveAbsJ from where the arm stands."""
        segs: list[Segment] = []
        here = self.commanded()  # the controller plans from where it commands the arm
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
                    self.drive(seg.q0 + (seg.q1 - seg.q0) * _smoothstep(s))
                    if s >= 1.0:
                        self._plan.pop(0)
                        self.stats.points_executed += 1
                        break
                    await asyncio.sleep(MOTION_TICK_S)
                if self._plan and self._plan[0] is not seg:
                    # replaced mid-move: the new plan starts where the arm is now
                    nxt = self._plan[0]
                    self._plan[0] = Segment(self.commanded(), nxt.q1, nxt.duration)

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
        self._spawn(self._joint_faults())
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

    Beside them, emulator-only: ``GET /emulator/faults`` and ``POST /emulator/fault``
    (:meth:`_emulator`), the fault injection of a running emulator.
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
            mode = "MANR" if c.manual else "AUTO"
            return 200, {"_embedded": {"_state": [{"opmode": mode}]}}
        if parts[:1] == ["emulator"]:
            return self._emulator(method, parts, body)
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

    def _emulator(self, method: str, parts: list[str], body: str) -> tuple[int, Any]:
        """The emulator's own fault endpoint (no RWS resource; a real IRC5 has none).

        ``GET /emulator/faults``: the faults injected now. ``POST /emulator/fault`` with
        a JSON body ``{"fault": name, "on": bool, "joint": 1..6, "ms": lag, "code": n}``
        (``joint`` for stall-joint and lag-joint, ``ms`` for lag-joint, ``code`` for
        controller-error): 200 and the faults now, or 400 ``{"error": sentence}``.
        """
        c = self.controller
        if method == "GET" and parts == ["emulator", "faults"]:
            return 200, c.active_faults()
        if method == "POST" and parts == ["emulator", "fault"]:
            try:
                req = json.loads(body or "{}")
                if not isinstance(req, dict) or not isinstance(req.get("fault"), str):
                    raise FaultError('give a JSON object {"fault": name, "on": true|false}')
                on = req.get("on", True)
                joint = req.get("joint")
                ms = req.get("ms")
                code = req.get("code")
                if not isinstance(on, bool):
                    raise FaultError('"on" is true or false')
                if joint is not None and (isinstance(joint, bool) or not isinstance(joint, int)):
                    raise FaultError('"joint" is a joint number 1..6')
                for key, v in (("ms", ms), ("code", code)):
                    if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)):
                        raise FaultError(f'"{key}" is a number')
                value = None if ms is None else float(ms) / 1e3
                if req["fault"] == "controller-error":
                    value = None if code is None else float(code)
                c.set_fault(req["fault"], on, joint=joint, value=value)
            except ValueError as err:  # FaultError, and json's JSONDecodeError
                return 400, {"error": str(err)}
            return 200, c.active_faults()
        return 404, _rws_error(-1073442810, f"no resource /{'/'.join(parts)}")


def _rws_error(code: int, msg: str) -> dict[str, Any]:
    return {"_embedded": {"status": {"code": code, "msg": msg}}}


async def run_emulator(emulator: AbbControllerEmulator, stop: asyncio.Event | None = None) -> None:
    """Start ``emulator`` and serve until ``stop`` is set (or forever)."""
    await emulator.start()
    try:
        await (stop or asyncio.Event()).wait()
    finally:
        await emulator.close()
