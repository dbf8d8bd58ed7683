"""The UDP side of EGM: a loop that answers every robot message at once, in its own process.

:class:`EgmLink` is the loop: woken by a datagram, it drains the socket, answers the newest
valid ``EgmRobot`` with an ``EgmSensor`` that carries a fresh seqno and the reference for
that instant (clamped to the joint speed limits), and keeps the feedback. It runs in a
thread (``open``), or, through :class:`EgmLinkProcess`, in a child process of its own, so
that no thread of the cell's process can keep it waiting for the GIL: a CPU-bound Python
thread beside an in-process link makes it miss most cycles (``cell bench abb`` measures
it). The two processes share two small blocks of memory, each written by one side only
under a sequence counter (a seqlock): the commands (parent to link) and the feedback,
the active reference and the counters (link to parent). Neither side ever waits on the
other.

Units: rad, rad/s, s; times are ``time.monotonic()`` (one clock for both processes).
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Final, Literal, NamedTuple

import numpy as np

from cell.core.errors import DriverUnavailable
from cell.core.types import N_JOINTS, FloatArray
from drivers.abb.egm import (
    MAX_DATAGRAM,
    MCI_STATES,
    EgmCodecError,
    RobotMessage,
    SensorMessage,
    decode_robot,
    encode_sensor,
)
from drivers.sim.model import IRB2000

__all__ = ["CYCLE_S", "EgmLink", "EgmLinkProcess", "LinkStats"]

log = logging.getLogger(__name__)

CYCLE_S: Final = 0.004  # EGM's 250 Hz
_MAX_RAMP_S: Final = 0.1  # a stream() after a pause ramps over at most this
_TURNAROUNDS: Final = 20_000  # last replies kept for the figures (80 s at 250 Hz)
# Minimum jerk s(u) = 10u³ − 15u⁴ + 6u⁵: peak speed 1.875·Δ/T, peak accel 5.7735·Δ/T².
_MJ_SPEED: Final = 1.875
_MJ_ACCEL: Final = 5.7735


def _min_jerk(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


@dataclass
class _Reference:
    """The joint reference as a function of time: ``q_from`` at ``t0`` to ``q_to`` at ``t1``."""

    q_from: FloatArray
    q_to: FloatArray
    t0: float
    t1: float
    shape: Literal["linear", "min_jerk"] = "linear"
    command_id: int = 0

    def at(self, t: float) -> FloatArray:
        if t >= self.t1 or self.t1 <= self.t0:
            return self.q_to
        u = max(t - self.t0, 0.0) / (self.t1 - self.t0)
        s = _min_jerk(u) if self.shape == "min_jerk" else u
        return self.q_from + s * (self.q_to - self.q_from)


@dataclass
class LinkStats:
    """What the EGM thread counted since ``connect``.

    Attributes:
        replies: robot messages answered.
        drained: stale datagrams read and dropped because a newer one had queued.
        foreign: datagrams from a host other than the controller.
        bad: datagrams that were no valid EgmRobot (or had no 6 joints).
        timeouts: times the robot went silent for longer than ``timeout_ms``.
        max_gap_s: the longest interval between two robot messages, s.
        turnaround_s: for the latest replies, wake-up on the message to reply sent, s.
    """

    replies: int = 0
    drained: int = 0
    foreign: int = 0
    bad: int = 0
    timeouts: int = 0
    max_gap_s: float = 0.0
    turnaround_s: deque[float] = field(default_factory=lambda: deque(maxlen=_TURNAROUNDS))


class _Feedback(NamedTuple):
    msg: RobotMessage
    q: FloatArray  # the cell's joint convention, rad
    dq: FloatArray
    t: float  # monotonic receive time, s


class EgmLink:
    """The UDP side of EGM: a thread that answers every robot message at once.

    Args:
        bind: local (address, port) to listen on.
        host: the controller's address; datagrams from elsewhere are ignored. None
            accepts any sender (the emulator's tests).
        max_speed: per-joint speed limits of the reference, rad/s.
        timeout_s: robot silence longer than this is a fault.
        j23_coupled: convert between the cell's J3 and a parallel-linkage controller's.
        fifo_priority: SCHED_FIFO priority for the thread, or None for normal.
    """

    def __init__(
        self,
        bind: tuple[str, int],
        host: str | None,
        max_speed: FloatArray,
        timeout_s: float,
        *,
        j23_coupled: bool = False,
        fifo_priority: int | None = None,
    ) -> None:
        self.bind = bind
        self.host = host
        self.max_speed = np.asarray(max_speed, dtype=float)
        self.timeout_s = timeout_s
        self.j23_coupled = j23_coupled
        self.fifo_priority = fifo_priority
        self.priority = "normal"
        self.stats = LinkStats()
        self.address: tuple[str, int] | None = None  # where the robot sends from
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._feedback: _Feedback | None = None
        self._ref: _Reference | None = None
        self._last_sent: FloatArray | None = None
        self._t_last_sent = 0.0
        self._seqno = 0
        self._command_id = 0
        self._last_stream_t: float | None = None
        self._silent = False
        self.bridge: _ChildBridge | None = None  # set in the link's own process

    # --- the controller's joint convention ----------------------------------------------

    def _from_robot(self, q: FloatArray) -> FloatArray:
        if self.j23_coupled:
            q = q.copy()
            q[2] -= q[1]
        return q

    def _to_robot(self, q: FloatArray) -> FloatArray:
        if self.j23_coupled:
            q = q.copy()
            q[2] += q[1]
        return q

    # --- lifecycle ----------------------------------------------------------------------

    def open(self) -> None:
        """Bind the socket and start the thread; raises ``OSError`` when the port is taken."""
        self.bind_socket()
        self.start()

    def bind_socket(self) -> None:
        """Bind the socket (datagrams queue from now on); raises ``OSError``."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(self.bind)
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self._sock = sock
        self.bind = sock.getsockname()

    def start(self) -> None:
        """Start answering on the bound socket."""
        assert self._sock is not None, "bind_socket() first"
        self._stop.clear()
        self._thread = threading.Thread(target=self._main, name="egm-link", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread and close the socket (the robot then times out and holds)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    # --- what the driver reads and sets ---------------------------------------------------

    def feedback(self) -> _Feedback | None:
        """The freshest robot message, or None before the first."""
        return self._feedback

    def _active(self) -> _Reference | None:
        """The reference the robot is being sent."""
        return self._ref

    def silent_for(self, now: float | None = None) -> float:
        """Seconds since the last robot message (inf before the first)."""
        fb = self.feedback()
        if fb is None:
            return math.inf
        return (time.monotonic() if now is None else now) - fb.t

    @property
    def lost(self) -> bool:
        """The robot has been silent for longer than the timeout."""
        return self.silent_for() > self.timeout_s

    def reference_now(self) -> FloatArray | None:
        """The reference as it is being sent now (rad), or None before the first message."""
        with self._lock:
            ref = self._active()
            return None if ref is None else ref.at(time.monotonic()).copy()

    def set_stream(self, q: FloatArray) -> int:
        """Ramp the reference to ``q`` over one control period; returns the command id."""
        now = time.monotonic()
        with self._lock:
            period = CYCLE_S if self._last_stream_t is None else now - self._last_stream_t
            self._last_stream_t = now
            period = min(max(period, CYCLE_S), _MAX_RAMP_S)
            return self._replace(q, now, now + period, "linear")

    def set_move(self, q: FloatArray, duration: float) -> tuple[int, float]:
        """Start a minimum-jerk move to ``q``; returns (command id, planned end time)."""
        now = time.monotonic()
        with self._lock:
            start = self._start_point(now)
            delta = np.abs(q - start)
            accel = IRB2000.max_accel if len(delta) == N_JOINTS else self.max_speed * 10
            t_speed = float(np.max(_MJ_SPEED * delta / self.max_speed))
            t_accel = float(np.max(np.sqrt(_MJ_ACCEL * delta / accel)))
            t = max(duration, t_speed, t_accel, CYCLE_S)
            self._last_stream_t = None
            return self._replace(q, now, now + t, "min_jerk"), now + t

    def set_hold(self) -> int:
        """Hold the reference where it is now."""
        now = time.monotonic()
        with self._lock:
            self._last_stream_t = None
            start = self._start_point(now)
            return self._replace(start, now, now, "linear")

    def command_id(self) -> int:
        """The id of the command the reference now follows."""
        return self._command_id

    def _start_point(self, now: float) -> FloatArray:
        ref = self._active()
        if ref is not None:
            return ref.at(now).copy()
        fb = self.feedback()
        if fb is not None:
            return fb.q.copy()
        raise DriverUnavailable("no EGM message from the robot yet: its position is unknown")

    def _replace(
        self, q: FloatArray, t0: float, t1: float, shape: Literal["linear", "min_jerk"]
    ) -> int:
        start = self._start_point(t0)
        self._command_id += 1
        self._ref = _Reference(
            start, np.array(q, dtype=float), t0, t1, shape, command_id=self._command_id
        )
        return self._command_id

    # --- the thread -----------------------------------------------------------------------

    def _main(self) -> None:
        if self.fifo_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo_priority))
                self.priority = f"SCHED_FIFO {self.fifo_priority}"
            except (AttributeError, OSError) as exc:
                self.priority = f"normal (SCHED_FIFO not allowed: {exc})"
        sock = self._sock
        assert sock is not None
        bridge = self.bridge
        while not self._stop.is_set():
            if bridge is not None and bridge.stop_requested():
                return
            try:
                ready, _, _ = select.select([sock], [], [], 0.02)
            except (OSError, ValueError):
                return  # closed under us
            t_wake = time.monotonic()
            if not ready:
                self._check_silence(t_wake)
                continue
            queued = self._drain(sock)
            # The newest valid message is answered; older ones are stale.
            for data, addr in reversed(queued):
                try:
                    msg = decode_robot(data)
                    if len(msg.q) != N_JOINTS:
                        raise EgmCodecError(f"{len(msg.q)} joints, not {N_JOINTS}")
                except EgmCodecError as exc:
                    self.stats.bad += 1
                    if self.stats.bad <= 5:
                        log.warning("EGM: dropped a datagram from %s: %s", addr, exc)
                    continue
                self._answer(sock, msg, addr, t_wake)
                break

    def _drain(self, sock: socket.socket) -> list[tuple[bytes, tuple[str, int]]]:
        """Read every queued datagram from the controller, oldest first."""
        queued: list[tuple[bytes, tuple[str, int]]] = []
        while True:
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # an ICMP error from an earlier send; nothing to read
            if self.host is not None and addr[0] != self.host:
                self.stats.foreign += 1
                continue
            queued.append((data, addr))
        if len(queued) > 1:
            self.stats.drained += len(queued) - 1
        return queued

    def _answer(
        self, sock: socket.socket, msg: RobotMessage, addr: tuple[str, int], t_wake: float
    ) -> None:
        q_fb = self._from_robot(msg.q)
        prev = self._feedback
        with self._lock:
            if self.bridge is not None:
                cmd = self.bridge.poll_command()
                if cmd is not None:
                    self._ref = cmd
            resumed = prev is None or t_wake - prev.t > self.timeout_s
            if resumed:
                # First message, or the first after a silence: start from the robot itself.
                self._command_id += 1
                self._ref = _Reference(q_fb, q_fb, t_wake, t_wake, command_id=self._command_id)
                self._last_sent = q_fb
                self._t_last_sent = t_wake - CYCLE_S
                self._last_stream_t = None
            assert self._ref is not None and self._last_sent is not None
            target = self._ref.at(t_wake)
            dt = min(max(t_wake - self._t_last_sent, CYCLE_S), 2 * CYCLE_S)
            lim = self.max_speed * dt
            ref = self._last_sent + np.minimum(np.maximum(target - self._last_sent, -lim), lim)
            self._last_sent = ref
            self._t_last_sent = t_wake
        self._seqno = (self._seqno + 1) % 2**32
        out = encode_sensor(
            SensorMessage(seqno=self._seqno, tm_ms=int(t_wake * 1000), q=self._to_robot(ref))
        )
        try:
            sock.sendto(out, addr)
        except OSError as exc:
            log.warning("EGM: reply to %s failed: %s", addr, exc)
            return
        t_sent = time.monotonic()
        self.stats.replies += 1
        self.stats.turnaround_s.append(t_sent - t_wake)
        dq = np.zeros(N_JOINTS)
        if prev is not None and not resumed:
            gap = t_wake - prev.t
            self.stats.max_gap_s = max(self.stats.max_gap_s, gap)
            dt_robot = ((msg.tm_ms - prev.msg.tm_ms) % 2**32) * 1e-3
            dt_fb = dt_robot if 0 < dt_robot < 1.0 else gap
            if dt_fb > 0:
                dq = (q_fb - prev.q) / dt_fb
        self.address = addr
        self._silent = False
        self._feedback = _Feedback(msg=msg, q=q_fb, dq=dq, t=t_wake)
        if self.bridge is not None:
            self.bridge.publish(self, t_sent - t_wake)

    def _check_silence(self, now: float) -> None:
        if (
            not self._silent
            and self._feedback is not None
            and self.silent_for(now) > self.timeout_s
        ):
            self._silent = True
            self.stats.timeouts += 1
            log.warning("EGM: no message from the robot for %.0f ms", self.timeout_s * 1e3)
            if self.bridge is not None:
                self.bridge.publish(self, None)


