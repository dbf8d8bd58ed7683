"""The EGM backend: an ABB controller's joints streamed at 250 Hz over UDP, as a ``RobotDriver``.

The controller leads. In EGMRunJoint it sends an ``EgmRobot`` every 4 ms to this computer's
``egm_port``; the link (:mod:`drivers.abb.egm_link`, in a process of its own by default)
answers each one at once with an ``EgmSensor`` that carries a fresh sequence number and
the joint reference for that instant. The runtime never waits on the link:
:meth:`EgmDriver.stream` and :meth:`EgmDriver.move_joints` only change the reference that
the link samples.

- ``stream(q)``: the reference ramps linearly from where it is to ``q`` over one control
  period (the time since the previous ``stream``), so a 50 Hz servo loop becomes a smooth
  250 Hz reference.
- ``move_joints(q, duration)``: a minimum-jerk profile, stretched to the joint speed and
  acceleration limits, sampled by the link every cycle; it returns on arrival.
- Every cycle the socket is drained: datagrams that queued while the link was late are
  stale, and only the newest is answered (the others are counted).
- Each reply's reference moves no joint faster than its speed limit from the previous one.
- Silence: no message for ``timeout_ms`` is a fault (``stream``/``move_joints`` raise
  ``DriverUnavailable``; ``state`` reports it in ``faults``). The robot, getting no
  replies, stops on its own EGM communication timeout and holds. When messages come
  again the reference restarts at the robot's own position, never at a stale one.

Units: rad, rad/s and s here; degrees only on the wire (:mod:`drivers.abb.egm`). Times are
``time.monotonic()`` seconds, less ``time_origin`` (the cell clock's zero) where they leave.
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
import time
from typing import Final

import numpy as np

from cell.core.errors import ConfigError, DriverUnavailable, LimitViolation
from cell.core.types import N_JOINTS, ControllerStatus, FloatArray, JointState
from drivers.abb.egm import RobotMessage
from drivers.abb.egm_config import EgmRobotConfig
from drivers.abb.egm_link import EgmLink, EgmLinkProcess
from drivers.base import DriverCapabilities, GripperResult, RobotDriver
from drivers.sim.model import IRB2000

__all__ = ["EgmDriver", "egm_controller_status"]

log = logging.getLogger(__name__)

_POLL_S: Final = 0.004  # how often an awaiting coroutine looks at the link
_ARRIVE_TIMEOUT_S: Final = 5.0  # beyond a move's planned end


def egm_controller_status(msg: RobotMessage) -> ControllerStatus:
    """The controller's state as one EgmRobot message tells it: the motors, the RAPID
    execution and the motion-control interface. EGM carries no e-stop, mode or error
    flags; motion is possible only with the motors on and the interface running."""
    possible: bool | None = None
    if msg.motors_on is not None and msg.mci_state != "undefined":
        possible = msg.motors_on and msg.mci_state == "running"
    return ControllerStatus(
        motors_on=msg.motors_on,
        rapid_running=msg.rapid_running,
        mci_state=msg.mci_state,
        motion_possible=possible,
        source="EGM",
    )


class EgmDriver(RobotDriver):
    """An ABB arm under EGM joint control (``robot: {driver: abb-egm}``).

    Args:
        config: the ``robot`` section.
        time_origin: the ``time.monotonic()`` value the cell clock reads as 0
            (``JointState.t``; the build's ``WallClock(origin)``).
    """

    def __init__(self, config: EgmRobotConfig, time_origin: float = 0.0) -> None:
        self.config = config
        self.origin = time_origin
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
        try:
            host = socket.gethostbyname(c.host)
        except OSError as exc:
            raise DriverUnavailable(
                f"robot.host {c.host!r} does not resolve: {exc}", host=c.host
            ) from exc
        kind = EgmLinkProcess if c.link == "process" else EgmLink
        link = kind(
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
        await asyncio.to_thread(self.listen)  # the link's process takes a second to start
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
        if isinstance(link, EgmLinkProcess) and not link.running:
            raise DriverUnavailable(
                "the EGM link's process has exited: nothing answers the robot, which holds; "
                "reconnect the driver",
            )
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

        ``faults`` says when the robot has gone silent, its motors are off, its RAPID
        program stopped or its motion-control interface is not running; ``controller``
        carries the same flags as decoded (EGM says nothing of the e-stop or the mode:
        those stay None); ``feedback_age_s`` gives the age.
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
        if fb.msg.rapid_running is False:
            faults.append("RAPID program stopped")
        return JointState(
            q=fb.q.copy(),
            dq=fb.dq.copy(),
            t=fb.t - self.origin,
            moving=moving,
            faults=tuple(faults),
            controller=egm_controller_status(fb.msg),
        )

    def feedback_age_s(self) -> float:
        """Seconds since the freshest robot message arrived."""
        return self.link.silent_for()

    def latest_joints(self) -> FloatArray | None:
        """The joints (rad) of the freshest robot message, from any thread; None before the
        first (the simulated cameras of mirror mode draw the arm there)."""
        link = self._link or self._pending
        fb = None if link is None else link.feedback()
        return None if fb is None else fb.q.copy()

    @property
    def state_age_s(self) -> float | None:
        """Seconds since the freshest robot message (its freshness), or None before one."""
        link = self._link or self._pending
        if link is None or link.feedback() is None:
            return None
        return link.silent_for()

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
