"""The simulated cell behind the two driver interfaces: ``SimRobot`` and ``SimCamera``.

On virtual time (the default) a command that takes time, ``move_joints`` or
``set_gripper``, advances the cell's clock itself until it is done, yielding to the event
loop every 0.1 s of virtual time; ``stream`` only sets the servo's set-point and leaves
the clock to whoever runs it (``SimCell.advance_to``). In realtime pacing the same
commands wait on the wall clock while the cell's physics thread steps it; ``state`` reads
what that thread published after its last step, and ``stream`` hands it the set-point
for its next step (``SimCell.state_now``, ``SimCell.stream``).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Literal, Protocol

from cell.core.errors import DriverUnavailable
from cell.core.types import ControllerStatus, FloatArray, Frame, Image, JointState
from drivers.base import Camera, DriverCapabilities, ExposureSchedule, GripperResult, RobotDriver
from drivers.sim.delivery import DeliveryLine
from drivers.sim.timing import DT, PHYSICS_HZ

if TYPE_CHECKING:
    from drivers.sim.config import CameraConfig

_YIELD_EVERY_STEPS = 24  # 0.1 s of virtual time between yields to the event loop
_MOVE_TIMEOUT_S = 30.0  # beyond the planned duration; the servo always settles long before


class SimWorld(Protocol):
    """What the simulated drivers use of their world (:class:`drivers.sim.world.SimCell`).

    Times are on the world's clock (s), joint angles in rad. Every method that touches
    the world raises ``DriverUnavailable`` once it is closed (``check_open``).
    """

    @property
    def pacing(self) -> Literal["virtual", "realtime"]: ...
    @property
    def time(self) -> float: ...
    @property
    def wall_origin(self) -> float: ...
    @property
    def instant_motion(self) -> bool: ...
    @property
    def joint_limits(self) -> tuple[FloatArray, FloatArray]: ...
    @property
    def max_joint_speed(self) -> FloatArray: ...
    @property
    def moving(self) -> bool: ...
    @property
    def gripper_closed(self) -> bool: ...
    @property
    def holding(self) -> str | None: ...
    def check_open(self) -> None: ...
    def sync_wall_clock(self) -> None: ...
    def state_now(self) -> tuple[float, FloatArray, FloatArray, bool, bool, bool]: ...
    def stream(self, q: FloatArray) -> None: ...
    def step(self, dt: float = DT) -> None: ...
    def joint_state(self) -> tuple[FloatArray, FloatArray]: ...
    def start_move(self, q: FloatArray, duration: float) -> float: ...
    def move_done(self) -> bool: ...
    def command(self, q: FloatArray) -> None: ...
    def halt(self) -> None: ...
    def command_gripper(self, closed: bool) -> None: ...
    def gripper_done(self) -> bool: ...
    def gripper_result(self) -> GripperResult: ...
    def camera_config(self, name: str) -> CameraConfig: ...
    def capture(self, camera_name: str) -> tuple[Image, float]: ...
    def prepare(self, camera_name: str) -> None: ...
    def begin_capture(self, camera_name: str) -> None: ...
    def capture_ready(self, camera_name: str, timeout: float) -> bool: ...
    def end_capture(self, camera_name: str) -> tuple[Image, float]: ...
    def close_camera(self, camera_name: str) -> None: ...


class SimPendant:
    """The simulated controller's pendant and safety circuit: what an operator does at a
    real controller, for the tests of how the cell reacts to it.

    Not a mock of the driver: it changes the simulated controller, which then behaves as
    an IRC5 does. Nominal until used (drives on, no e-stop, auto, no error).

    - ``press_estop``: the e-stop is engaged and the drives go off; the arm brakes at
      full deceleration to rest and holds (a category 1 stop). ``release_estop`` only
      releases the button: the drives stay off until ``motors(True)``, as the IRC5's
      motors-on button must be pressed after an e-stop.
    - ``motors(False)``: the drives go off; the arm brakes to rest and holds.
    - With the e-stop engaged, the drives off or an error, the controller takes no
      motion: ``move_joints`` raises ``DriverUnavailable``, streamed set-points are
      ignored (the arm stays where it stopped).
    - ``set_manual``: the key switch; the simulated controller does not limit the speed
      itself (the cell's manual speed is the cell's to enforce).
    - ``set_error(code)``: a controller error (``in_error``); 0 clears it.

    Every change shows in the next ``SimRobot.state().controller``.
    """

    def __init__(self, robot: SimRobot) -> None:
        self._robot = robot
        self._e_stopped = False
        self._drives_on = True
        self._manual = False
        self._error_code = 0
        self._status = self._build()

    @property
    def e_stopped(self) -> bool:
        """The e-stop is engaged."""
        return self._e_stopped

    @property
    def drives_on(self) -> bool:
        """The drives are powered."""
        return self._drives_on

    @property
    def manual(self) -> bool:
        """The key switch is at manual."""
        return self._manual

    @property
    def error_code(self) -> int:
        """The controller's error number; 0 for none."""
        return self._error_code

    @property
    def motion_possible(self) -> bool:
        """Drives on, no e-stop, no error."""
        return self._drives_on and not self._e_stopped and self._error_code == 0

    def press_estop(self) -> None:
        """Engage the e-stop: drives off, the arm brakes to rest and holds."""
        self._e_stopped = True
        self._drives_on = False
        self._changed()
        self._robot._brake()

    def release_estop(self) -> None:
        """Release the e-stop button; the drives stay off until ``motors(True)``."""
        self._e_stopped = False
        self._changed()

    def motors(self, on: bool) -> None:
        """Switch the drives on or off (off: the arm brakes to rest and holds).

        Raises:
            DriverUnavailable: switching on while the e-stop is engaged.
        """
        if on and self._e_stopped:
            raise DriverUnavailable(
                "the simulated controller cannot switch its drives on while the e-stop is "
                "engaged: release it first"
            )
        self._drives_on = on
        self._changed()
        if not on:
            self._robot._brake()

    def set_manual(self, manual: bool) -> None:
        """Turn the key switch: manual (True) or auto (False)."""
        self._manual = manual
        self._changed()

    def set_error(self, code: int) -> None:
        """Raise a controller error ``code`` (0 clears it); the arm brakes to rest."""
        self._error_code = int(code)
        self._changed()
        if code:
            self._robot._brake()

    def status(self) -> ControllerStatus:
        """The controller's state now (built once per change: ``state()`` is on the
        control tick's path)."""
        return self._status

    def _changed(self) -> None:
        self._status = self._build()

    def _build(self) -> ControllerStatus:
        return ControllerStatus(
            e_stopped=self._e_stopped,
            motors_on=self._drives_on,
            manual=self._manual,
            in_error=self._error_code != 0,
            motion_possible=self.motion_possible,
            rapid_running=True,
            error_code=self._error_code or None,
            source="simulated controller",
        )