# --- the link in a process of its own ------------------------------------------------------

# The command block (the parent writes): seq, id, shape, t0, t1, q_from[6], q_to[6], stop.
_C_SEQ, _C_ID, _C_SHAPE, _C_T0, _C_T1, _C_FROM, _C_TO, _C_STOP = 0, 1, 2, 3, 4, 5, 11, 17
_C_LEN: Final = 18
_START_TIMEOUT_S: Final = 30.0  # the child imports numpy and protobuf first
# The feedback block (the link writes): seq, then the fields below.
_F_SEQ, _F_HAS, _F_T, _F_Q, _F_DQ = 0, 1, 2, 3, 9
_F_MOTORS, _F_MCI, _F_RAPID, _F_SEQNO, _F_TM = 15, 16, 17, 18, 19
_F_APPLIED, _F_ID, _F_SHAPE, _F_T0, _F_T1, _F_FROM, _F_TO = 20, 21, 22, 23, 24, 25, 31
_F_REPLIES, _F_DRAINED, _F_FOREIGN, _F_BAD, _F_TIMEOUTS, _F_GAP = 37, 38, 39, 40, 41, 42
_F_PRIORITY, _F_NTURN = 43, 44
_F_LEN: Final = 45
_SHAPES: Final[tuple[Literal["linear", "min_jerk"], ...]] = ("linear", "min_jerk")
_MCI_CODES: Final = {v: k for k, v in MCI_STATES.items()}


