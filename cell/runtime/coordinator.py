"""The asyncio runtime: the coordinator that owns the robot, the cameras and the jobs.

It is the only thing that talks to drivers. The API (and the CLI) call its public coroutines
and read its state; they never touch a driver. One motion (a job, or a jog) runs at a time,
through the state machine (:mod:`cell.core.states`).

::

    cameras ─▶ pipeline (capture thread, tracker, filter) ─▶ MeasurementStore
                                                                   │
    job executor ─▶ calibrate (calibration.py)                     │
                    steps (steps.py)                               │
                    move ─▶ ServoRequest ─▶ ServoLoop (servo_loop.py, fixed rate h)
                                              │  measure, step (pure control.step),
                                              ▼  command (safety.limit_command), arrival
                                          robot.stream(q) ─▶ ServoResult | MoveFault

The coordinator builds the servo request, starts the loop, cancels it through the job's
task and records its outcome; the loop owns the ticks. On virtual time (the simulated
cell) the clock steps the simulation in lockstep with the loop; on wall time it sleeps
against absolute deadlines. The same code runs on both. The simulated world, when there
is one, stays beside the runtime (:class:`BuiltCell`): its ground truth is for the API and
the tools, never for the controller.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import time
from collections.abc import Awaitable, Callable, Coroutine, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from cell.config import CellConfig
from cell.core import control, jacobian, trajectory
from cell.core.errors import (
    Busy,
    CellError,
    ConfigError,
    DriverUnavailable,
    EmergencyStop,
    GraspFailed,
    GripperHolding,
    Halted,
    InvalidState,
    LinkLost,
    ManualMode,
    MeasurementOnly,
    MotorsOff,
    MoveFault,
    NotCalibrated,
    ObjectNotFound,
    RecoveryNeeded,
    RequestInvalid,
    StoreUnavailable,
    TargetNeedsObject,
    TargetUnknown,
)
from cell.core.jsonable import jsonable
from cell.core.keepout import check_keep_out_path
from cell.core.override import SpeedOverride
from cell.core.safety import (
    HaltLatch,
    SafetyLimits,
    check_joint_target,
)
from cell.core.states import Event, State, StateMachine, Transition, TransitionError
from cell.core.types import (
    UNKNOWN_CONTROLLER,
    ControllerStatus,
    FloatArray,
    Frame,
    Image,
    MarkerDetection,
)
from cell.runtime.calibration import (
    TEACH_MIN_FRAMES,
    TEACH_S_MAX,
    ActiveCalibration,
    CalibrationInfo,
    CalibrationResult,
    Stills,
    active_calibration,
    calibrate,
    calibration_info,
    teach_frame_count,
)
from cell.runtime.camera_guard import CameraGuard, recalibrates
from cell.runtime.clock import Clock, DedicatedWallClock, VirtualClock, WallClock
from cell.runtime.dice_view import DiceView
from cell.runtime.events import CellEvent, EventBus
from cell.runtime.loopstats import LoopStats
from cell.runtime.motion_loop import (
    FollowingBounds,
    JointTrajectoryController,
    MotionContext,
    MotionController,
    MotionLoop,
    controller_fault,
)
from cell.runtime.pipeline import (
    CameraWorker,
    Measurement,
    MeasurementStore,
    TickAlignedTrigger,
    TrackerStage,
)
from cell.runtime.results import (
    CameraStatus,
    CellStatus,
    CurrentJob,
    FaultEntry,
    GripResult,
    JointsResult,
    RecoverResult,
)
from cell.runtime.rtthread import LoopThread, tune_interpreter, untune_interpreter
from cell.runtime.servo_loop import (
    Goal,
    ServoContext,
    ServoLoop,
    ServoRequest,
    ServoResult,
    ViaPose,
    check_reachable,
    compose_relative,
)
from cell.runtime.steps import (
    Step,
    StepInterpreter,
    StepsResult,
    TeachResult,
    Via,
    WaitResult,
    check_ready,
    parse_steps,
)
from cell.runtime.store import CellStateRecord, JobRecord, Store, TargetRecord
from cell.runtime.telemetry import Telemetry, TelemetryScene, TelemetrySettings, next_step
from cell.vision.elevation import ELEVATION_CODES
from drivers.base import Camera, RobotDriver

log = logging.getLogger(__name__)


_GIL_SWITCH_S = 0.0001  # wall time: the longest a thread waits for the GIL (s)
# wall time with control.realtime_priority: the cameras' capture and tracker threads, just
# below the control loop's SCHED_FIFO 50 (the loop must preempt a tracker, not wait on it)
CAMERA_FIFO_PRIORITY = 40
# the arm "at the calibration pose" for the camera check: well under a test movement's step
_SAME_POSE_RAD = math.radians(0.5)


@dataclass
class _ActiveJob:
    record: JobRecord
    task: asyncio.Task[None]
    progress: dict[str, Any] = field(default_factory=dict)
    started: bool = False  # its coroutine has begun (a task cancelled before never runs)
    # the record's insert on the store's writer thread: the job moves only once it committed
    recorded: asyncio.Future[JobRecord] | None = None
    # it has ended (held, its state left): only its record's write is still to come, and
    # a client that reads that record may start the next motion at once
    ended: bool = False

    @property
    def running(self) -> bool:
        """The job still holds the cell."""
        return not self.ended and not self.task.done()


Truth = Callable[[], dict[str, Any]]


def _retrieved(fut: asyncio.Future[Any]) -> None:
    """Mark a future's exception as seen (asyncio logs one nobody read)."""
    if not fut.cancelled():
        fut.exception()


@dataclass(frozen=True)
class BuiltCell:
    """A runtime built from a config, and the simulated world beside it.

    The world's ground truth is for the API's ``/sim/truth``, the tools and the tests; the
    controller never sees it.

    Attributes:
        runtime: the cell controller.
        world: the simulated world (``drivers.sim.SimCell``), or None where nothing is
            simulated. The runtime closes it with itself.
    """

    runtime: CellRuntime
    world: Any | None = None

    @property
    def truth(self) -> Truth | None:
        """The simulator's ground truth (poses in m, joints in rad), or None."""
        world = self.world
        if world is None:
            return None
        truth: Truth = world.truth
        return truth


def build_runtime(config: CellConfig, *, store: Store | None = None) -> BuiltCell:
    """Build the devices ``config`` describes (:func:`~cell.runtime.build.build_cell`) and
    the runtime over them, its store at ``config.store.path`` unless given."""
    from cell.runtime.build import build_cell

    parts = build_cell(config)
    world = parts.sim
    runtime = CellRuntime(
        config,
        robot=parts.robot,
        cameras=parts.cameras,
        clock=parts.clock,
        store=store or Store(config.store.path, busy_timeout_s=config.store.busy_timeout_s),
        detectors=parts.detectors,
        release=None if world is None else world.close,
        telemetry_scene=TelemetryScene(
            urdf=parts.urdf,
            truth=None if world is None else world.truth,
            # a replayed or OpenCV camera may not state its size: no frustum for it
            image_sizes={
                c.name: (size[0], size[1])
                for c in config.cameras
                if (size := getattr(c, "resolution", None)) is not None
            },
        ),
    )
    return BuiltCell(runtime, world)