class SimRobot(RobotDriver):
    """The simulated arm as a ``RobotDriver``; joint angles in rad, times on the cell clock.

    ``pendant`` is the simulated controller's pendant (:class:`SimPendant`): e-stop,
    drives, key switch and errors for the tests.
    """

    def __init__(self, cell: SimWorld) -> None:
        self._cell = cell
        self._connected = True
        self._command_id = 0
        self.pendant = SimPendant(self)

    def _brake(self) -> None:
        """The controller stops the arm itself (e-stop, drives off, error): full
        deceleration to rest, and any waiting move ends."""
        self._cell.halt()
        self._command_id += 1

    def _check_motion(self, what: str) -> None:
        if not self.pendant.motion_possible:
            p = self.pendant
            why = (
                "the e-stop is engaged"
                if p.e_stopped
                else "its drives are off"
                if not p.drives_on
                else f"it reports error {p.error_code}"
            )
            raise DriverUnavailable(f"the simulated controller cannot {what}: {why}")

    @property
    def capabilities(self) -> DriverCapabilities:
        return DriverCapabilities(
            streaming=True,
            max_rate_hz=float(PHYSICS_HZ),
            gripper=True,
            virtual_time=self._cell.pacing == "virtual",
        )

    @property
    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        return self._cell.joint_limits

    @property
    def max_joint_speed(self) -> FloatArray:
        return self._cell.max_joint_speed

    def _check(self) -> None:
        if not self._connected:
            raise DriverUnavailable("the simulated robot is not connected; call connect()")
        self._cell.check_open()

    async def connect(self) -> None:
        self._cell.check_open()
        self._connected = True

    async def close(self) -> None:
        self._connected = False

    async def state(self) -> JointState:
        self._check()
        cell = self._cell
        if cell.pacing == "realtime":  # from the physics thread's last step, lock-free
            t, q, dq, moving, closed, holding = cell.state_now()
            return JointState(
                q=q,
                dq=dq,
                t=t,
                moving=moving,
                gripper_closed=closed,
                holding=holding,
                controller=self.pendant.status(),
            )
        cell.sync_wall_clock()
        q, dq = cell.joint_state()
        return JointState(
            q=q,
            dq=dq,
            t=cell.time,
            moving=cell.moving,
            gripper_closed=cell.gripper_closed,
            holding=cell.holding is not None,
            controller=self.pendant.status(),
        )

    async def _wait(self, done: Callable[[], bool], command_id: int, t_end: float) -> None:
        """Advance (virtual) or wait for (realtime) the clock until ``done()`` or superseded."""
        cell = self._cell
        n = 0
        while command_id == self._command_id and cell.time < t_end:
            if done():
                return
            if cell.pacing == "virtual":
                cell.step(DT)
                n += 1
                if n % _YIELD_EVERY_STEPS == 0:
                    await asyncio.sleep(0)
            else:
                await asyncio.sleep(DT)
                cell.sync_wall_clock()

    async def move_joints(self, q: FloatArray, duration: float) -> None:
        """Point-to-point move to ``q`` (rad) in at least ``duration`` s; returns on arrival.

        The move lasts longer than ``duration`` when the speed and acceleration limits ask
        for it. A later ``stream``, ``move_joints`` or ``stop`` supersedes it; this call
        then returns at once. Raises ``LimitViolation`` before any motion, and
        ``DriverUnavailable`` when the controller cannot move or stopped the arm during
        the move (``pendant``: e-stop, drives off, an error).
        """
        self._check()
        self._check_motion("move")
        cell = self._cell
        cell.sync_wall_clock()
        dur = cell.start_move(q, duration)
        self._command_id += 1
        cid = self._command_id
        t0 = cell.time
        if cell.instant_motion:
            # the joints jump; the move still takes the time it was given
            await self._wait(lambda: False, cid, t0 + max(duration, 0.0) + 1e-9)
        else:
            await self._wait(lambda: cell.move_done(), cid, t0 + dur + _MOVE_TIMEOUT_S)
        self._check_motion("finish the move")  # it stopped the arm on its own meanwhile

    async def stream(self, q: FloatArray) -> None:
        """Set the servo's set-point (rad) for this tick; the arm follows within its limits.

        In realtime pacing the set-point takes effect at the cell's next physics step
        (within 1/240 s), as a robot controller's servo cycle takes it."""
        self._check()
        if not self.pendant.motion_possible:
            return  # the controller takes no set-point: the arm holds where it stopped
        if self._cell.pacing == "realtime":
            self._cell.stream(q)
        else:
            self._cell.sync_wall_clock()
            self._cell.command(q)
        self._command_id += 1

    async def stop(self) -> None:
        """Brake at full deceleration and hold where the arm comes to rest."""
        self._check()
        self._cell.sync_wall_clock()
        self._cell.halt()
        self._command_id += 1

    async def set_gripper(self, closed: bool) -> GripperResult:
        """Close (grasp) or open (release) and report the outcome once the fingers stop."""
        self._check()
        cell = self._cell
        cell.sync_wall_clock()
        cell.command_gripper(closed)
        await self._wait(cell.gripper_done, self._command_id, cell.time + _MOVE_TIMEOUT_S)
        return cell.gripper_result()