def _tri(v: bool | None) -> float:
    return -1.0 if v is None else float(v)


def _untri(v: float) -> bool | None:
    return None if v < 0 else bool(v)


def _read(block: Any) -> np.ndarray | None:
    """A consistent copy of a seqlocked block, or None while its writer is mid-write."""
    view = np.frombuffer(block, dtype=float)
    for _ in range(3):
        s1 = view[0]
        if int(s1) % 2:
            continue
        out = view.copy()
        if view[0] == s1:
            return out
    return None


class _Writer:
    """The one writer of a seqlocked block: odd counter while writing, even when done."""

    def __init__(self, block: Any) -> None:
        self.view = np.frombuffer(block, dtype=float)

    def begin(self) -> np.ndarray:
        self.view[0] += 1
        return self.view

    def end(self) -> None:
        self.view[0] += 1


class _ChildBridge:
    """The link's side of the shared memory: takes commands, publishes the feedback."""

    def __init__(self, cmd: Any, fb: Any, turn: Any) -> None:
        self._cmd = np.frombuffer(cmd, dtype=float)
        self._cmd_block = cmd
        self._fb = _Writer(fb)
        self._turn = np.frombuffer(turn, dtype=float)
        self._seen = 0.0
        self._applied = 0.0
        self._nturn = 0

    def stop_requested(self) -> bool:
        return bool(self._cmd[_C_STOP])

    def poll_command(self) -> _Reference | None:
        """The parent's newest command, if it is new and was not being written."""
        if self._cmd[_C_SEQ] == self._seen:
            return None
        c = _read(self._cmd_block)
        if c is None:
            return None  # mid-write: next cycle
        self._seen = c[_C_SEQ]
        self._applied = c[_C_ID]
        return _Reference(
            c[_C_FROM : _C_FROM + 6].copy(),
            c[_C_TO : _C_TO + 6].copy(),
            float(c[_C_T0]),
            float(c[_C_T1]),
            _SHAPES[int(c[_C_SHAPE])],
            command_id=int(c[_C_ID]),
        )

    def publish(self, link: EgmLink, turnaround: float | None) -> None:
        if turnaround is not None:
            self._turn[self._nturn % len(self._turn)] = turnaround
            self._nturn += 1
        fb, ref, st = link.feedback(), link._ref, link.stats
        v = self._fb.begin()
        if fb is not None:
            m = fb.msg
            v[_F_HAS] = 1.0
            v[_F_T] = fb.t
            v[_F_Q : _F_Q + 6] = fb.q
            v[_F_DQ : _F_DQ + 6] = fb.dq
            v[_F_MOTORS] = _tri(m.motors_on)
            v[_F_MCI] = _MCI_CODES.get(m.mci_state, 0)
            v[_F_RAPID] = _tri(m.rapid_running)
            v[_F_SEQNO] = m.seqno
            v[_F_TM] = m.tm_ms
        if ref is not None:
            v[_F_ID] = ref.command_id
            v[_F_SHAPE] = _SHAPES.index(ref.shape)
            v[_F_T0] = ref.t0
            v[_F_T1] = ref.t1
            v[_F_FROM : _F_FROM + 6] = ref.q_from
            v[_F_TO : _F_TO + 6] = ref.q_to
        v[_F_APPLIED] = self._applied
        v[_F_REPLIES] = st.replies
        v[_F_DRAINED] = st.drained
        v[_F_FOREIGN] = st.foreign
        v[_F_BAD] = st.bad
        v[_F_TIMEOUTS] = st.timeouts
        v[_F_GAP] = st.max_gap_s
        v[_F_PRIORITY] = link.fifo_priority if link.priority.startswith("SCHED_FIFO") else 0
        v[_F_NTURN] = self._nturn
        self._fb.end()


