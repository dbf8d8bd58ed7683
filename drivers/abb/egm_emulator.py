"""An EGM "robot" on UDP: what an IRC5 in EGMRunJoint sends and how it reacts to the replies.

:class:`EgmRobotEmulator` sends an ``EgmRobot`` every 4 ms (its own thread, on absolute
deadlines) to the sensor's address, by default 127.0.0.1:6510 as abb-robot-client
expects. Each ``EgmSensor`` reply sets the joint reference, which the arm follows within
its speed limits. A cycle that ends without a reply is a missed cycle; when no reply has
come for ``comm_timeout_s`` the robot stops, as a controller does on an EGM communication
timeout: it holds, sends nothing more, and ``error`` says why.

The joints live in an :class:`EmulatedArm`, or in another emulator's ``q`` attribute
through :class:`AttributeArm` (so that the simple_message emulator broadcasts the joints
EGM moves): anything with ``position()``, ``servo(q_ref, dt)`` and ``motors_on()`` will do.

What it does not reproduce: EGM's filters and gains (``\\PosCorrGain``, ``\\LpFilter``),
the controller's path planning latency, the Cartesian and path-correction modes, and
the start-up handshake of the RAPID instructions (it sends from ``start()`` on).
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import numpy as np

from cell.core.types import N_JOINTS, FloatArray
from drivers.abb.egm import (
    MAX_DATAGRAM,
    EgmCodecError,
    RobotMessage,
    decode_sensor,
    encode_robot,
)
from drivers.sim.model import IRB2000

__all__ = ["ArmJoints", "AttributeArm", "EgmEmulatorStats", "EgmRobotEmulator", "EmulatedArm"]

log = logging.getLogger(__name__)

CYCLE_S: Final = 0.004
_RTTS: Final = 20_000  # last round trips kept (80 s at 250 Hz)


class ArmJoints(Protocol):
    """The joints an emulated controller drives: positions in rad; motors on or off; the
    RAPID program's execution and the motion-control interface's state."""

    def position(self) -> FloatArray: ...

    def servo(self, q_ref: FloatArray, dt: float) -> None: ...

    def motors_on(self) -> bool: ...

    def execution(self) -> tuple[bool, str]: ...


class HasJoints(Protocol):
    """Another emulator's joint state: ``q`` in rad (e.g. the simple_message emulator's)."""

    q: FloatArray


class EmulatedArm:
    """Six joints that follow a reference within per-joint speed limits (rad, rad/s).

    Thread-safe: the EGM thread servos it while others read ``position()``.
    """

    def __init__(self, q0: FloatArray | None = None, max_speed: FloatArray | None = None) -> None:
        self._q = np.array(IRB2000.home if q0 is None else q0, dtype=float)
        self.max_speed = np.array(IRB2000.max_speed if max_speed is None else max_speed)
        self.powered = True
        self._lock = threading.Lock()

    def position(self) -> FloatArray:
        """Joint positions, rad."""
        with self._lock:
            return self._q.copy()

    def set_position(self, q: FloatArray) -> None:
        """Put the joints at ``q`` (rad) at once (another motion source moved them)."""
        with self._lock:
            self._q = np.array(q, dtype=float)

    def servo(self, q_ref: FloatArray, dt: float) -> None:
        """Move toward ``q_ref`` (rad) for ``dt`` s, no joint faster than its limit."""
        if not self.powered:
            return
        with self._lock:
            lim = self.max_speed * dt
            self._q = self._q + np.clip(q_ref - self._q, -lim, lim)

    def motors_on(self) -> bool:
        """Whether the drives are on (``powered``)."""
        return self.powered

    def execution(self) -> tuple[bool, str]:
        """(RAPID running, MCI state): always running; this arm has no controller faults."""
        return True, "running"


class AttributeArm:
    """The joints of another emulated part of the controller, kept in its ``q`` (rad).

    With the simple_message emulator's controller as ``owner``, EGM moves the same arm
    that its state port broadcasts. The owner's ``drives_powered``, where it has one,
    says whether the motors are on; with them off the arm does not move. Only one
    motion source should drive ``q`` at a time, as on a controller, where a RAPID task
    is either in EGMRunJoint or executing moves.
    """

    def __init__(self, owner: HasJoints, max_speed: FloatArray | None = None) -> None:
        self.owner = owner
        self.max_speed = np.array(IRB2000.max_speed if max_speed is None else max_speed)

    def position(self) -> FloatArray:
        """The owner's joints, rad."""
        return np.array(self.owner.q, dtype=float)

    def servo(self, q_ref: FloatArray, dt: float) -> None:
        """Move the owner's joints toward ``q_ref`` (rad) within the speed limits.

        An owner with ``commanded()`` and ``drive(q)`` (the simple_message emulator) is
        commanded through them, so that its stalled and lagging joints apply to EGM too.
        """
        if not self.motors_on() or not self.execution()[0]:
            return
        lim = self.max_speed * dt
        owner: Any = self.owner
        if hasattr(owner, "drive") and hasattr(owner, "commanded"):
            q = np.array(owner.commanded(), dtype=float)
            owner.drive(q + np.clip(q_ref - q, -lim, lim))
            return
        q = np.array(self.owner.q, dtype=float)
        self.owner.q = q + np.clip(q_ref - q, -lim, lim)  # one reference swap: atomic

    def motors_on(self) -> bool:
        """The owner's ``drives_powered`` (True when it has none)."""
        return bool(getattr(self.owner, "drives_powered", True))

    def execution(self) -> tuple[bool, str]:
        """(RAPID running, MCI state) from the owner's ``e_stopped``, ``error_code`` and
        drives: the program stops on an e-stop, an error or the drives off, and the
        interface is then ``error`` (an error) or ``stopped``. Running for an owner
        without them."""
        error = bool(getattr(self.owner, "error_code", 0))
        stopped = bool(getattr(self.owner, "e_stopped", False)) or not self.motors_on()
        if error:
            return False, "error"
        return (False, "stopped") if stopped else (True, "running")


