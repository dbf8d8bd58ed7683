"""The EGM backend: an ABB controller's joints streamed at 250 Hz over UDP, as a ``RobotDriver``.

The controller leads. In EGMRunJoint it sends an ``EgmRobot`` every 4 ms to this computer's
``egm_port``; :class:`EgmLink` answers each one at once, from a thread of its own, with an
``EgmSensor`` that carries a fresh sequence number and the joint reference for that
instant. The runtime never waits on the link: :meth:`EgmDriver.stream` and
:meth:`EgmDriver.move_joints` only change the reference that the thread samples.

- ``stream(q)``: the reference ramps linearly from where it is to ``q`` over one control
  period (the time since the previous ``stream``), so a 50 Hz servo loop becomes a smooth
  250 Hz reference.
- ``move_joints(q, duration)``: a minimum-jerk profile, stretched to the joint speed and
  acceleration limits, sampled by the thread every cycle; it returns on arrival.
- Every cycle the socket is drained: datagrams that queued while the thread was late are
  stale, and only the newest is answered (the others are counted).
- Each reply's reference moves no joint faster than its speed limit from the previous one.
- Silence: no message for ``timeout_ms`` is a fault (``stream``/``move_joints`` raise
  ``DriverUnavailable``; ``state`` reports it in ``faults``). The robot, getting no
  replies, stops on its own EGM communication timeout and holds. When messages come
  again the reference restarts at the robot's own position, never at a stale one.

Units: rad, rad/s and s here; degrees only on the wire (:mod:`drivers.abb.egm`). Times are
``time.monotonic()`` seconds, less ``origin`` (the cell clock's zero) where they leave.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Final, Literal, NamedTuple

import numpy as np

from cell.core.errors import ConfigError, DriverUnavailable, LimitViolation
from cell.core.types import N_JOINTS, FloatArray, JointState
from drivers.abb.egm import (
    MAX_DATAGRAM,
    EgmCodecError,
    RobotMessage,
    SensorMessage,
    decode_robot,
    encode_sensor,
)
from drivers.abb.egm_config import EgmRobotConfig
from drivers.base import DriverCapabilities, GripperResult, RobotDriver
from drivers.sim.model import IRB2000

__all__ = ["EgmDriver", "EgmLink", "LinkStats"]

log = logging.getLogger(__name__)

CYCLE_S: Final = 0.004  # EGM's 250 Hz
_POLL_S: Final = 0.004  # how often an awaiting coroutine looks at the link
_MAX_RAMP_S: Final = 0.1  # a stream() after a pause ramps over at most this
_ARRIVE_TIMEOUT_S: Final = 5.0  # beyond a move's planned end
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

    def silent_for(self, now: float | None = None) -> float:
        """Seconds since the last robot message (inf before the first)."""
        fb = self._feedback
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
            ref = self._ref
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
        if self._ref is not None:
            return self._ref.at(now).copy()
        if self._feedback is not None:
            return self._feedback.q.copy()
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
        while not self._stop.is_set():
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

    def _check_silence(self, now: float) -> None:
        if (
            not self._silent
            and self._feedback is not None
            and self.silent_for(now) > self.timeout_s
        ):
            self._silent = True
            self.stats.timeouts += 1
            log.warning("EGM: no message from the robot for %.0f ms", self.timeout_s * 1e3)


class EgmDriver(RobotDriver):
    """An ABB arm under EGM joint control (``robot: {driver: abb-egm}``).

    Args:
        config: the ``robot`` section.
        origin: the ``time.monotonic()`` value the cell clock reads as 0 (JointState.t).
        host_filter: accept datagrams only from ``config.host`` (off for a test peer that
            sends from an address of its own).
    """

    def __init__(
        self, config: EgmRobotConfig, origin: float = 0.0, *, host_filter: bool = True
    ) -> None:
        self.config = config
        self.origin = origin
        self._host_filter = host_filter
        if config.limits_deg is not None:
            lo, hi = config.limits_deg
            self._limits = (np.radians(lo), np.radians(hi))
        else:
            self._limits = IRB2000.limits
        speed = config.max_speed_deg_s
        self._speed = np.radians(speed) if speed is not None else IRB2000.max_speed
        self._link: EgmLink | None = None
        self._pending: EgmLink | None = None  # listening, no message yet

    @property
    def capabilities(self) -> DriverCapabilities:
        return DriverCapabilities(streaming=True, max_rate_hz=250.0, gripper=False)

    @property
    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        return self._limits

    @property
    def max_joint_speed(self) -> FloatArray:
        return self._speed

    @property
    def link(self) -> EgmLink:
        """The UDP link (its counters and figures); raises when not connected."""
        if self._link is None:
            raise DriverUnavailable("the EGM driver is not connected; call connect()")
        return self._link

    def listen(self) -> int:
        """Bind ``egm_port`` and start answering; returns the UDP port (``connect`` calls it).

        Raises:
            DriverUnavailable: the host does not resolve or the port cannot be bound.
        """
        if self._pending is not None:
            return int(self._pending.bind[1])
        if self._link is not None:
            return int(self._link.bind[1])
        c = self.config
        host: str | None = None
        if self._host_filter:
            try:
                host = socket.gethostbyname(c.host)
            except OSError as exc:
                raise DriverUnavailable(
                    f"robot.host {c.host!r} does not resolve: {exc}", host=c.host
                ) from exc
        link = EgmLink(
            (c.bind_host, c.egm_port),
            host,
            self._speed,
            c.timeout_ms * 1e-3,
            j23_coupled=c.j23_coupled,
            fifo_priority=60 if c.realtime_priority else None,
        )
        try:
            link.open()
        except OSError as exc:
            raise DriverUnavailable(
                f"cannot listen for EGM on UDP {c.bind_host}:{c.egm_port}: {exc}",
                port=c.egm_port,
            ) from exc
        self._pending = link
        return int(link.bind[1])

    async def connect(self) -> None:
        """Listen on ``egm_port`` and wait for the robot's first message.

        Raises:
            DriverUnavailable: the port cannot be bound, or no message came within
                ``connect_timeout_s``.
        """
        if self._link is not None:
            return
        self.listen()
        link = self._pending
        assert link is not None
        c = self.config
        deadline = time.monotonic() + c.connect_timeout_s
        while link.feedback() is None:
            if time.monotonic() > deadline:
                link.close()
                self._pending = None
                raise DriverUnavailable(
                    f"no EGM message from {c.host} on UDP port {link.bind[1]} within "
                    f"{c.connect_timeout_s:g} s: is the RAPID task in EGMRunJoint, and does "
                    "its UdpUc device send to this computer?",
                    host=c.host,
                    port=link.bind[1],
                )
            await asyncio.sleep(_POLL_S)
        self._pending = None
        self._link = link

    async def close(self) -> None:
        """Stop answering; the robot stops on its EGM communication timeout and holds."""
        for link in (self._link, self._pending):
            if link is not None:
                link.close()
        self._link = self._pending = None

    def _live(self) -> EgmLink:
        link = self.link
        if link.lost:
            raise DriverUnavailable(
                f"the robot has sent no EGM message for {link.silent_for() * 1e3:.0f} ms "
                f"(limit {self.config.timeout_ms:g} ms): EGM has stopped and the robot holds",
                silent_ms=round(link.silent_for() * 1e3, 1),
            )
        return link

    def _check_limits(self, q: FloatArray) -> FloatArray:
        q = np.asarray(q, dtype=float)
        if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
            raise LimitViolation(f"a joint target is 6 finite angles in rad, got {q.tolist()}")
        lo, hi = self._limits
        bad = [i + 1 for i in range(N_JOINTS) if not lo[i] <= q[i] <= hi[i]]
        if bad:
            raise LimitViolation(
                f"joint target outside the limits on J{', J'.join(map(str, bad))}",
                joints=bad,
                target_deg=np.degrees(q).round(3).tolist(),
            )
        return q

    async def state(self) -> JointState:
        """The freshest feedback: q (rad), dq (rad/s), t (s, cell clock, at its arrival).

        ``faults`` says when the robot has gone silent, its motors are off or its
        motion-control interface is not running; ``feedback_age_s`` gives the age.
        """
        link = self.link
        fb = link.feedback()
        assert fb is not None  # connect() waited for the first message
        faults: list[str] = []
        if link.lost:
            faults.append(f"EGM silent for {link.silent_for() * 1e3:.0f} ms")
        if fb.msg.motors_on is False:
            faults.append("motors off")
        if fb.msg.mci_state in ("error", "stopped"):
            faults.append(f"EGM motion-control interface {fb.msg.mci_state}")
        ref = link.reference_now()
        moving = bool(np.max(np.abs(fb.dq)) > 1e-3) or (
            ref is not None and bool(np.max(np.abs(ref - fb.q)) > math.radians(0.01))
        )
        return JointState(
            q=fb.q.copy(),
            dq=fb.dq.copy(),
            t=fb.t - self.origin,
            moving=moving,
            faults=tuple(faults),
        )

    def feedback_age_s(self) -> float:
        """Seconds since the freshest robot message arrived."""
        return self.link.silent_for()

    async def move_joints(self, q: FloatArray, duration: float) -> None:
        """Minimum-jerk move to ``q`` (rad) in at least ``duration`` s; returns on arrival.

        The move takes longer when the joint speed or acceleration limits ask for it. A
        later ``stream``, ``move_joints`` or ``stop`` supersedes it (this call then returns
        at once).

        Raises:
            LimitViolation: ``q`` is outside the joint limits (before any motion).
            DriverUnavailable: the robot went silent, or did not arrive within 5 s of the
                planned end (motors off, or EGM not converging).
        """
        target = self._check_limits(q)
        link = self._live()
        cid, t_end = link.set_move(target, max(float(duration), 0.0))
        tol = math.radians(self.config.arrive_tol_deg)
        while True:
            await asyncio.sleep(_POLL_S)
            if link.command_id() != cid:
                return
            link = self._live()
            now = time.monotonic()
            fb = link.feedback()
            assert fb is not None
            if now >= t_end and float(np.max(np.abs(fb.q - target))) <= tol:
                return
            if now > t_end + _ARRIVE_TIMEOUT_S:
                off = np.degrees(np.abs(fb.q - target))
                raise DriverUnavailable(
                    f"the robot did not reach the target within {_ARRIVE_TIMEOUT_S:g} s of "
                    f"the move's end (largest error {off.max():.3f} deg): motors off, or EGM "
                    "not following?",
                    error_deg=off.round(4).tolist(),
                )

    async def stream(self, q: FloatArray) -> None:
        """Set the reference (rad) for this control tick; it ramps there over one period."""
        target = self._check_limits(q)
        self._live().set_stream(target)

    async def stop(self) -> None:
        """Hold the reference where it is now; the robot stops within its EGM lag."""
        link = self.link
        if link.feedback() is not None:
            link.set_hold()

    async def set_gripper(self, closed: bool) -> GripperResult:
        """EGM carries no I/O: a gripper is an RWS output of the ``driver: abb`` link."""
        raise ConfigError(
            "the abb-egm driver has no gripper: EGM carries joint references only; set the "
            "gripper's output through Robot Web Services with the abb driver",
            key="robot.driver",
        )