class SimCamera(Camera):
    """One simulated camera as a ``Camera``: renders the cell at its current time.

    On virtual time ``capture`` returns at once with the image at the cell's clock. In
    realtime pacing it first waits for the camera's next frame time (``rate_hz`` on the
    wall clock), brings the cell up to the wall clock, then has the camera's render worker
    process draw a snapshot of that moment; ``t_capture`` is the snapshot's time. In
    realtime pacing the camera also takes a software trigger: ``capture_at(t)``.

    Every frame carries its arrival at the host, ``t_arrival``: ``delay_ms`` (the scene's
    camera key) after its exposure; in realtime pacing not before its render finished (the
    render is this camera's delivery delay, not the controller's), and with ``delivery:
    steady`` (the default) at a latency that 98 % of its renders fit in. On virtual time
    ``capture`` still returns at once and the runtime's clock delivers the frame at
    ``t_arrival``; in realtime pacing ``capture`` returns it then (:class:`DeliveryLine`).
    A triggered frame also returns at its arrival: ``capture_at`` exposes one frame and
    waits for it, ``capture_triggered`` (what the runtime uses) goes on exposing at the
    schedule's times while frames are in flight, so a delay beyond a frame period keeps
    the camera's rate.
    """

    def __init__(self, cell: SimWorld, name: str) -> None:
        cfg = cell.camera_config(name)
        self._cell = cell
        self.name = name
        self.rate_hz = float(cfg.rate_hz)
        self.resolution = (int(cfg.resolution[0]), int(cfg.resolution[1]))
        self._seq = 0
        self._next_due: float | None = None
        self._closed = False
        self.delay_s = float(cfg.delay_ms) / 1e3
        self._line = DeliveryLine(self.delay_s, self._cell_now, steady=cfg.delivery == "steady")

    def _cell_now(self) -> float:
        return time.monotonic() - self._cell.wall_origin

    @property
    def triggerable(self) -> bool:  # type: ignore[override]
        """Realtime pacing only: on virtual time the clock schedules every frame."""
        return self._cell.pacing == "realtime"

    def capture_at(self, t: float) -> Frame:
        """Realtime pacing: wait until ``t`` (s, cell clock), take that moment's frame, and
        return it at its arrival."""
        self._check_triggerable()
        return self._line.wait_for(self._line.stamp(self._expose_at(t)))

    def capture_triggered(self, schedule: ExposureSchedule) -> Frame:
        """Realtime pacing: the next frame to arrive, exposing at the schedule's times
        every frame due before it arrives (several in flight when ``delay_ms`` is longer
        than the schedule's spacing)."""
        self._check_triggerable()
        return self._line.pull(_SimSensor(self, lambda: schedule.take()), schedule.peek)

    def _check_triggerable(self) -> None:
        if not self.triggerable:
            raise NotImplementedError("a simulated camera on virtual time is not triggered")
        self._check()

    def _expose_at(self, t: float) -> Frame:
        """Wait until ``t`` (s, cell clock; at once if past), then render that moment."""
        delay = t - (time.monotonic() - self._cell.wall_origin)
        if delay > 0:
            time.sleep(delay)
        self._cell.sync_wall_clock()
        return self._take()

    def _check(self) -> None:
        if self._closed:
            raise DriverUnavailable(f"camera {self.name!r} has been closed")
        self._cell.check_open()

    def _take(self) -> Frame:
        image, t = self._cell.capture(self.name)
        # arrival on virtual time; realtime pacing restamps it after the render
        frame = Frame(
            camera=self.name, seq=self._seq, t_capture=t, image=image, t_arrival=t + self.delay_s
        )
        self._seq += 1
        return frame

    def _next_due_time(self) -> float:
        """Realtime pacing, free-running: the next frame time (s, cell clock) at
        ``rate_hz``, taken (a late frame does not cause a burst of catch-up frames)."""
        now = time.monotonic()
        if self._next_due is None:
            self._next_due = now
        due = self._next_due
        self._next_due = max(due + 1.0 / self.rate_hz, now)
        return due - self._cell.wall_origin

    def _begin_at(self, t: float) -> None:
        """Realtime pacing: wait until ``t`` (s, cell clock; at once if past), expose that
        moment and start its render."""
        delay = t - (time.monotonic() - self._cell.wall_origin)
        if delay > 0:
            time.sleep(delay)
        self._cell.sync_wall_clock()
        self._cell.begin_capture(self.name)

    def _end(self) -> Frame:
        """The frame :meth:`_begin_at` started (``t_arrival`` is the line's to stamp)."""
        image, t = self._cell.end_capture(self.name)
        frame = Frame(camera=self.name, seq=self._seq, t_capture=t, image=image)
        self._seq += 1
        return frame

    def _next_exposure(self) -> float:
        due = time.monotonic() if self._next_due is None else self._next_due
        return due - self._cell.wall_origin

    def prepare(self) -> None:
        """Virtual time with render workers: the worker starts this moment's frame now
        (``SimCell.prepare``); ``capture`` collects it."""
        if not self._closed and self._cell.pacing == "virtual":
            self._cell.prepare(self.name)

    def capture(self) -> Frame:
        self._check()
        if self._cell.pacing == "realtime":
            return self._line.pull(_SimSensor(self, self._next_due_time), self._next_exposure)
        return self._take()

    def close(self) -> None:
        """Stop capturing; in realtime pacing this also stops the camera's render worker."""
        self._closed = True
        self._cell.close_camera(self.name)


class _SimSensor:
    """A simulated camera's exposures for its :class:`DeliveryLine`: each begins at the
    time ``due()`` gives (s, cell clock) and is drawn by the camera's render worker."""

    def __init__(self, camera: SimCamera, due: Callable[[], float]) -> None:
        self._camera = camera
        self._due = due

    def begin(self) -> None:
        self._camera._begin_at(self._due())

    def ready(self, timeout: float) -> bool:
        return self._camera._cell.capture_ready(self._camera.name, timeout)

    def end(self) -> Frame:
        return self._camera._end()