@dataclass
class EgmEmulatorStats:
    """What the emulated robot counted.

    Attributes:
        cycles: EgmRobot messages sent.
        replies: valid EgmSensor replies received.
        missed: cycles that ended without a reply.
        late: replies that came after their cycle had ended.
        stale_seqno: replies whose seqno was not newer than the previous reply's.
        bad: datagrams that were no valid EgmSensor in joint mode.
        overruns: cycles sent more than one cycle late (the emulator's own lateness).
        rtt_s: for the latest cycles, send of the EgmRobot to arrival of its reply, s.
    """

    cycles: int = 0
    replies: int = 0
    missed: int = 0
    late: int = 0
    stale_seqno: int = 0
    bad: int = 0
    overruns: int = 0
    rtt_s: deque[float] = field(default_factory=lambda: deque(maxlen=_RTTS))


class EgmRobotEmulator:
    """An IRC5 in EGMRunJoint, on UDP.

    Args:
        sensor: (host, port) the robot sends to: the EGM sensor, i.e. the driver.
        arm: the joints it drives; a fresh :class:`EmulatedArm` at home by default.
        comm_timeout_s: no reply for this long stops EGM with a communication timeout.
        bind: the robot's own (address, port); port 0 picks a free one.
        cycle_s: the EGM cycle, s.
        fifo_priority: run the robot's thread at this SCHED_FIFO priority where allowed
            (a controller is a real-time system); None: normal priority.
    """

    def __init__(
        self,
        sensor: tuple[str, int] = ("127.0.0.1", 6510),
        arm: ArmJoints | None = None,
        *,
        comm_timeout_s: float = 1.0,
        bind: tuple[str, int] = ("127.0.0.1", 0),
        cycle_s: float = CYCLE_S,
        fifo_priority: int | None = None,
    ) -> None:
        self.sensor = sensor
        self.arm: ArmJoints = arm if arm is not None else EmulatedArm()
        self.comm_timeout_s = comm_timeout_s
        self.cycle_s = cycle_s
        self.fifo_priority = fifo_priority
        self.priority = "normal"
        self.stats = EgmEmulatorStats()
        self.error: str | None = None
        self._bind = bind
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._stopped = threading.Event()
        self._reference: FloatArray | None = None
        self._last_seqno: int | None = None

    @property
    def address(self) -> tuple[str, int]:
        """The robot's own UDP address (where the replies go)."""
        assert self._sock is not None, "start() the emulator first"
        addr: tuple[str, int] = self._sock.getsockname()
        return addr

    @property
    def running(self) -> bool:
        """EGM is running: started, not stopped, no communication timeout."""
        return self._thread is not None and not self._stopped.is_set()

    def reference(self) -> FloatArray | None:
        """The latest joint reference from the sensor (rad), or None before the first."""
        ref = self._reference
        return None if ref is None else ref.copy()

    def start(self) -> None:
        """Start sending (EGMRunJoint); clears a previous error."""
        if self.running:
            return
        self.close()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(self._bind)
        sock.setblocking(False)
        self._sock = sock
        self.error = None
        self._reference = None
        self._last_seqno = None
        self._stop.clear()
        self._stopped.clear()
        self._thread = threading.Thread(target=self._main, name="egm-robot", daemon=True)
        self._thread.start()

    def wait_stopped(self, timeout: float) -> bool:
        """Block until EGM stops (timeout or ``stop``); whether it did within ``timeout`` s."""
        return self._stopped.wait(timeout)

    def stop(self) -> None:
        """Stop EGM (the RAPID program leaves EGMRunJoint); the arm holds."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def close(self) -> None:
        """Stop and release the socket."""
        self.stop()
        self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    # --- the thread -----------------------------------------------------------------------

    def _message(self, seqno: int, t: float) -> bytes:
        q = self.arm.position()
        ref = self._reference
        err = 0.0 if ref is None else float(np.max(np.abs(ref - q)))
        rapid, mci = self.arm.execution()
        return encode_robot(
            RobotMessage(
                seqno=seqno,
                tm_ms=int(t * 1000),
                q=q,
                q_planned=q if ref is None else ref,
                motors_on=self.arm.motors_on(),
                rapid_running=rapid,
                mci_state=mci,
                convergence_met=err < math.radians(0.1),
                feedback_time_s=t,
            )
        )

    def _read_replies(self, sock: socket.socket, t_sent: float | None) -> int:
        """Take every queued reply; returns how many valid ones. The newest sets the
        reference; the first of the cycle gives the round trip."""
        n = 0
        while True:
            try:
                data, _ = sock.recvfrom(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError:
                return n  # an ICMP "port unreachable" for an earlier send: nobody listens
            t = time.monotonic()
            try:
                msg = decode_sensor(data)
                if len(msg.q) != N_JOINTS:
                    raise EgmCodecError(f"{len(msg.q)} joints in the reference, not {N_JOINTS}")
            except EgmCodecError as exc:
                self.stats.bad += 1
                if self.stats.bad <= 5:
                    log.warning("EGM robot: bad reply: %s", exc)
                continue
            if self._last_seqno is not None and msg.seqno <= self._last_seqno:
                self.stats.stale_seqno += 1
            self._last_seqno = msg.seqno
            if t_sent is not None and n == 0:
                self.stats.rtt_s.append(t - t_sent)
            n += 1
            self._reference = msg.q
            self.stats.replies += 1

    def _main(self) -> None:
        sock = self._sock
        assert sock is not None
        if self.fifo_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo_priority))
                self.priority = f"SCHED_FIFO {self.fifo_priority}"
            except (AttributeError, OSError) as exc:
                self.priority = f"normal (SCHED_FIFO not allowed: {exc})"
        try:
            self._run(sock)
        except Exception as exc:  # a bug must not leave a silent robot looking alive
            log.exception("EGM robot emulator crashed")
            self.error = f"EGM robot emulator crashed: {exc}"
        finally:
            self._stopped.set()

    def _run(self, sock: socket.socket) -> None:
        t0 = time.monotonic()
        last_reply = t0
        k = 0
        while not self._stop.is_set():
            deadline = t0 + k * self.cycle_s
            now = time.monotonic()
            if now < deadline:
                time.sleep(deadline - now)
            elif now - deadline > self.cycle_s:
                self.stats.overruns += 1
                # far behind (the machine was busy): skip the lost cycles, keep the grid
                k = int((now - t0) / self.cycle_s)
                deadline = t0 + k * self.cycle_s
            # Replies that come after their cycle ended still set the reference.
            late = self._read_replies(sock, None)
            if late:
                self.stats.late += late
                last_reply = time.monotonic()
            ref = self._reference
            if ref is not None:
                self.arm.servo(ref, self.cycle_s)
            t_sent = time.monotonic()
            try:
                sock.sendto(self._message(k % 2**32, t_sent - t0), self.sensor)
            except OSError as exc:
                log.warning("EGM robot: send to %s failed: %s", self.sensor, exc)
            self.stats.cycles += 1
            end = t0 + (k + 1) * self.cycle_s
            got = 0
            while True:
                left = end - time.monotonic()
                if left <= 0:
                    break
                r, _, _ = select.select([sock], [], [], left)
                if r:
                    got += self._read_replies(sock, t_sent if got == 0 else None)
                    if got:
                        break
            if got:
                last_reply = time.monotonic()
            else:
                self.stats.missed += 1
                silent = time.monotonic() - last_reply
                if silent > self.comm_timeout_s:
                    self.error = (
                        f"EGM communication timeout: no reply from {self.sensor[0]}:"
                        f"{self.sensor[1]} for {silent * 1e3:.0f} ms "
                        f"(limit {self.comm_timeout_s * 1e3:.0f} ms); EGM stopped, robot holds"
                    )
                    log.warning("EGM robot: %s", self.error)
                    return
            k += 1
