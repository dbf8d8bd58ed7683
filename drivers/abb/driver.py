"""``driver: abb``: an IRC5 running the open RAPID server, as a ``RobotDriver``.

The client (:mod:`drivers.abb.client`) runs on an event loop in a thread of the driver's
own, so that the cell may call the driver from any loop (the control loop has a thread of
its own on wall time) and the sockets are served while the caller's loop is busy.

Motion:

- ``move_joints`` downloads a two-point trajectory, the current position then the goal
  (``follow`` takes a longer path, cut into trajectories of at most ``max_points``), and
  returns once the state stream shows the arm there and at rest.
- The RAPID server executes downloaded trajectories only; it does not stream. ``stream``
  therefore keeps the latest set-point, and a sender on the driver's loop downloads the
  short trajectory [current position, set-point] at ``stream_rate_hz`` (10 Hz by default),
  each lasting one period, each replacing the last. The arm follows the servo loop's
  set-points about one period late, and the joint state it reads comes at 10 Hz: see
  docs/abb.md for what that supports. Closed-loop servoing at rate is the EGM backend's.

A lost link (:class:`~cell.core.errors.LinkLost`) ends the motion command that was
waiting on it; nothing is re-sent after the client reconnects.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Coroutine, Sequence
from typing import Any, TypeVar

import numpy as np

from cell.core.errors import DriverUnavailable, LimitViolation, LinkLost
from cell.core.types import UNKNOWN_CONTROLLER, ControllerStatus, FloatArray, JointState
from drivers.abb import simple_message as sm
from drivers.abb.client import AbbClient
from drivers.abb.config import AbbRobotConfig
from drivers.abb.joints import move_time
from drivers.base import DriverCapabilities, GripperResult, RobotDriver

log = logging.getLogger(__name__)
T = TypeVar("T")
#: At rest but not at the goal this long after a move's time: the controller stopped short.
_SHORT_STOP_S = 0.3


class _IoThread:
    """An event loop in a daemon thread: the client's home."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="abb-io", daemon=True)
        self._thread.start()

    async def run(self, coro: Coroutine[Any, Any, T]) -> T:
        """Run ``coro`` on the thread's loop and await it from any other loop."""
        fut = asyncio.run_coroutine_threadsafe(coro, self.loop)
        try:
            return await asyncio.wrap_future(fut)
        except asyncio.CancelledError:
            fut.cancel()
            raise

    def stop(self) -> None:
        """Stop the loop and join the thread."""
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(2.0)
        if not self._thread.is_alive():
            self.loop.close()