class CellRuntime:
    """The running cell controller.

    Build it with :func:`build_runtime` (or :meth:`from_config`) or with explicit drivers,
    then ``await start()``; ``await close()`` stops it and leaves the robot holding.
    ``release``, when given, is called last in ``close()``: it frees what the drivers share
    (the simulated world).
    """

    def __init__(
        self,
        config: CellConfig,
        *,
        robot: RobotDriver,
        cameras: dict[str, Camera],
        clock: Clock,
        store: Store,
        detectors: dict[str, Callable[..., Any]],
        release: Callable[[], None] | None = None,
        telemetry_scene: TelemetryScene | None = None,
    ) -> None:
        self.config = config
        self._robot = robot
        self.cameras = cameras
        self.clock = clock
        self.store = store
        self._release = release
        self.events = EventBus(listener=self._event_to_telemetry)
        # The scene (URDF, and the simulator's truth for frusta and dice) comes from the
        # build layer and goes straight to the telemetry thread: the controller never reads it.
        self.telemetry = Telemetry(
            TelemetrySettings.from_config(config.telemetry.rerun), telemetry_scene
        )
        self._servo: ServoLoop | None = None  # the running or last servo loop
        self.machine = StateMachine(on_transition=self._on_transition)
        self.halt_latch = HaltLatch()
        self.faults: list[FaultEntry] = []
        self.measurements = MeasurementStore(list(cameras))
        self.stats = LoopStats(1.0 / config.control.rate_hz)
        self.stages = {
            name: TrackerStage(
                name,
                detectors[name],
                self.measurements,
                clock.now,
                observer=self._observe,
                resolution=getattr(cam, "resolution", None),
            )
            for name, cam in cameras.items()
        }
        self.stills = Stills(
            self.measurements, {n: c.rate_hz for n, c in cameras.items()}, clock, self._joints
        )
        self.dice_view = DiceView(list(cameras))
        # (camera, frame seq) pairs and the holding flag the dice were last looked for in
        self._dice_looked_at: tuple[Any, ...] | None = None
        self._workers: list[CameraWorker] = []
        self._job: _ActiveJob | None = None
        self._background: set[asyncio.Task[None]] = set()  # job records still being written
        self._motion_lock = asyncio.Lock()
        lo, hi = robot.joint_limits
        self.limits = SafetyLimits(
            lower=np.asarray(lo, dtype=float),
            upper=np.asarray(hi, dtype=float),
            margin=math.radians(config.safety.joint_margin_deg),
            max_speed=np.asarray(robot.max_joint_speed, dtype=float),
            max_accel=np.full(6, math.radians(config.safety.max_accel_deg_s2)),
            keep_out=config.safety.keep_out_boxes(),
        )
        # what the robot controller last said of itself: its mode and its faults
        self.controller_status: ControllerStatus = UNKNOWN_CONTROLLER
        # The operator's speed override (PUT /override), in memory only: every motion's
        # trajectory time and speed clamp scale by it, read by the loop once per tick.
        self.override = SpeedOverride(config.control.override_percent)
        # The one motion loop: every motion (servo, jog, test movement) runs through it.
        self.motion = MotionLoop(self._motion_context(clock))
        self._stop_error: CellError | None = None  # why the running job was stopped, if not /stop
        self._watcher: asyncio.Task[None] | None = None
        self._q_seen: FloatArray | None = None  # the joints last read (rad)
        self._halt_signal = asyncio.Event()  # set with the halt latch: ends a grip's wait
        self.camera_guard = CameraGuard(store, config.calibration.camera_moved_px)
        self._camera_check: asyncio.Task[None] | None = None  # wall time, at start
        self._started = False
        # set once the process is being stopped (SIGTERM): a job it ends fails SHUTDOWN
        self._shutdown: str | None = None
        self._recovery_reason = ""  # why the cell needs (or last needed) a part recovery
        self._tuned = False  # tune_interpreter() was called (wall time)
        self._loop_thread: LoopThread | None = None
        self._loop_clock: Clock = clock
        self.loop_priority = "main event loop"
        # the cameras' capture and tracker threads (wall time only)
        self.camera_priority = "none (virtual time)"

    @property
    def robot(self) -> RobotDriver:
        """The robot driver this cell owns: the only path to the robot."""
        return self._robot

    @robot.setter
    def robot(self, robot: RobotDriver) -> None:
        # a driver wrapped after construction (a recording one) is the motion loop's too
        self._robot = robot
        self.motion.ctx.robot = robot

    # --- construction -----------------------------------------------------------------------

    @classmethod
    def from_config(cls, config: CellConfig, *, store: Store | None = None) -> CellRuntime:
        """Build the runtime for ``config``: its devices come from :func:`build_cell`."""
        return build_runtime(config, store=store).runtime

    async def start(self) -> None:
        """Connect the robot, start the cameras, and fail jobs a crash left behind.

        The cell starts in ``recovery_needed`` (not idle) when the store says a job was
        interrupted (a crash, or a stop mid-job) or the gripper holds a part."""
        interrupted = await self.store.write(self.store.fail_interrupted_jobs)
        for job_id in interrupted:
            self.events.publish("job", job_id=job_id, state="failed", reason="interrupted")
        held = self.store.cell_state()
        if interrupted and held.interrupted_job is None:
            # killed before the job's own mark was written: keep it until the recovery
            held = await self.store.write(self.store.set_interrupted_job, interrupted[-1])
        why = _recovery_reason(held)
        if why is not None:
            self._need_recovery(why)
        self.telemetry.start(list(self.cameras), self.robot.joint_limits)
        for problem in self.telemetry.problems:
            self.events.publish("info", message=f"telemetry: {problem}; running without it")
        if self.telemetry.enabled:
            # the calibration in force, so a viewer opened later still sees its health
            with contextlib.suppress(NotCalibrated):
                self.telemetry.calibration(self.active_calibration().estimate.diagnostics)
        await self.robot.connect()
        if self.config.control.realtime_priority and isinstance(self.clock, WallClock):
            self._loop_clock = DedicatedWallClock(self.clock.origin)
            self._loop_thread = LoopThread()
            self.loop_priority = self._loop_thread.start()
            self.motion.ctx.clock = self._loop_clock
            self.events.publish("info", message=f"control loop thread: {self.loop_priority}")
        if isinstance(self.clock, VirtualClock):
            vclock = self.clock
            for name, cam in self.cameras.items():
                stage = self.stages[name]
                vclock.add_periodic(
                    1.0 / cam.rate_hz,
                    _virtual_capture(cam, stage, vclock),
                    _virtual_prepare(cam),
                )
            # One frame from every camera, so the status shows the marker at once.
            await vclock.sleep(1e-6)
        else:
            h = 1.0 / self.config.control.rate_hz
            loop = asyncio.get_running_loop()
            fifo = CAMERA_FIFO_PRIORITY if self.config.control.realtime_priority else None
            self.camera_priority = "normal"
            for i, (name, cam) in enumerate(self.cameras.items()):
                trigger = None
                if self.config.control.align_capture and cam.triggerable:
                    # Stagger the cameras over a frame period so their renders or
                    # readouts do not contend for the same moment.
                    trigger = TickAlignedTrigger(
                        cam.rate_hz, h, phase_s=i / (len(self.cameras) * cam.rate_hz)
                    )
                worker = CameraWorker(
                    cam.capture,
                    self.stages[name],
                    now=self.clock.now,
                    trigger=trigger,
                    capture_triggered=cam.capture_triggered if trigger is not None else None,
                    on_fault=functools.partial(self._camera_fault_from_thread, loop, name),
                    fifo_priority=fifo,
                )
                worker.start()
                self._workers.append(worker)
            if fifo is not None and self._workers:
                got = [w.priority for w in self._workers]
                refused = [g for g in got if not g.startswith("SCHED_FIFO")]
                self.camera_priority = (refused or got)[0]  # a refusal says why
                self.events.publish(
                    "info", message=f"camera capture and tracker threads: {self.camera_priority}"
                )
        if self.robot.capabilities.motion:  # a replay never moves: nothing to misplace
            if self.clock.virtual:
                await self._check_cameras_at_start()  # every camera has its first frame
            else:
                self._camera_check = asyncio.create_task(self._check_cameras_at_start())
        if not self.clock.virtual:
            tune_interpreter(_GIL_SWITCH_S)
            self._tuned = True
            # Health pushed, not polled: the link and the controller's own state are read
            # while no motion runs too (on virtual time nothing changes between motions).
            self._watcher = asyncio.get_running_loop().create_task(
                self._watch_robot(), name="robot-watch"
            )
        self._started = True
        self.events.publish("info", message="cell controller started")

    async def shutdown(self, signal_name: str | None = None) -> None:
        """The process is being stopped (``signal_name``: SIGTERM from systemd, SIGINT):
        hold the robot now and end any job as failed ``SHUTDOWN``. What a restart needs
        (the interrupted job, ``holding``) stays in the store, so the cell starts in
        ``recovery_needed``. ``close`` calls it first; the server calls it on the signal
        itself, before its graceful wait for open connections."""
        if self._shutdown is not None:
            return
        how = f" ({signal_name})" if signal_name else ""
        self._shutdown = f"the cell controller was stopped{how} mid-job"
        job_running = self._job is not None and not self._job.task.done()
        if job_running or self._motion_lock.locked():
            await self.halt(f"the cell controller was stopped{how}")

    async def close(self) -> None:
        """Hold the robot and fail any job (:meth:`shutdown`), stop the cameras, and close
        the store once every write queued (the job's record, its state) has committed."""
        if self._watcher is not None:
            self._watcher.cancel()
            with contextlib.suppress(BaseException):
                await self._watcher
            self._watcher = None
        if self._camera_check is not None:
            self._camera_check.cancel()
        with contextlib.suppress(Exception):
            await self.shutdown()
        if self._job is not None and not self._job.task.done():
            self._job.task.cancel()
            with contextlib.suppress(BaseException):
                await self._job.task
        with contextlib.suppress(Exception):
            await self.robot.stop()
        if self._background:
            await asyncio.gather(*self._background, return_exceptions=True)
        for w in self._workers:
            w.stop()
        if self._tuned:
            untune_interpreter()
            self._tuned = False
        if self._loop_thread is not None:
            self._loop_thread.stop()
        with contextlib.suppress(Exception):
            await self.robot.close()
        for cam in self.cameras.values():
            cam.close()
        if self._release is not None:
            self._release()
        self.telemetry.close()
        # finishes the writes still queued (a job's last record) off the loop
        await asyncio.to_thread(self.store.close)

    # --- telemetry --------------------------------------------------------------------------

    def _observe(self, frame: Frame, m: Measurement) -> None:
        if not self.telemetry.enabled:
            return
        servo = self._servo
        self.telemetry.frame(
            frame.camera,
            frame.seq,
            frame.t_capture,
            frame.image,
            m.raw,
            None if servo is None else servo.goal_image(frame.camera),
            None if servo is None else servo.reference_image(frame.camera),
        )

    def _event_to_telemetry(self, ev: CellEvent) -> None:
        if not self.telemetry.enabled:
            return
        try:
            self._log_event(ev)
        except Exception:  # telemetry must never fail the publisher (a job, the loop)
            log.warning("telemetry could not log event %s", ev.type, exc_info=True)

    def _log_event(self, ev: CellEvent) -> None:
        d = ev.data
        if ev.type == "fault":
            code = str(d.get("code", "FAULT"))
            text = f"FAULT {code}: {d.get('message', '')} Next: {next_step(code)}."
            self.telemetry.event(text, "ERROR" if code != "CAMERA_DROPPED" else "WARN")
        elif ev.type == "state":
            text = f"state {d.get('source')} -> {d.get('target')} ({d.get('event')})"
            reason = d.get("reason")
            self.telemetry.event(f"{text}: {reason}" if reason else text, "INFO")
        elif ev.type == "job":
            self.telemetry.event(
                "job " + ", ".join(f"{k}={v}" for k, v in d.items()),
                "WARN" if d.get("state") in ("failed", "cancelled") else "INFO",
            )
            if "step" in d and "of" in d:
                self.telemetry.job_step(
                    str(d["job_id"]), int(d["step"]), int(d["of"]), str(d.get("kind", ""))
                )
        else:
            self.telemetry.event(str(d.get("message", d)), "INFO")

    # --- state ------------------------------------------------------------------------------

    @property
    def state(self) -> State:
        """The cell's current state."""
        return self.machine.state

    def _on_transition(self, tr: Transition) -> None:
        self.events.publish(
            "state",
            source=tr.source.value,
            target=tr.target.value,
            event=tr.event.value,
            reason=tr.reason,
        )

    def _fault(self, err: CellError) -> None:
        entry = FaultEntry(err.code, err.message, time.time())
        self.faults.append(entry)
        del self.faults[:-50]
        self.events.publish("fault", code=entry.code, message=entry.message, t=entry.t)
        if isinstance(err, EmergencyStop | MotorsOff):
            ev = Event.ESTOP if isinstance(err, EmergencyStop) else Event.MOTORS_OFF
            if self.machine.allowed(ev) and self.state is not State(ev.value):
                self.machine.apply(ev, err.message)
        elif isinstance(err, LinkLost) or not self.robot.link_up:
            if self.machine.allowed(Event.LINK_LOST) and self.state is not State.LINK_LOST:
                self.machine.apply(Event.LINK_LOST, err.message)
        elif self.machine.allowed(Event.FAULT):
            self.machine.apply(Event.FAULT, err.message)

    def _camera_fault_from_thread(
        self, loop: asyncio.AbstractEventLoop, camera: str, message: str | None
    ) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: nobody to tell
            loop.call_soon_threadsafe(self._camera_fault, camera, message)

    def _camera_fault(self, camera: str, message: str | None) -> None:
        """A camera's capture failed (``message``) or delivers again (None)."""
        if message is not None:
            self._fault(DriverUnavailable(f"camera {camera!r}: {message}", camera=camera))
        else:
            self.events.publish("info", message=f"camera {camera!r} delivers frames again")

    def _watch_link(self) -> None:
        """Enter ``link_lost`` when the robot's link is down (a network driver reports it)."""
        if not self.robot.link_up and self.state not in (State.LINK_LOST, State.HALTED):
            self._fault(LinkLost("the link to the robot controller is down"))

    def observe_controller(self, status: ControllerStatus) -> None:
        """Act on what the robot controller says of itself: its manual mode is a flag; an
        emergency stop or drives off stop the running job with that code, hold the robot
        and enter ``estop`` or ``motors_off``."""
        self.controller_status = status
        fault = controller_fault(status)
        if fault is None or self.state is State.ESTOP:
            return
        if self.state is State.MOTORS_OFF and isinstance(fault, MotorsOff):
            return
        self._fault(fault)
        if self._job is not None and not self._job.task.done():
            self._stop_error = fault
            self._job.task.cancel()
        self._spawn(self._hold())  # kept until it ends: an unreferenced task may be collected

    async def _watch_robot(self) -> None:
        """Wall time: the link and the controller's state every ``safety.watch_period_ms``."""
        period = self.config.safety.watch_period_ms / 1e3
        while True:
            await asyncio.sleep(period)
            try:
                self._watch_link()
                if self.robot.link_up:
                    js = await self.robot.state()
                    self._q_seen = js.q.copy()
                    self.observe_controller(js.controller)
            except Exception:  # a read that fails is the link's business; keep watching
                log.debug("robot watch: reading the robot failed", exc_info=True)

    @property
    def manual(self) -> bool:
        """The robot controller is in manual mode (the pendant's key switch)."""
        return self.controller_status.manual is True

    def _speed_factor(self) -> float:
        """The share of the configured speeds every motion runs at now (manual mode)."""
        return self.config.safety.manual_speed_percent / 100.0 if self.manual else 1.0

    def _check_manual_jobs(self) -> None:
        """Refuse a task job in the controller's manual mode unless ``safety.manual_jobs``."""
        if self.manual and not self.config.safety.manual_jobs:
            raise ManualMode(
                "the robot controller is in manual mode: task jobs need auto mode (or "
                "safety.manual_jobs: true); jogs and moves run at "
                f"{self.config.safety.manual_speed_percent:g} % speed",
                manual_speed_percent=self.config.safety.manual_speed_percent,
            )

    def capture_leads(self) -> dict[str, float]:
        """Each tick-aligned camera's exposure lead now (s): how long before a control tick
        its frames are exposed (:class:`~cell.runtime.pipeline.TickAlignedTrigger`). Empty
        on virtual time and with ``control.align_capture`` off."""
        return {w.camera: w.trigger.lead_s for w in self._workers if w.trigger is not None}

    async def status(self) -> CellStatus:
        """State, joints, per-camera marker visibility and age, loop stats, job, faults."""
        self._watch_link()
        js = await self.robot.state()
        self._q_seen = js.q.copy()
        self.observe_controller(js.controller)
        now = self.clock.now()
        dropped = {w.camera: w.mailbox.dropped for w in self._workers}
        camera_faults = {w.camera: w.last_error for w in self._workers}
        cams: dict[str, CameraStatus] = {}
        for name in self.cameras:
            m = self.measurements.latest(name)
            seen = self.measurements.last_seen(name)
            stage = self.stages[name]
            cams[name] = CameraStatus(
                marker_visible=m is not None and m.points is not None,
                age_ms=None if seen is None else max(0.0, (now - seen.t_capture) * 1e3),
                frames=stage.processed,
                tracker_errors=stage.errors,
                dropped_frames=dropped.get(name, 0) + self.cameras[name].dropped_frames,
                fault=camera_faults.get(name),
                bad_frames=stage.bad_frames,
                bad_frame=stage.last_bad_frame,
                tracker_error=stage.last_error,
            )
        job = None
        if self._job is not None and self._job.running:
            job = CurrentJob(self._job.record.id, self._job.record.kind, dict(self._job.progress))
        return CellStatus(
            state=self.state.value,
            halted=self.halt_latch.is_set,
            halt_reason=self.halt_latch.reason,
            time_s=now,
            virtual_time=isinstance(self.clock, VirtualClock),
            joints_deg=[math.degrees(x) for x in js.q],
            gripper_closed=js.gripper_closed,
            holding=js.holding,
            cameras=cams,
            loop={
                **self.stats.report(),
                "thread": self.loop_priority,
                "camera_threads": self.camera_priority,
            },
            job=job,
            calibration_id=self.store.active_calibration_id(),  # from memory: never waits
            faults=list(self.faults[-10:]),
            robot_link=self.robot.link_report(),
            manual=self.manual,
            controller_faults=[f.value for f in js.controller.faults],
            override_percent=self.override.percent,
        )

    # --- operator commands ------------------------------------------------------------------

    async def halt(self, reason: str = "stop requested by the operator") -> None:
        """Halt now: latch the halt, cancel the motion job and tell the robot to stop.

        Nothing here waits before the driver's stop: no store, no other driver call. The
        job is cancelled first, so that a stop that raises still ends it."""
        self.halt_latch.set(reason)
        self._halt_signal.set()
        if self.machine.allowed(Event.HALT) and self.state is not State.HALTED:
            self.machine.apply(Event.HALT, reason)
        if self.store.cell_state().holding:  # from memory: no wait
            # reset then leads to recovery_needed, never straight to idle
            self._need_recovery(f"the cell halted while the gripper held a part ({reason})")
        if self._job is not None and not self._job.task.done():
            self._job.task.cancel()
        await self.robot.stop()

    async def reset(self) -> None:
        """Clear the halt latch and the faults; the cell returns to idle."""
        if self._job is not None and self._job.running:
            raise Busy("a job is still running; cancel it before resetting")
        if not self.robot.link_up:
            raise LinkLost(
                "the link to the robot controller is still down; the driver is reconnecting, "
                "reset once it is back"
            )
        if self.state in (State.ESTOP, State.MOTORS_OFF):
            # leaves only once the controller is back: the e-stop released, the drives on
            status = (await self.robot.state()).controller
            self.controller_status = status
            still = controller_fault(status)
            if still is not None:
                raise type(still)(f"cannot reset yet: {still.message}", **still.details)
        self.halt_latch.reset()
        self._halt_signal.clear()
        self.faults.clear()
        self._stop_error = None
        if self.state is not State.IDLE:
            self.machine.apply(Event.RESET, "reset by the operator")

    def _need_recovery(self, reason: str) -> None:
        """A part may be held where no job will put it down: enter ``recovery_needed`` (or
        latch it under a stronger state, so that reset leads there)."""
        if self.machine.recovery_pending and self.machine.target(Event.RECOVERY_NEEDED) in (
            self.state,
            None,
        ):
            return  # owed already: the first reason stands, and no repeated state event
        self._recovery_reason = reason
        if self.machine.allowed(Event.RECOVERY_NEEDED):
            self.machine.apply(Event.RECOVERY_NEEDED, reason)

    def _recovery_refused(self) -> RecoveryNeeded:
        return RecoveryNeeded(
            f"the cell needs a part recovery ({self._recovery_reason or 'a part may be held'}):"
            " only jogs run (at reduced speed); once the part is put down, or kept on "
            'purpose, POST /recover {"release": true} or {"release": false}',
            reason=self._recovery_reason,
        )

    def _check_not_recovering(self) -> None:
        if self.state is State.RECOVERY_NEEDED:
            raise self._recovery_refused()

    def check_gripper_empty(self, task: str) -> None:
        """Refuse, before any motion, a job that grasps parts while the gripper holds one
        (kept at a recovery), or while the cell needs a recovery.

        Raises:
            RecoveryNeeded: the cell is in ``recovery_needed``.
            GripperHolding: the store says the gripper holds a part.
        """
        self._check_not_recovering()
        if self.store.cell_state().holding:
            raise GripperHolding(
                f"the gripper holds a part (kept at the last recovery); {task} starts with "
                "an empty gripper: jog to where the part may go and open the gripper "
                '(POST /grip {"closed": false}) first',
                task=task,
            )

    def _check_can_move(self, *, locked: bool = False, jog: bool = False) -> None:
        """Refuse a motion now (``jog``: a jog, the one motion ``recovery_needed``
        allows)."""
        if not self.robot.capabilities.motion:
            raise MeasurementOnly(
                "this cell is measurement only (a replay): it tracks and measures, and "
                "refuses every motion",
                reason="MEASUREMENT_ONLY",
            )
        self._watch_link()
        if self.state is State.ESTOP:
            raise EmergencyStop(
                "the robot controller reported an emergency stop: release it, switch the "
                "motors on, then reset the cell"
            )
        if self.state is State.MOTORS_OFF:
            raise MotorsOff("the robot controller's drives are off: switch them on, then reset")
        if self.state is State.LINK_LOST:
            raise LinkLost(
                "the link to the robot controller was lost"
                + ("; it is back, reset the cell" if self.robot.link_up else "; reconnecting")
            )
        if self.halt_latch.is_set:
            raise Halted(f"the cell is halted ({self.halt_latch.reason}); reset it first")
        if self.state is State.FAULT:
            last = self.faults[-1].message if self.faults else "a fault"
            raise Halted(f"the cell has a fault ({last}); reset it first")
        if not jog:
            self._check_not_recovering()
        busy_lock = self._motion_lock.locked() and not locked
        if busy_lock or (self._job is not None and self._job.running):
            raise Busy("another motion job is running; wait for it or cancel it")

    # --- jobs -------------------------------------------------------------------------------

    def _launch(
        self,
        kind: str,
        request: dict[str, Any],
        event: Event,
        body: Callable[[_ActiveJob], Awaitable[Any]],
    ) -> JobRecord:
        self._check_can_move()
        if not recalibrates(kind, request):  # calibrating is how a moved camera is put right
            self.check_cameras()
        # The record is inserted on the store's writer thread; the job holds the cell (BUSY
        # to others) from now on, and moves only once the insert committed. The API's 202
        # waits for that commit too (job_recorded).
        record = self.store.new_job(kind, request)
        loop = asyncio.get_running_loop()
        recorded = asyncio.wrap_future(self.store.submit(self.store.insert_job, record), loop=loop)
        recorded.add_done_callback(_retrieved)  # a refusal is the route's to report
        holder: dict[str, _ActiveJob] = {}

        async def run() -> None:
            active = holder["job"]
            active.started = True
            try:
                await asyncio.shield(recorded)
            except StoreUnavailable as exc:
                log.warning(
                    "job %s not started: its record could not be stored: %s", record.id, exc
                )
                return  # never moved, never recorded: the request that asked is told 503
            except asyncio.CancelledError:
                await self._record_cancelled(record)
                return
            try:
                async with self._motion_lock:
                    if self.halt_latch.is_set:
                        # halted between the request and the job's start: it never moves
                        raise asyncio.CancelledError
                    self.machine.apply(event, f"{kind} job {record.id}")
                    # unrecordable: never moves
                    await self.store.write(self.store.update_job, record.id, "running")
                    # until it ends here: a restart that finds it set needs a recovery
                    await self.store.write(self.store.set_interrupted_job, record.id)
                    self.events.publish("job", job_id=record.id, kind=kind, state="running")
                    result = await body(active)
            except asyncio.CancelledError:
                await self._hold()
                stopped_by = self._stop_error
                if stopped_by is not None:  # the controller stopped it, not an operator
                    self._stop_error = None
                    active.ended = True
                    await self._record_stopped(record, stopped_by)
                    return
                self._done()
                active.ended = True
                await self._job_ended(record.id, "cancelled")
                await self._record_cancelled(record)
                return
            except (CellError, TransitionError) as exc:
                err = exc if isinstance(exc, CellError) else InvalidState(str(exc))
                await self._hold()
                if isinstance(err, MoveFault | DriverUnavailable):
                    self._fault(err)
                else:
                    self._done()
                active.ended = True
                await self._job_ended(record.id, f"failed {err.code}")
                self.events.publish(
                    "job", job_id=record.id, state="failed", code=err.code, message=err.message
                )
                await self._record_job(
                    record.id,
                    "failed",
                    error={
                        "code": err.code,
                        "message": err.message,
                        "details": jsonable(err.details),
                    },
                )
                return
            except Exception as exc:  # a bug: fail the job loudly, hold the robot
                log.exception("job %s crashed", record.id)
                await self._hold()
                self._fault(CellError(f"internal error in {kind} job: {exc}"))
                active.ended = True
                await self._job_ended(record.id, "failed INTERNAL")
                await self._record_job(
                    record.id,
                    "failed",
                    error={"code": "INTERNAL", "message": f"internal error: {exc}", "details": {}},
                )
                return
            # The cell's state first and the record last: a client that reads the job's
            # end may send the next motion at once, and finds the cell ready for it.
            self._done()
            active.ended = True
            await self._job_ended(record.id, "succeeded")
            # the event before the record: a client that saw the record may read the event
            self.events.publish("job", job_id=record.id, state="succeeded")
            await self._record_job(record.id, "succeeded", result=jsonable(result))

        def unstarted(task: asyncio.Task[None]) -> None:
            # A task cancelled before its first step never runs run(): end its job here.
            if task.cancelled() and not holder["job"].started:
                self._spawn(self._record_cancelled(record))

        task = loop.create_task(run(), name=f"job-{record.id}")
        task.add_done_callback(unstarted)
        holder["job"] = self._job = _ActiveJob(record, task, recorded=recorded)
        return record

    async def job_recorded(self, record: JobRecord) -> JobRecord:
        """Wait until the record of a job just started is committed: the promise a 202
        makes. Raises ``StoreUnavailable`` when it cannot be stored; that job then never
        moves nor holds the cell."""
        active = self._job
        if active is not None and active.record.id == record.id and active.recorded is not None:
            return await asyncio.shield(active.recorded)
        return record  # not the job in hand: it ran, so its record was stored

    def _spawn(self, coro: Coroutine[Any, Any, None]) -> None:
        """Run ``coro`` as a task the runtime keeps until it ends (``close`` awaits it)."""
        task = asyncio.get_running_loop().create_task(coro)
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    async def _record_job(self, job_id: str, state: str, **outcome: Any) -> None:
        """Record how a job ended. A database that cannot be written then (locked, disk
        full) is a fault entry in ``/status``, not a crash of the job's task: the robot
        holds already and the state machine moves on as usual. The record keeps its last
        state; one left ``running`` is marked failed (``INTERRUPTED``) at the next start."""
        try:
            await self.store.write(self.store.update_job, job_id, state, **outcome)
        except KeyError:
            # cancelled before its record could be stored: there is no record to end
            log.warning("job %s ended %s before its record was stored", job_id, state)
        except StoreUnavailable as exc:
            log.error("job %s ended %s but could not be recorded: %s", job_id, state, exc)
            entry = FaultEntry(exc.code, exc.message, time.time())
            self.faults.append(entry)
            del self.faults[:-50]
            self.events.publish("fault", code=entry.code, message=entry.message, t=entry.t)

    async def _record_stopped(self, record: JobRecord, err: CellError) -> None:
        """A job ended from outside by a fault of the cell (the controller's e-stop)."""
        await self._record_job(
            record.id,
            "failed",
            error={"code": err.code, "message": err.message, "details": jsonable(err.details)},
        )
        self.events.publish(
            "job", job_id=record.id, state="failed", code=err.code, message=err.message
        )

    async def _job_ended(self, job_id: str, how: str) -> None:
        """A job that moved ended in this process (``how``: its outcome). It is no longer
        interrupted, unless the process is stopping (SIGTERM): then the mark stays and the
        next start needs a recovery. A job that ended with a part in the gripper leaves it
        where no job will put it down: the cell needs a recovery."""
        if self._shutdown is None:
            try:
                await self.store.write(self.store.set_interrupted_job, None)
            except StoreUnavailable as exc:  # the next start asks for a recovery: safe
                log.error("job %s ended but its interrupted mark stays: %s", job_id, exc)
        if how != "succeeded" and self.store.cell_state().holding:
            self._need_recovery(f"job {job_id} ended ({how}) with a part in the gripper")

    async def _record_cancelled(self, record: JobRecord) -> None:
        if self._shutdown is not None:
            # SIGTERM mid-job: the robot held (shutdown halted it); the job failed
            js = None
            with contextlib.suppress(Exception):
                js = await self.robot.state()
            details = {} if js is None else {"joints_deg": [math.degrees(x) for x in js.q]}
            await self._record_job(
                record.id,
                "failed",
                error={"code": "SHUTDOWN", "message": self._shutdown, "details": details},
            )
            self.events.publish(
                "job", job_id=record.id, state="failed", code="SHUTDOWN", message=self._shutdown
            )
            return
        reason = self.halt_latch.reason or "cancelled by the operator"
        await self._record_job(
            record.id,
            "cancelled",
            error={"code": "CANCELLED", "message": reason, "details": {}},
        )
        self.events.publish("job", job_id=record.id, state="cancelled", reason=reason)

    def _done(self) -> None:
        if self.machine.allowed(Event.DONE):
            self.machine.apply(Event.DONE, "job finished")

    async def _hold(self) -> None:
        with contextlib.suppress(Exception):
            await self.robot.stop()

    async def wait_job(self, job_id: str) -> JobRecord:
        """Wait until job ``job_id`` has ended and return its record."""
        if self._job is not None and self._job.record.id == job_id:
            with contextlib.suppress(BaseException):
                await asyncio.shield(self._job.task)
        await self.store.drain()  # its last record, if written after the task ended
        job = self.store.get_job(job_id)
        if job is None:
            raise KeyError(job_id)
        return job

    async def cancel_job(self, job_id: str) -> JobRecord:
        """Stop the job's motion and cancel it; a finished job is returned as it is."""
        if self._job is not None and self._job.record.id == job_id and not self._job.task.done():
            # first: its record may still be on its way to the store
            self._job.task.cancel()
            return await self.wait_job(job_id)
        job = self.store.get_job(job_id)
        if job is None:
            raise KeyError(job_id)
        return job

    # --- calibrate --------------------------------------------------------------------------

    def start_calibration(self) -> JobRecord:
        """Start the test movements that estimate the Jacobian; returns the job."""
        return self._launch("calibrate", {}, Event.CALIBRATE, self._calibrate_job)

    async def _calibrate_job(self, job: _ActiveJob) -> CalibrationResult:
        return await self.calibrate_now(job.progress)

    async def calibrate_now(self, progress: dict[str, Any]) -> CalibrationResult:
        """Make the test movements from where the robot stands (the job holds the lock)."""
        result, estimate = await calibrate(
            self.config.calibration,
            cameras=list(self.cameras),
            limits=self.limits,
            joints=self._joints,
            move_joints=self._move_joints,
            stills=self.stills,
            store=self.store,
            progress=progress,
            views=self._latest_views,
        )
        self.telemetry.calibration(estimate.diagnostics)
        # The robot is back at the start pose: the background the cameras are checked
        # against, from frames exposed once it rests there (a driver that reports arrival
        # on a slow state stream returns before its cameras show the arm at rest).
        await self.stills.settle()
        await self.stills.collect(1, list(self.cameras), within_s=TEACH_S_MAX)
        self.camera_guard.remember(result.calibration_id, self._latest_images())
        await self.look_for_dice()
        self.events.publish("info", message="calibrated", calibration_id=result.calibration_id)
        for w in result.warnings:
            if w["code"] in ELEVATION_CODES:
                self.events.publish("info", message=w["message"], warning=w["code"], **w["details"])
        return result

    def calibration_info(self) -> CalibrationInfo:
        """The active calibration: Jacobian, singular values, condition number, weak modes."""
        return calibration_info(self.store)

    def active_calibration(self) -> ActiveCalibration:
        """The calibration in force, typed and checked against the cameras.

        Raises ``NotCalibrated``, or ``CAMERA_MOVED`` when one of its cameras moved since."""
        self.camera_guard.require_calibration()  # CAMERA_MOVED: its camera moved since
        return active_calibration(self.store, list(self.cameras))

    # --- a moved camera (camera_guard.py) ---------------------------------------------------

    def _latest_images(self) -> dict[str, Image]:
        return {name: image for name, (image, _) in self._latest_views().items()}

    def check_cameras(self) -> None:
        """Compare each camera's newest frame with its calibration's background reference.

        Raises:
            CameraMoved: a camera was found moved now (a fault: the cell enters ``fault``),
                or one was before and the active calibration has not been redone since.
        """
        moved = []
        if self._at_calibration_pose():
            moved = self.camera_guard.check(self._latest_images())
        for err in moved:
            self._fault(err)
        if moved:
            raise moved[0]
        self.camera_guard.require_calibration()

    def _at_calibration_pose(self) -> bool:
        """Whether the arm stands at the active calibration's start pose (within
        :data:`_SAME_POSE_RAD` per joint, by the last reading): there the background is
        the reference's, the arm's own image included. Elsewhere the arm can fill enough of
        a small image for its features to outvote the background's (a false move: seen at
        320×240 with the arm 3° away), so the comparison waits for that pose."""
        rec = self.store.active_calibration()
        q = self._q_seen
        if rec is None or not rec.joints or q is None:
            return False
        return bool(np.max(np.abs(np.asarray(rec.joints, dtype=float) - q)) <= _SAME_POSE_RAD)

    async def _check_cameras_at_start(self) -> None:
        with contextlib.suppress(Exception):
            self._q_seen = (await self.robot.state()).q.copy()
        for _ in range(100):  # wall time: the first frames come in after start() returned
            if all(stage.last is not None for stage in self.stages.values()):
                break
            await asyncio.sleep(0.05)
        with contextlib.suppress(CellError):  # a fault entry and an event; start goes on
            self.check_cameras()

    # --- jog and teach ----------------------------------------------------------------------

    async def jog(
        self, joints_deg: list[float] | None = None, delta_deg: list[float] | None = None
    ) -> JointsResult:
        """Point-to-point joint move for teaching: absolute ``joints_deg`` or ``delta_deg``.

        Refused before any motion when the target is beyond the limits.
        """
        if (joints_deg is None) == (delta_deg is None):
            raise ConfigError("give exactly one of joints_deg or delta_deg")
        self._check_can_move(jog=True)
        q = await self._jog_target(joints_deg, delta_deg)
        async with self._motion_lock:
            self._check_can_move(locked=True, jog=True)  # a halt may have come meanwhile
            # a part recovery: the operator moves a part nobody planned for, slowly
            recovering = self.state is State.RECOVERY_NEEDED
            factor = self.config.safety.recovery_speed_percent / 100 if recovering else 1.0
            self.machine.apply(Event.JOG, "jog at reduced speed" if recovering else "jog")
            try:
                try:
                    await self._move_joints(q, speed_factor=factor)
                except MoveFault as exc:  # the arm did not follow: a fault of the cell
                    self._fault(exc)
                    raise
                await self.stills.settle()
                await self.look_for_dice()
                if self.halt_latch.is_set:  # the halt superseded the move: it returned early
                    raise Halted(
                        f"the jog was halted ({self.halt_latch.reason}); the robot holds",
                        joints_deg=[math.degrees(x) for x in await self._joints()],
                    )
            except asyncio.CancelledError:
                await self._hold()
                raise
            finally:
                self._done()
        return JointsResult([math.degrees(x) for x in await self._joints()])

    async def jog_now(
        self, joints_deg: list[float] | None, delta_deg: list[float] | None
    ) -> JointsResult:
        """A jog inside a running job (which holds the motion lock)."""
        q = await self._jog_target(joints_deg, delta_deg)
        await self._move_joints(q)
        await self.stills.settle()
        await self.look_for_dice()
        return JointsResult([math.degrees(x) for x in await self._joints()])

    async def _jog_target(
        self, joints_deg: list[float] | None, delta_deg: list[float] | None
    ) -> FloatArray:
        """The jog's joint target (rad); raises ``LimitViolation`` beyond the limits."""
        q: FloatArray
        if joints_deg is not None:
            q = np.radians(np.asarray(joints_deg, dtype=float))
        elif delta_deg is not None:
            q = await self._joints() + np.radians(np.asarray(delta_deg, dtype=float))
        else:
            raise ConfigError("give exactly one of joints_deg or delta_deg")
        check_joint_target(self.limits, q, what="the jog target")
        return q

    async def teach(self, name: str, obj: str | None = None) -> TargetRecord:
        """Store the current marker image, per camera, as the named affine target.

        With ``obj="dice"`` the target is taught by showing at a die (thesis §3.2): the
        operator has put the gripper at its grasp pose at one die; the die nearest the
        gripper, in its last unoccluded view, is stored with the marker's image, the
        relation between the two (see :meth:`_teach`).
        """
        self._check_not_recovering()
        self.active_calibration()
        if self._motion_lock.locked():
            raise Busy("cannot teach while the robot is moving")
        # Teaching averages still frames: it holds the motion lock as a state of its own,
        # so no jog, grip or job starts beside it.
        async with self._motion_lock:
            self._check_can_move(locked=True)
            self.machine.apply(Event.TEACH, f"teach {name}")
            try:
                return await self._teach(name, obj)
            finally:
                self._done()

    async def teach_now(self, name: str, obj: str | None = None) -> TeachResult:
        """Teach inside a running job (the robot stands still between its steps)."""
        return TeachResult((await self._teach(name, obj)).name)

    def _latest_views(self) -> dict[str, tuple[Image, MarkerDetection | None]]:
        """Each camera's newest image and the marker's detection in it."""
        out = {}
        for name, stage in self.stages.items():
            if stage.last is not None:
                frame, m = stage.last
                out[name] = (frame.image, m.detection)
        return out

    async def look_for_dice(self) -> None:
        """Find the dice in the newest frame of every camera (the robot stands still); the
        frames looked at last time again (nothing new came in) are not looked at twice."""
        images = {}
        seen = []
        for name, stage in self.stages.items():
            if stage.last is not None:
                frame, m = stage.last
                images[name] = (frame.image, m.detection)
                seen.append((name, frame.seq))
        if not images:
            return
        with contextlib.suppress(Exception):
            holding = (await self.robot.state()).holding
            key = (tuple(seen), holding)
            if key == self._dice_looked_at:
                return
            self.dice_view.observe(images, self.clock.now(), holding=holding)
            self._dice_looked_at = key

    def _die_at_gripper(self, cameras: list[str], points: FloatArray) -> dict[str, Any]:
        """The die nearest the gripper, as stored with a target taught at a die: per
        camera its top-face centre, corners, vertical edge and top-face area (px).

        Nearest: the smallest sum over cameras of the image distance from the die's
        top-face centre to the marker's lowest dots' midpoint (the fingers hang below).

        Raises:
            ObjectNotFound: no die is seen in every camera.
        """
        best: tuple[float, Any] | None = None
        for die in self.dice_view.dice():
            if any(c not in die.views for c in cameras):
                continue
            d = 0.0
            for i, c in enumerate(cameras):
                low = points[i][np.argsort(points[i][:, 1])[2:]].mean(axis=0)
                d += float(np.linalg.norm(die.views[c].center - low))
            if best is None or d < best[0]:
                best = (d, die)
        if best is None:
            raise ObjectNotFound(
                "no die is seen in every camera: a target taught at a die needs the die's "
                "image from before the gripper came down on it",
                object="dice",
                cameras=cameras,
            )
        die = best[1]
        views = {}
        for c in cameras:
            v = die.views[c]
            if v.edge is None:
                raise ObjectNotFound(
                    f"{die.label}'s side is not in view in camera {c}: its image gives no "
                    "vertical edge",
                    object="dice",
                    cameras=[c],
                )
            views[c] = {
                "center": v.center.tolist(),
                "centroid": v.centroid.tolist(),
                "corners": v.corners.tolist(),
                "edge": v.edge.tolist(),
                "top_area_px": v.top_area_px,
            }
        return {"kind": "dice", "label": die.label, "color": die.color, "views": views}

    async def _teach(self, name: str, obj: str | None = None) -> TargetRecord:
        """Teach ``name`` from the current images; the caller owns the motion lock or knows
        the robot stands still."""
        cal = self.active_calibration()
        cameras = cal.cameras
        if obj not in (None, "dice"):
            raise ConfigError(f"unknown object {obj!r}; known: dice", key="object")
        rate = min(self.stills.rates_hz[c] for c in cameras)
        frames = teach_frame_count(self.config.calibration, cal.estimate.sigma, rate)
        # The frames the noise asks for, but an answer within TEACH_S_MAX (clients wait
        # 30 s): a loaded renderer delivers below its rate, and then fewer frames count.
        pts = await self.stills.collect(
            frames, cameras, at_least=TEACH_MIN_FRAMES, within_s=TEACH_S_MAX
        )
        mean = np.stack([np.mean(pts[n], axis=0) for n in cameras])
        shown = None if obj is None else self._die_at_gripper(cameras, mean)
        affine = control.affine_pose(cal.reference, mean)
        js = await self.robot.state()
        rec = TargetRecord(
            name=name,
            created_at=time.time(),
            calibration=cal.id,
            cameras=list(cameras),
            affine=[float(x) for x in affine],
            points=mean.tolist(),
            joints=[float(x) for x in js.q],
            object=shown,
        )
        await self.store.write(self.store.save_target, rec)
        self.events.publish("info", message=f"taught target {name}")
        return rec

    # --- move -------------------------------------------------------------------------------

    def start_move(
        self,
        *,
        target: str | None = None,
        affine: list[float] | None = None,
        relative: list[float] | None = None,
        duration_s: float = 3.0,
        profile: str = "min_jerk",
        via: Sequence[Via] = (),
    ) -> JobRecord:
        """Validate a servo move now, then run it as a job; returns the job.

        ``via``: poses the trajectory passes through on the way (taught targets or affine
        poses), each with an optional share of ``duration_s``.

        Raises (before any motion): ``NotCalibrated``, ``TargetUnknown`` (the goal or a
        via point), ``ConfigError`` for a malformed goal, ``UnstableGain`` for gains
        outside the stability bound.
        """
        cal = self.active_calibration()
        goal = self._goal(cal, target, affine, relative, via)
        try:
            trajectory.split_duration(duration_s, [v.share for v in via])
        except ConfigError as exc:
            raise RequestInvalid(exc.message, field="via") from None
        ctl = self._controller(cal.estimate, len(cal.cameras))
        if goal.check_reach:
            # Refuse at once when the marker's pose is known; the servo checks again.
            seen = [self.measurements.latest(c) for c in cal.cameras]
            pts = [m.points for m in seen if m is not None and m.points is not None]
            if len(pts) == len(cal.cameras):
                start = control.affine_pose(cal.reference, np.stack(pts))
                aim = (
                    compose_relative(start, goal.relative)
                    if goal.relative is not None
                    else goal.affine
                )
                assert aim is not None
                converge = self.config.control.converge_px
                check_reachable(cal.reference, cal.estimate, start, aim, converge)
                for v in goal.via:
                    if v.check_reach:
                        check_reachable(cal.reference, cal.estimate, start, v.affine, converge)
        request: dict[str, Any] = {
            "target": target,
            "affine": affine,
            "relative": relative,
            "duration_s": duration_s,
            "profile": profile,
        }
        if via:
            request["via"] = [v.model_dump(exclude_none=True) for v in via]

        async def body(job: _ActiveJob) -> ServoResult:
            return await self._servo_to(cal, goal, ctl, duration_s, profile, job.progress)

        return self._launch("move", request, Event.MOVE, body)

    async def move_now(
        self,
        *,
        target: str | None,
        affine: list[float] | None,
        relative: list[float] | None,
        duration_s: float,
        profile: str,
        progress: dict[str, Any],
        via: Sequence[Via] = (),
    ) -> ServoResult:
        """A servo move inside a running job (which holds the motion lock), through the
        ``via`` poses when given."""
        cal = self.active_calibration()
        goal = self._goal(cal, target, affine, relative, via)
        ctl = self._controller(cal.estimate, len(cal.cameras))
        return await self._servo_to(cal, goal, ctl, duration_s, profile, progress)

    async def servo_points_now(
        self,
        points: FloatArray,
        *,
        duration_s: float,
        profile: str,
        progress: dict[str, Any],
        settle_s: float | None = None,
    ) -> ServoResult:
        """A servo move inside a running job to a marker image (k, 4, 2) px given in the
        calibration's camera order: a goal built from the images (teach-by-showing at an
        object, eq. 3.8), like a taught target's, so no reach refusal beyond J's range.
        ``settle_s``: the move's own ``control.settle_s`` (a via point's), None the config's."""
        cal = self.active_calibration()
        pts = np.asarray(points, dtype=float)
        if pts.shape != (len(cal.cameras), 4, 2) or not np.isfinite(pts).all():
            raise ConfigError(
                f"a marker image goal needs ({len(cal.cameras)}, 4, 2) finite points",
                shape=list(pts.shape),
            )
        goal = Goal(control.affine_pose(cal.reference, pts), None, pts)
        ctl = self._controller(cal.estimate, len(cal.cameras))
        return await self._servo_to(cal, goal, ctl, duration_s, profile, progress, settle_s)

    async def _servo_to(
        self,
        cal: ActiveCalibration,
        goal: Goal,
        ctl: control.Controller,
        duration_s: float,
        profile: str,
        progress: dict[str, Any],
        settle_s: float | None = None,
    ) -> ServoResult:
        request = ServoRequest(
            cameras=cal.cameras,
            reference=cal.reference,
            estimate=cal.estimate,
            controller=ctl,
            goal=goal,
            start_points=await self.stills.fresh_points(cal.cameras),
            duration_s=duration_s,
            profile="ramp" if profile == "ramp" else "min_jerk",
            progress=progress,
            settle_s=settle_s,
        )
        loop = self._servo = self.servo_loop(request)
        result = await self._run_loop(loop)
        await self.look_for_dice()
        refined = loop.refined_estimate()
        if refined is not None:
            result.refined_calibration_id = await self._store_refined(cal, refined)
        return result

    async def _store_refined(
        self, cal: ActiveCalibration, refined: jacobian.JacobianEstimate
    ) -> str:
        """Store the J refined during a move as the active calibration, around the same
        reference image; returns its id."""
        rec = self.store.active_calibration()
        joints = rec.joints if rec is not None and rec.id == cal.id else []
        record = {"estimate": refined.to_dict(), "reference_points": cal.reference.tolist()}
        new = await self.store.write(self.store.save_calibration, cal.cameras, joints, record)
        self.events.publish(
            "info", message="stored the refined Jacobian", calibration_id=new.id, source=cal.id
        )
        return new.id

    def _goal(
        self,
        cal: ActiveCalibration,
        target: str | None,
        affine: list[float] | None,
        relative: list[float] | None,
        via: Sequence[Via] = (),
    ) -> Goal:
        given = [x for x in (target, affine, relative) if x is not None]
        if len(given) != 1:
            raise ConfigError("give exactly one of target, affine or relative")
        poses = tuple(self._via_pose(cal, v, i) for i, v in enumerate(via))
        if target is not None:
            return replace(self._taught(cal, target), via=poses)
        vec = self._affine_vector(cal, affine if affine is not None else relative, "goal")
        if relative is not None:
            return Goal(None, vec, None, check_reach=True, via=poses)
        return Goal(vec, None, control.pose_points(cal.reference, vec), True, poses)

    def _taught(self, cal: ActiveCalibration, name: str, what: str = "target") -> Goal:
        rec = self.store.get_target(name)
        if rec is None:
            raise TargetUnknown(f"there is no taught {what} named {name!r}", name=name)
        if rec.object is not None:
            raise TargetNeedsObject(
                f"{what} {name!r} was taught at a {rec.object['kind']}: it is a relation "
                "between the gripper and a die, not a pose; a job such as pick_place "
                "finds the die and moves there",
                name=name,
                object=rec.object["kind"],
            )
        self.camera_guard.require_target(rec)
        return taught_goal(rec, cal)

    def _affine_vector(
        self, cal: ActiveCalibration, raw: Sequence[float] | None, what: str
    ) -> FloatArray:
        k = len(cal.cameras)
        vec = np.asarray(raw, dtype=float)
        if vec.shape != (6 * k,) or not np.isfinite(vec).all():
            raise ConfigError(
                f"an affine {what} needs {6 * k} finite numbers (6 per camera, {k} cameras)"
            )
        return vec

    def _via_pose(self, cal: ActiveCalibration, via: Via, i: int) -> ViaPose:
        """Via point ``i`` as a pose of the active calibration."""
        if via.target is not None:
            taught = self._taught(cal, via.target, f"target (via point {i})")
            assert taught.affine is not None
            return ViaPose(taught.affine, via.share)
        return ViaPose(self._affine_vector(cal, via.affine, f"via point ({i})"), via.share, True)

    def _controller(
        self,
        est: jacobian.JacobianEstimate,
        k: int,
        rows: list[int] | None = None,
        p_scale: float = 1.0,
    ) -> control.Controller:
        """The controller for ``est`` over ``k`` cameras' gain matrix, its ``rows`` only
        when given (see :class:`~cell.runtime.servo_loop.ControllerFactory`); raises
        ``UnstableGain`` before any motion."""
        c = self.config.control
        g = c.gains.g or [1.0] * 6
        gmat = np.asarray(g * k if len(g) == 6 else g, dtype=float)
        if gmat.shape != (6 * k,):
            raise ConfigError(f"control.gains.g needs 6 or {6 * k} values, got {len(g)}")
        if rows is not None:
            gmat = gmat[rows]
        cfg = control.ControlConfig(
            h=1.0 / c.rate_hz,
            max_joint_speed=(math.radians(c.max_joint_speed_deg_s) * self._speed_factor(),) * 6,
            p=c.gains.p * p_scale,
            i=c.gains.i,
            d=c.gains.d,
            gain_matrix=tuple(float(x) for x in gmat),
            lookahead_s=c.lookahead_s,
            error=c.error,
            broyden=c.broyden,
        )
        return control.Controller(cfg, est)

    def _motion_context(self, clock: Clock) -> MotionContext:
        """The motion loop's context: this cell's robot, limits, halt and timing keys."""
        c, s = self.config.control, self.config.safety
        h = 1.0 / c.rate_hz
        following = None
        if s.following_error:
            following = FollowingBounds.derive(
                speed=self._joint_speed(),
                h=h,
                latency_s=s.following_latency_ms / 1e3,
                margin=math.radians(s.following_margin_deg),
                noise=math.radians(s.joint_noise_deg),
                stall_s=s.stall_s,
            )
        return MotionContext(
            robot=self.robot,
            clock=clock,
            limits=self.limits,
            halt=self.halt_latch,
            stats=self.stats,
            rate_hz=c.rate_hz,
            following=following,
            late_s=0.5 * h if s.late_tick_ms is None else s.late_tick_ms / 1e3,
            overrun_ticks=s.overrun_ticks,
            override=self.override,
        )

    def set_override(self, percent: int) -> int:
        """Set the speed override (%, 1..100); a running motion ramps to it within
        :data:`cell.core.override.RAMP_S`. Returns it; raises ``RequestInvalid`` outside."""
        return self.override.set(percent)

    def _joint_speed(self) -> FloatArray:
        """Every motion's joint speed limit (rad/s): the configured one, within the
        robot's."""
        speed = math.radians(self.config.control.max_joint_speed_deg_s) * self._speed_factor()
        out: FloatArray = np.minimum(np.full(6, speed), self.limits.max_speed)
        return out

    async def run_motion(self, controller: MotionController) -> None:
        """Run ``controller`` in the motion loop, in the real-time loop thread when there
        is one; the robot holds after it. The caller owns the motion lock."""
        try:
            if self._loop_thread is not None:
                await self._loop_thread.run(self.motion.run(controller))
            else:
                await self.motion.run(controller)
        finally:
            with contextlib.suppress(Exception):
                self._q_seen = (await self.robot.state()).q.copy()

    def servo_loop(self, request: ServoRequest) -> ServoLoop:
        """A servo loop for ``request`` on this cell's robot, measurements and clock."""
        # On its own thread the loop may block while it waits for a tick.
        clock = self._loop_clock if self._loop_thread is not None else self.clock
        ctx = ServoContext(
            robot=self.robot,
            measurements=self.measurements,
            clock=clock,
            limits=self.limits,
            halt=self.halt_latch,
            stats=self.stats,
            telemetry=self.telemetry,
            control=self.config.control,
            safety=self.config.safety,
            controller_for=self._controller,
            publish=self.events.publish,
            accuracy_px=self.config.calibration.accuracy_px,
            loop=self.motion,
        )
        return ServoLoop(ctx, request)

    async def _run_loop(self, loop: ServoLoop) -> ServoResult:
        """Run one servo move in the motion loop; the caller records what it returns or
        raises."""
        await self.run_motion(loop)
        return loop.result()

    # --- gripper ----------------------------------------------------------------------------

    async def grip(self, closed: bool) -> GripResult:
        """Close or open the gripper; a close that grasps nothing raises ``GraspFailed``.

        The grip holds the motion lock as a state of its own (``gripping``): no jog or job
        starts beside it, since the gripper's write and its wait can take seconds. A
        ``/stop`` meanwhile ends the wait (``Halted``) and leaves the gripper as it was
        commanded: a stop never opens it.
        """
        self._check_can_move()
        async with self._motion_lock:
            self._check_can_move(locked=True)
            self.machine.apply(Event.GRIP, "close the gripper" if closed else "open the gripper")
            try:
                gripping = asyncio.ensure_future(self.grip_now(closed))
                halted = asyncio.ensure_future(self._halt_signal.wait())
                try:
                    await asyncio.wait({gripping, halted}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    halted.cancel()
                if not gripping.done():
                    gripping.cancel()
                    with contextlib.suppress(BaseException):
                        await gripping
                    raise Halted(
                        f"the grip was halted ({self.halt_latch.reason}); the gripper was "
                        "left as commanded: a stop never opens it"
                    )
                return gripping.result()
            finally:
                self._done()

    async def grip_now(self, closed: bool) -> GripResult:
        """The gripper command itself (also a step of a running job). Whether the gripper
        holds a part is committed to the store before this returns, so before the lift
        that follows a grasp (closed on a part, or closed where the driver cannot tell)."""
        try:
            res = await self.robot.set_gripper(closed)
        except asyncio.CancelledError:
            if closed:
                # a halt cut the grasp short: the fingers may close on the part all the same
                self.store.submit(self.store.set_holding, True)
                self._need_recovery("a grasp was cut short: the gripper may hold a part")
            raise
        holding = res.closed and res.holding is not False
        if holding != self.store.cell_state().holding:
            try:
                await self.store.write(self.store.set_holding, holding)
            except StoreUnavailable:
                if holding:  # unrecorded: a restart would not know; this process does
                    self._need_recovery("a grasp could not be recorded in the store")
                raise
        if closed and res.holding is False:
            raise GraspFailed(f"the gripper closed on nothing: {res.reason}")
        return GripResult(res.closed, res.holding, res.reason)

    async def recover(self, release: bool) -> RecoverResult:
        """End a part recovery on the operator's word: ``release`` opens the gripper now
        (the part put down, or to be dropped where it is), else the part stays held (the
        store keeps ``holding``, and a job that grasps refuses until it is opened). The
        interrupted job is forgotten; the cell goes to idle.

        Raises:
            InvalidState: the cell is not in ``recovery_needed``.
            Busy: a jog is running, or a job still ends.
            LinkLost: the robot's link is down.
            StoreUnavailable: the outcome cannot be recorded (the cell stays in
                ``recovery_needed``; the gripper may have opened).
        """
        if self.state is not State.RECOVERY_NEEDED:
            later = " (reset it first: that leads to recovery_needed)"
            raise InvalidState(
                f"the cell is {self.state.value}, not recovery_needed: there is no part "
                "recovery to end" + (later if self.machine.recovery_pending else ""),
                state=self.state.value,
            )
        if not self.robot.link_up:
            raise LinkLost("the link to the robot controller is down; recover once it is back")
        if self._motion_lock.locked() or (self._job is not None and self._job.running):
            raise Busy("a jog or a job is still running; recover once it has ended")
        async with self._motion_lock:
            if release:
                await self.robot.set_gripper(False)
                await self.store.write(self.store.set_holding, False)
            await self.store.write(self.store.set_interrupted_job, None)
            kept = " (the part released)" if release else " (the gripper kept as it is)"
            self.machine.apply(Event.RECOVER, "recovered by the operator" + kept)
        js = await self.robot.state()
        return RecoverResult(self.state.value, self.store.cell_state().holding, js.gripper_closed)

    # --- steps ------------------------------------------------------------------------------

    def start_steps(self, steps: Sequence[Mapping[str, Any] | Step]) -> JobRecord:
        """Run a sequence of steps (calibrate, jog, teach, move, wait, grip, release) as one
        job.

        Raises, before any motion: ``Busy`` or ``Halted``; ``ConfigError`` for an empty
        sequence or a malformed step; what :func:`~cell.runtime.steps.check_ready` raises
        (``NotCalibrated``, ``TargetUnknown``, ``RequestInvalid``).
        """
        self._check_can_move()
        self._check_manual_jobs()
        typed = parse_steps(steps)
        check_ready(
            typed,
            known=lambda name: self.store.get_target(name) is not None,
            calibrated=self.store.active_calibration() is not None,
        )

        async def body(job: _ActiveJob) -> StepsResult:
            def on_step(i: int, of: int, kind: str) -> None:
                job.progress.update(step=i, of=of, kind=kind)
                self.events.publish(
                    "job", job_id=job.record.id, state="running", step=i, of=of, kind=kind
                )

            return await StepInterpreter(self, on_step).run(typed)

        request = {"steps": [st.model_dump(mode="json", exclude_none=True) for st in typed]}
        return self._launch("steps", request, Event.RUN_TASK, body)

    # --- tasks ------------------------------------------------------------------------------

    def start_task(
        self,
        name: str,
        request: dict[str, Any],
        body: Callable[[Callable[..., None]], Awaitable[Any]],
    ) -> JobRecord:
        """Run a named task's ``body(progress)`` as one job (event RUN_TASK).

        ``progress(step, **details)`` names the step the task works on now: the job's
        progress becomes ``{"step": step, **details}`` (JSON details), and each call
        publishes a ``job`` event. What ``body`` returns is stored as the job's result
        (``jsonable``: dataclasses and pydantic models alike). Raises ``Busy`` or
        ``Halted`` before the job starts; the caller validated ``request`` already.
        """

        async def run(job: _ActiveJob) -> Any:
            def progress(step: str, **details: Any) -> None:
                data = jsonable(details)
                job.progress.clear()
                job.progress.update(step=step, **data)
                self.events.publish(
                    "job", **{**data, "job_id": job.record.id, "state": "running", "step": step}
                )

            return await body(progress)

        self._check_manual_jobs()
        return self._launch(name, request, Event.RUN_TASK, run)

    async def wait_now(self, seconds: float) -> WaitResult:
        """Wait on the cell clock (s): a step of a running job."""
        await self.clock.sleep(seconds)
        return WaitResult(seconds)

    # --- helpers ----------------------------------------------------------------------------

    async def _joints(self) -> FloatArray:
        return (await self.robot.state()).q.copy()

    async def _move_joints(self, q: FloatArray, *, speed_factor: float = 1.0) -> None:
        """A point-to-point joint move (rad) through the motion loop, at the configured
        joint speed times ``speed_factor`` (0, 1]; returns once the arm rests at ``q``."""
        check_joint_target(self.limits, q, what="the joint target")
        q_now = (await self.robot.state()).q
        # every point-to-point move (jog, calibration, alignment): refused before it starts
        check_keep_out_path(self.limits.keep_out, q_now, q, "the point-to-point move")
        ctl = JointTrajectoryController(
            self.robot,
            q,
            self.limits,
            speed=self._joint_speed() * speed_factor,
            download=self.config.control.joint_moves == "driver",
            override=self.override,
        )
        try:
            await self.run_motion(ctl)
        except Halted:
            return  # the halt ended the move early, the robot holding: the caller reports it
        if self.telemetry.enabled:
            self.telemetry.joints(self.clock.now(), (await self.robot.state()).q)


def _recovery_reason(held: CellStateRecord) -> str | None:
    """Why a cell starting with this stored state needs a part recovery, or None."""
    if held.interrupted_job is not None:
        what = f"job {held.interrupted_job} was interrupted by a stop of the controller"
        return what + (" with a part in the gripper" if held.holding else "")
    if held.holding:
        return "the gripper held a part when the controller stopped"
    return None


def taught_goal(rec: TargetRecord, cal: ActiveCalibration) -> Goal:
    """The goal of a target taught by showing, in the active calibration.

    A target keeps what the cameras saw (the dots per camera, px), so it survives any
    re-calibration with the same cameras in place: its affine pose is taken against the
    calibration in use now, never against the reference image it was taught under (the
    stored ``affine`` is for the record). Cameras are matched by name.

    Raises:
        NotCalibrated: the calibration uses a camera the target has no image from.
        ConfigError: the stored image is not 4 finite dots per camera.
    """
    missing = [c for c in cal.cameras if c not in rec.cameras]
    if missing:
        raise NotCalibrated(
            f"target {rec.name!r} was taught with cameras {rec.cameras}, and has no image "
            f"from camera(s) {', '.join(missing)} that the calibration uses; teach it again",
            name=rec.name,
            cameras=missing,
        )
    seen = np.asarray(rec.points, dtype=float)
    if seen.shape != (len(rec.cameras), 4, 2) or not np.isfinite(seen).all():
        raise ConfigError(
            f"target {rec.name!r} holds no usable marker image ({list(seen.shape)} points); "
            "teach it again",
            name=rec.name,
        )
    points = np.stack([seen[rec.cameras.index(c)] for c in cal.cameras])
    return Goal(control.affine_pose(cal.reference, points), None, points)


def _virtual_capture(
    cam: Camera, stage: TrackerStage, vclock: VirtualClock
) -> Callable[[float], None]:
    failing: list[str] = []  # the error being reported, logged once (not every period)

    def capture(t: float) -> None:
        try:
            frame = cam.capture()
        except Exception as exc:  # a lost camera shows up as a stale measurement
            if failing != [str(exc)]:
                log.exception("camera %s failed", cam.name)
                failing[:] = [str(exc)]
            return
        failing.clear()
        arrival = frame.t_arrival
        if arrival is not None and arrival > t:
            # a camera with a delivery delay (delay_ms): the frame reaches the host later
            vclock.call_at(arrival, functools.partial(_deliver, stage, frame))
        else:
            stage.process(frame, arrival)

    return capture


def _virtual_prepare(cam: Camera) -> Callable[[float], None]:
    """The camera's ``prepare`` ahead of a capture due with others (it may render them side
    by side); a failure shows up in the capture that follows."""

    def prepare(t: float) -> None:
        del t
        with contextlib.suppress(Exception):
            cam.prepare()

    return prepare


def _deliver(stage: TrackerStage, frame: Frame, t_arrival: float) -> None:
    """A delayed frame reaches the host at ``t_arrival`` (s, virtual time): track it."""
    stage.process(frame, t_arrival)