def _link_main(
    sock: socket.socket,
    host: str | None,
    max_speed: list[float],
    timeout_s: float,
    j23_coupled: bool,
    fifo_priority: int | None,
    cmd: Any,
    fb: Any,
    turn: Any,
) -> None:
    """The child process: the link loop on the parent's socket, until told to stop or
    orphaned."""
    sock.setblocking(False)
    link = EgmLink(
        sock.getsockname(),
        host,
        np.array(max_speed),
        timeout_s,
        j23_coupled=j23_coupled,
        fifo_priority=fifo_priority,
    )
    link._sock = sock
    link.bridge = _ChildBridge(cmd, fb, turn)
    parent = os.getppid()
    watch = threading.Thread(target=_orphan_watch, args=(parent, link), daemon=True)
    watch.start()
    link.bridge.publish(link, None)
    link._main()
    sock.close()


def _orphan_watch(parent: int, link: EgmLink) -> None:
    while not link._stop.wait(0.5):
        if os.getppid() != parent:
            link._stop.set()  # the cell's process died: stop answering, the robot holds


class EgmLinkProcess(EgmLink):
    """:class:`EgmLink` run in a child process; this object is its handle in the cell's.

    The commands (``set_stream``, ``set_move``, ``set_hold``) and the readings
    (``feedback``, ``reference_now``, ``stats``) are the in-process link's; they go
    through shared memory. ``open`` binds the socket here (so a taken port fails at once)
    and hands it to the child.
    """

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        ctx = mp.get_context("spawn")
        self._ctx = ctx
        self._cmd_block = ctx.RawArray("d", _C_LEN)
        self._fb_block = ctx.RawArray("d", _F_LEN)
        self._turn_block = ctx.RawArray("d", _TURNAROUNDS)
        self._cmd = _Writer(self._cmd_block)
        self._proc: Any = None
        self._pending: _Reference | None = None

    def open(self) -> None:
        """Bind the socket and start the link's process; returns once it answers (about a
        second: the child imports numpy and protobuf). Raises ``OSError``."""
        self.bind_socket()
        sock = self._sock
        assert sock is not None
        self._proc = self._ctx.Process(
            target=_link_main,
            args=(
                sock,
                self.host,
                self.max_speed.tolist(),
                self.timeout_s,
                self.j23_coupled,
                self.fifo_priority,
                self._cmd_block,
                self._fb_block,
                self._turn_block,
            ),
            name="egm-link",
            daemon=True,
        )
        self._proc.start()
        sock.close()  # the child has its own copy
        self._sock = None
        # Answer from the first message on: wait until the child is up and reading.
        seq = np.frombuffer(self._fb_block, dtype=float)
        deadline = time.monotonic() + _START_TIMEOUT_S
        while seq[0] == 0:
            if not self._proc.is_alive() or time.monotonic() > deadline:
                self.close()
                raise OSError("the EGM link's process did not start")
            time.sleep(0.005)

    def close(self) -> None:
        """Tell the link's process to stop, and wait for it (the robot then holds)."""
        if self._proc is None:
            return
        v = self._cmd.begin()
        v[_C_STOP] = 1.0
        self._cmd.end()
        self._proc.join(2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)
        self._proc = None

    @property
    def running(self) -> bool:
        """Whether the link's process is alive."""
        return self._proc is not None and self._proc.is_alive()

    def _snapshot(self) -> np.ndarray:
        for _ in range(100):
            snap = _read(self._fb_block)
            if snap is not None:
                return snap
            time.sleep(0)
        raise DriverUnavailable("the EGM link's process is not answering")

    def feedback(self) -> _Feedback | None:
        s = self._snapshot()
        if not s[_F_HAS]:
            return None
        q = s[_F_Q : _F_Q + 6]
        msg = RobotMessage(
            seqno=int(s[_F_SEQNO]),
            tm_ms=int(s[_F_TM]),
            q=q,
            motors_on=_untri(s[_F_MOTORS]),
            rapid_running=_untri(s[_F_RAPID]),
            mci_state=MCI_STATES.get(int(s[_F_MCI]), "undefined"),
        )
        return _Feedback(msg=msg, q=q, dq=s[_F_DQ : _F_DQ + 6], t=float(s[_F_T]))

    def _active(self) -> _Reference | None:
        """Our newest command until the link has taken it; then the link's own reference
        (which is a hold at the robot's position after a silence)."""
        s = self._snapshot()
        pending = self._pending
        if pending is not None and s[_F_APPLIED] < pending.command_id:
            return pending
        if not s[_F_HAS]:
            return None
        return _Reference(
            s[_F_FROM : _F_FROM + 6],
            s[_F_TO : _F_TO + 6],
            float(s[_F_T0]),
            float(s[_F_T1]),
            _SHAPES[int(s[_F_SHAPE])],
            command_id=int(s[_F_ID]),
        )

    def _replace(
        self, q: FloatArray, t0: float, t1: float, shape: Literal["linear", "min_jerk"]
    ) -> int:
        start = self._start_point(t0)
        self._command_id += 1
        ref = _Reference(start, np.array(q, dtype=float), t0, t1, shape, self._command_id)
        v = self._cmd.begin()
        v[_C_ID] = ref.command_id
        v[_C_SHAPE] = _SHAPES.index(shape)
        v[_C_T0] = t0
        v[_C_T1] = t1
        v[_C_FROM : _C_FROM + 6] = ref.q_from
        v[_C_TO : _C_TO + 6] = ref.q_to
        self._cmd.end()
        self._pending = ref
        return ref.command_id

    @property
    def stats(self) -> LinkStats:
        """The link's counters, copied out of its process."""
        s = self._snapshot()
        n = int(s[_F_NTURN])
        ring = np.frombuffer(self._turn_block, dtype=float)
        size = len(ring)
        if n <= size:
            turns = ring[:n].tolist()
        else:
            k = n % size
            turns = np.concatenate([ring[k:], ring[:k]]).tolist()
        return LinkStats(
            replies=int(s[_F_REPLIES]),
            drained=int(s[_F_DRAINED]),
            foreign=int(s[_F_FOREIGN]),
            bad=int(s[_F_BAD]),
            timeouts=int(s[_F_TIMEOUTS]),
            max_gap_s=float(s[_F_GAP]),
            turnaround_s=deque(turns, maxlen=_TURNAROUNDS),
        )

    @stats.setter
    def stats(self, value: LinkStats) -> None:
        pass  # the base class sets it once; the link's process keeps the real counters

    @property
    def priority(self) -> str:
        """The link process's scheduling, as far as it got."""
        p = int(self._snapshot()[_F_PRIORITY])
        if p:
            return f"SCHED_FIFO {p} (own process)"
        return "normal (own process)"

    @priority.setter
    def priority(self, value: str) -> None:
        pass  # the base class sets it once