class AbbRobot(RobotDriver):
    """An IRC5 over simple_message; joints in rad (the arm model's convention), times in s.

    Args:
        config: the ``robot:`` section.
        time_origin: ``time.monotonic()`` that reads as 0 on the cell's clock (the
            joint state's ``t``).
    """

    def __init__(self, config: AbbRobotConfig, time_origin: float = 0.0) -> None:
        self.config = config
        self.time_origin = time_origin
        self._lo = np.radians(config.joint_limits_deg[0])
        self._hi = np.radians(config.joint_limits_deg[1])
        self._vmax = np.radians(config.max_speed_deg_s)
        self._io: _IoThread | None = None
        self._client: AbbClient | None = None
        self._setpoint: FloatArray | None = None
        self._sent: FloatArray | None = None
        self._sender: asyncio.Task[None] | None = None
        self._command_id = 0
        self._gripper_closed = False
        self._rws: Any = None
        #: Trajectories sent and stream updates sent (for figures and tests).
        self.counters = {"trajectories": 0, "stream_updates": 0, "stream_skipped": 0}
        self.stream_latency_s: list[float] = []  # send time of each stream trajectory

    # --- what it is --------------------------------------------------------------------

    @property
    def capabilities(self) -> DriverCapabilities:
        return DriverCapabilities(
            streaming=False,
            max_rate_hz=float(self.config.stream_rate_hz),
            gripper=self.config.rws.gripper_signal is not None,
        )

    @property
    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        return self._lo.copy(), self._hi.copy()

    @property
    def max_joint_speed(self) -> FloatArray:
        return self._vmax.copy()

    @property
    def link_up(self) -> bool:
        return self._client is not None and self._client.link_up

    def link_report(self) -> dict[str, Any] | None:
        c = self._client
        if c is None:
            return {
                "up": False,
                "state_age_ms": None,
                "state_rate_hz": None,
                "reconnects": 0,
                "last_error": "not connected",
            }
        age = c.state_age()
        return {
            "up": c.link_up,
            "state_age_ms": None if age is None else age * 1e3,
            "state_rate_hz": c.state_rate(),
            "reconnects": c.reconnects,
            "last_error": c.last_error,
        }

    def latest_joints(self) -> FloatArray | None:
        """The joints (rad) the controller last reported, from any thread; None before the
        first reading (the simulated cameras of mirror mode draw the arm there)."""
        s = None if self._client is None else self._client.latest
        return None if s is None else s.q.copy()

    @property
    def state_age_s(self) -> float | None:
        """Seconds since the controller's last joint state (its freshness; 10 Hz stream)."""
        return None if self._client is None else self._client.state_age()

    # --- the link ------------------------------------------------------------------------

    def _need(self) -> tuple[_IoThread, AbbClient]:
        if self._io is None or self._client is None:
            raise DriverUnavailable("the ABB driver is not connected; call connect()")
        return self._io, self._client

    async def connect(self) -> None:
        if self._io is None:
            self._io = _IoThread()
        if self._client is None:
            self._client = await self._io.run(_make_client(self.config))
        await self._io.run(self._client.connect())

    async def close(self) -> None:
        if self._io is None:
            return
        io, client = self._io, self._client
        self._setpoint = None
        if client is not None:
            with contextlib.suppress(Exception):
                await io.run(client.close())
        io.stop()
        self._io = self._client = None
        if self._rws is not None:
            # log out (a controller serves a limited number of RWS sessions), off the loop
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.to_thread(self._rws.close), 2.0)
            self._rws = None

    async def state(self) -> JointState:
        """The latest joint state; ``t`` is when it arrived (cell clock). While the link is
        lost this is the last state read, with the loss in ``faults``. ``controller`` is
        the latest STATUS decoded (e-stop, drives, mode, error, motion possible)."""
        _, client = self._need()
        s = client.latest
        if s is None:
            raise DriverUnavailable("the ABB controller has not sent a joint state yet")
        faults: list[str] = []
        if not client.link_up:
            faults.append(f"link lost: {client.last_error}")
        if s.status is not None:
            if s.status.e_stopped == sm.TriState.TRUE:
                faults.append("emergency stop engaged")
            elif s.status.drives_powered == sm.TriState.FALSE:
                faults.append("drives off")
            if s.status.in_error == sm.TriState.TRUE:
                faults.append(f"controller error {s.status.error_code}")
        return JointState(
            q=s.q.copy(),
            dq=s.dq.copy(),
            t=s.t - self.time_origin,
            moving=s.in_motion,
            gripper_closed=self._gripper_closed,
            holding=False,
            faults=tuple(faults),
            controller=controller_status(s.status),
        )

    def _check_limits(self, q: FloatArray, what: str) -> FloatArray:
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise LimitViolation(f"{what}: give 6 finite joint angles (rad)")
        bad = [i for i in range(6) if not self._lo[i] <= q[i] <= self._hi[i]]
        if bad:
            j = bad[0]
            raise LimitViolation(
                f"{what}: J{j + 1} = {np.degrees(q[j]):.2f}° is outside the controller's "
                f"limits [{np.degrees(self._lo[j]):.1f}, {np.degrees(self._hi[j]):.1f}]°",
                joint=j + 1,
            )
        return q

    # --- motion ----------------------------------------------------------------------------

    async def move_joints(self, q: FloatArray, duration: float) -> None:
        """Point-to-point move to ``q`` (rad) in at least ``duration`` s; returns on arrival.

        Raises ``LimitViolation`` before any motion, ``LinkLost`` when the link drops (the
        controller may finish the move on its own; it is not re-sent).
        """
        await self.follow([(q, duration)])

    async def follow(self, path: Sequence[tuple[FloatArray, float]]) -> None:
        """Move through ``path``: (joints in rad, duration in s from the previous point).

        Cut into trajectories of at most ``max_points`` points, each starting where the
        last one ended; returns when the arm rests at the last point.
        """
        if not path:
            return
        checked = [(self._check_limits(q, "move_joints"), float(d)) for q, d in path]
        for _, d in checked:
            if not np.isfinite(d) or d < 0:
                raise LimitViolation(f"move_joints: duration must be ≥ 0 s, got {d!r}")
        io, _ = self._need()
        self._setpoint = None  # a move supersedes a servo stream
        self._command_id += 1
        await io.run(self._follow(checked, self._command_id))

    async def _follow(self, path: list[tuple[FloatArray, float]], cid: int) -> None:
        client = self._client
        assert client is not None
        client.check_link()
        here = client.latest
        assert here is not None
        if not here.motion_possible:
            c = controller_status(here.status)
            why = (
                "its emergency stop is engaged"
                if c.e_stopped
                else "its drives are off"
                if c.motors_on is False
                else f"it reports error {c.error_code}"
                if c.in_error
                else "it says motion is not possible"
            )
            raise DriverUnavailable(
                f"the ABB controller cannot move now: {why}",
                faults=[f.value for f in c.faults],
            )
        start = here.q
        per = self.config.max_points - 1
        for k in range(0, len(path), per):
            chunk = path[k : k + per]
            points = [(start, 0.0)]
            prev = start
            total = 0.0
            for q, d in chunk:
                dur = move_time(prev, q, d, self._vmax)
                points.append((q, dur))
                total += dur
                prev = q
            t_sent = time.monotonic()
            await client.send_trajectory(points)
            self.counters["trajectories"] += 1
            await self._arrive(client, prev, t_sent, total, cid)
            start = prev

    async def _arrive(
        self, client: AbbClient, goal: FloatArray, t_sent: float, total: float, cid: int
    ) -> None:
        """Wait until the state stream shows the arm at ``goal`` and at rest."""
        tol = np.radians(self.config.arrive_tolerance_deg)
        deadline = t_sent + total + 3.0 + 3.0 / 10.0
        epoch = client.epoch
        while True:
            client.check_link()
            if client.epoch != epoch:
                raise LinkLost("the link to the ABB controller dropped during the move")
            s = client.latest
            if cid != self._command_id:
                return  # superseded by a later command
            assert s is not None
            status_fresh = s.status is not None and s.t > t_sent
            if (
                status_fresh
                and not s.in_motion
                and float(np.max(np.abs(s.q - goal))) <= tol
                and time.monotonic() >= t_sent + 0.5 * total
            ):
                return
            now = time.monotonic()
            if status_fresh and not s.in_motion and now >= t_sent + total + _SHORT_STOP_S:
                off = float(np.degrees(np.max(np.abs(s.q - goal))))
                raise DriverUnavailable(
                    f"the ABB controller stopped {off:.2f}° short of the goal: it may have "
                    "dropped points past its trajectory buffer (check robot.max_points) or "
                    "aborted the move",
                    off_deg=off,
                )
            if now > deadline:
                raise DriverUnavailable(
                    f"the ABB controller did not arrive within {total + 3.0:.1f} s "
                    f"(off by {np.degrees(np.max(np.abs(s.q - goal))):.2f}°)"
                )
            await asyncio.sleep(0.01)

    async def stream(self, q: FloatArray) -> None:
        """Take the servo loop's set-point (rad); the sender downloads it as a short
        trajectory at ``stream_rate_hz``. Raises ``LinkLost`` once the link is lost."""
        q = self._check_limits(q, "set-point")
        io, client = self._need()
        client.check_link()
        self._setpoint = q.copy()
        self._command_id += 1
        if self._sender is None or self._sender.done():
            fut = asyncio.run_coroutine_threadsafe(self._start_sender(), io.loop)
            await asyncio.wrap_future(fut)

    async def _start_sender(self) -> None:
        self._sender = asyncio.ensure_future(self._send_stream())

    async def _send_stream(self) -> None:
        """The stream sender: one short trajectory per period while a set-point is set."""
        client = self._client
        assert client is not None
        period = 1.0 / self.config.stream_rate_hz
        next_t = time.monotonic()
        self._sent = None
        while self._setpoint is not None and client.link_up:
            target = self._setpoint
            here = client.latest
            if here is not None and (self._sent is None or not np.array_equal(target, self._sent)):
                # The first point is where the arm stands: the last set-point once it has
                # been reached (the controller skips a first point within 0.1° of the arm,
                # and a stale reading of a moving arm would send it back), else the reading.
                start = here.q if self._sent is None else self._sent
                dur = move_time(start, target, period, self._vmax)
                t0 = time.perf_counter()
                try:
                    await client.send_trajectory([(start, 0.0), (target, dur)])
                except (LinkLost, DriverUnavailable) as err:
                    log.warning("stream: %s", err)
                    return
                self.stream_latency_s = [*self.stream_latency_s[-999:], time.perf_counter() - t0]
                self.counters["stream_updates"] += 1
                self._sent = target
            else:
                self.counters["stream_skipped"] += 1
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    async def stop(self) -> None:
        """Stop streaming and tell the controller to stop (STOP); it holds where it is."""
        self._setpoint = None
        self._command_id += 1
        io, client = self._need()
        await io.run(client.stop_motion())

    async def set_gripper(self, closed: bool) -> GripperResult:
        """Set the gripper's digital output through RWS (1 closed); the gripper cannot tell
        whether it holds something."""
        rws = self.config.rws
        if rws.gripper_signal is None or rws.url is None:
            raise DriverUnavailable("this ABB cell has no gripper (robot.rws.gripper_signal)")
        signal = rws.gripper_signal
        try:
            await asyncio.wait_for(
                asyncio.to_thread(self._set_signal, signal, closed), rws.timeout_s
            )
        except TimeoutError:
            raise DriverUnavailable(
                f"RWS at {rws.url} did not answer within {rws.timeout_s:g} s", signal=signal
            ) from None
        except Exception as err:  # requests and abb_robot_client raise many kinds
            raise DriverUnavailable(
                f"RWS at {rws.url} could not set {signal}: {err}", signal=signal
            ) from None
        self._gripper_closed = closed
        return GripperResult(closed=closed, holding=None)

    def _set_signal(self, signal: str, value: bool) -> None:
        from abb_robot_client.rws import RWS  # requests: only for a cell with a gripper

        rws = self.config.rws
        if self._rws is None:
            assert rws.url is not None
            self._rws = RWS(rws.url.rstrip("/"), rws.username, rws.password)
        self._rws.set_digital_io(signal, int(value), rws.network, rws.unit)
        got = self._rws.get_digital_io(signal, rws.network, rws.unit)
        if int(got) != int(value):
            raise RuntimeError(f"{signal} reads {got} after being set to {int(value)}")


def _tri(v: int) -> bool | None:
    """A STATUS tri-state as a bool; None for unknown (or a value outside −1, 0, 1)."""
    return True if v == sm.TriState.TRUE else False if v == sm.TriState.FALSE else None


def controller_status(status: sm.Status | None) -> ControllerStatus:
    """The controller's state from its latest simple_message STATUS (all unknown before
    the first one). The RAPID server sends no RAPID execution state: ``rapid_running`` is
    None."""
    if status is None:
        return UNKNOWN_CONTROLLER
    modes = {int(sm.Mode.MANUAL): True, int(sm.Mode.AUTO): False}
    in_error = _tri(status.in_error)
    return ControllerStatus(
        e_stopped=_tri(status.e_stopped),
        motors_on=_tri(status.drives_powered),
        manual=modes.get(status.mode),
        in_error=in_error,
        motion_possible=_tri(status.motion_possible),
        error_code=status.error_code if in_error else None,
        source="simple_message STATUS",
    )


async def _make_client(config: AbbRobotConfig) -> AbbClient:
    """The client, built on the loop it will run on."""
    return AbbClient(config)
