"""The asyncio runtime: the coordinator that owns the robot, the cameras and the control loop.

It is the only thing that talks to drivers. The API (and the CLI) call its public coroutines
and read its state; they never touch a driver. One motion job runs at a time.

::

    cameras ─▶ pipeline (capture thread, tracker, filter) ─▶ MeasurementStore
                                                                   │
    job executor ─▶ calibrate / jog / teach / move ─▶ servo loop ◀─┘ (fixed rate h)
                                                        │  control.step (pure)
                                                        ▼  safety.limit_command
                                                    robot.stream(q)

On virtual time (the simulated cell) the clock steps the simulation in lockstep with the
loop; on wall time it sleeps against absolute deadlines. The same code runs on both.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from cell.config import CellConfig
from cell.core import control, jacobian, lie, trajectory
from cell.core.errors import (
    Busy,
    CellError,
    ConfigError,
    DriverUnavailable,
    GraspFailed,
    Halted,
    JacobianIllConditioned,
    LimitViolation,
    MarkerNotVisible,
    NotCalibrated,
    TargetUnknown,
    TargetUnreachable,
)
from cell.core.safety import (
    DivergenceWatchdog,
    HaltLatch,
    OverrunWatchdog,
    SafetyLimits,
    check_joint_target,
    limit_command,
    stale_cameras,
)
from cell.core.states import Event, State, StateMachine, Transition
from cell.core.types import FloatArray, Frame
from cell.runtime.clock import Clock, DedicatedWallClock, VirtualClock, WallClock
from cell.runtime.events import CellEvent, EventBus
from cell.runtime.loopstats import LoopStats
from cell.runtime.pipeline import (
    CameraWorker,
    Measurement,
    MeasurementStore,
    TickAlignedTrigger,
    TrackerStage,
)
from cell.runtime.rtthread import LoopThread, tune_interpreter, untune_interpreter
from cell.runtime.store import JobRecord, Store, TargetRecord
from cell.runtime.telemetry import Telemetry, TelemetrySettings
from drivers.base import Camera, RobotDriver

log = logging.getLogger(__name__)


_GIL_SWITCH_S = 0.0001  # wall time: the longest a thread waits for the GIL (s)
_REACH_FRACTION = 0.05  # of a move's length, allowed outside J's range (curvature)


class MoveFault(CellError):
    """A fault raised inside the servo loop; the robot has been told to hold."""

    code = "FAULT"


class StaleMeasurement(MoveFault):
    code = "MARKER_NOT_VISIBLE"


class Diverged(MoveFault):
    code = "DIVERGED"


class Overrun(MoveFault):
    code = "OVERRUN"


class MoveTimeout(MoveFault):
    code = "MOVE_TIMEOUT"


@dataclass
class ServoResult:
    """How a servo move ended.

    Attributes:
        residual_px: RMS over all dots of all cameras in use of each dot's displacement
            from its target, the displacement averaged over the settle window (px).
        ticks: control ticks run.
        duration_s: cell time from start to arrival (s).
        cameras: cameras used at the end (fewer than configured after degradation).
    """

    residual_px: float
    ticks: int
    duration_s: float
    cameras: list[str]

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON data."""
        return {
            "residual_px": self.residual_px,
            "ticks": self.ticks,
            "duration_s": self.duration_s,
            "cameras": self.cameras,
        }


@dataclass
class _ActiveJob:
    record: JobRecord
    task: asyncio.Task[None]
    progress: dict[str, Any] = field(default_factory=dict)


class CellRuntime:
    """The running cell controller.

    Build it with :meth:`from_config` (the simulated cell) or with explicit drivers, then
    ``await start()``; ``await close()`` stops it and leaves the robot holding.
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
        sim: Any | None = None,
    ) -> None:
        self.config = config
        self.robot = robot
        self.cameras = cameras
        self.clock = clock
        self.store = store
        self.sim = sim
        self.events = EventBus(listener=self._event_to_telemetry)
        rr_cfg = config.telemetry.rerun
        self.telemetry = Telemetry(
            TelemetrySettings(rr_cfg.mode, rr_cfg.save, rr_cfg.url, rr_cfg.image_every)
        )
        self._target_px: dict[str, FloatArray] = {}
        self.machine = StateMachine(on_transition=self._on_transition)
        self.halt_latch = HaltLatch()
        self.faults: list[dict[str, Any]] = []
        self.measurements = MeasurementStore(list(cameras))
        self.stats = LoopStats(1.0 / config.control.rate_hz)
        self.stages = {
            name: TrackerStage(
                name, detectors[name], self.measurements, clock.now, observer=self._observe
            )
            for name in cameras
        }
        self._workers: list[CameraWorker] = []
        self._job: _ActiveJob | None = None
        self._motion_lock = asyncio.Lock()
        self._q_cmd: FloatArray | None = None
        lo, hi = robot.joint_limits
        self.limits = SafetyLimits(
            lower=np.asarray(lo, dtype=float),
            upper=np.asarray(hi, dtype=float),
            margin=math.radians(config.safety.joint_margin_deg),
            max_speed=np.asarray(robot.max_joint_speed, dtype=float),
            max_accel=np.full(6, math.radians(config.safety.max_accel_deg_s2)),
        )
        self._started = False
        self._tuned = False  # tune_interpreter() was called (wall time)
        self._loop_thread: LoopThread | None = None
        self._loop_clock: Clock = clock
        self.loop_priority = "main event loop"

    # --- construction -----------------------------------------------------------------------

    @classmethod
    def from_config(cls, config: CellConfig, *, store: Store | None = None) -> CellRuntime:
        """Build the runtime for ``config``: its devices come from :func:`build_cell`."""
        from cell.runtime.build import build_cell

        parts = build_cell(config)
        return cls(
            config,
            robot=parts.robot,
            cameras=parts.cameras,
            clock=parts.clock,
            store=store or Store(config.store.path),
            detectors=parts.detectors,
            sim=parts.sim,
        )

    async def start(self) -> None:
        """Connect the robot, start the cameras, and fail jobs a crash left behind."""
        interrupted = self.store.fail_interrupted_jobs()
        for job_id in interrupted:
            self.events.publish("job", job_id=job_id, state="failed", reason="interrupted")
        self.telemetry.start()
        await self.robot.connect()
        self._q_cmd = (await self.robot.state()).q.copy()
        if self.config.control.realtime_priority and isinstance(self.clock, WallClock):
            self._loop_clock = DedicatedWallClock(self.clock.origin)
            self._loop_thread = LoopThread()
            self.loop_priority = self._loop_thread.start()
            self.events.publish("info", message=f"control loop thread: {self.loop_priority}")
        if isinstance(self.clock, VirtualClock):
            vclock = self.clock
            for name, cam in self.cameras.items():
                stage = self.stages[name]
                vclock.add_periodic(1.0 / cam.rate_hz, _virtual_capture(cam, stage))
            # One frame from every camera, so the status shows the marker at once.
            await vclock.sleep(1e-6)
        else:
            h = 1.0 / self.config.control.rate_hz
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
                    capture_at=cam.capture_at if trigger is not None else None,
                )
                worker.start()
                self._workers.append(worker)
        if not self.clock.virtual:
            tune_interpreter(_GIL_SWITCH_S)
            self._tuned = True
        self._started = True
        self.events.publish("info", message="cell controller started")

    async def close(self) -> None:
        """Cancel any job, hold the robot, stop the cameras and close the store."""
        if self._job is not None and not self._job.task.done():
            self._job.task.cancel()
            with contextlib.suppress(BaseException):
                await self._job.task
        with contextlib.suppress(Exception):
            await self.robot.stop()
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
        if self.sim is not None:
            self.sim.close()
        self.telemetry.close()
        self.store.close()

    # --- telemetry --------------------------------------------------------------------------

    def _observe(self, frame: Frame, m: Measurement) -> None:
        self.telemetry.frame(
            frame.camera,
            frame.seq,
            frame.t_capture,
            frame.image,
            m.raw,
            self._target_px.get(frame.camera),
        )

    def _event_to_telemetry(self, ev: CellEvent) -> None:
        level = "WARN" if ev.type == "fault" else "INFO"
        self.telemetry.event(f"{ev.type}: {ev.data}", level)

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
        entry = {"code": err.code, "message": err.message, "t": time.time()}
        self.faults.append(entry)
        del self.faults[:-50]
        self.events.publish("fault", **entry)
        if self.machine.allowed(Event.FAULT):
            self.machine.apply(Event.FAULT, err.message)

    async def status(self) -> dict[str, Any]:
        """State, joints, per-camera marker visibility and age, loop stats, job, faults."""
        js = await self.robot.state()
        now = self.clock.now()
        cams: dict[str, Any] = {}
        for name in self.cameras:
            m = self.measurements.latest(name)
            seen = self.measurements.last_seen(name)
            stage = self.stages[name]
            cams[name] = {
                "marker_visible": m is not None and m.points is not None,
                "age_ms": None if seen is None else max(0.0, (now - seen.t_capture) * 1e3),
                "frames": stage.processed,
                "tracker_errors": stage.errors,
                "dropped_frames": 0,
            }
        for w in self._workers:
            cams[w.camera]["dropped_frames"] = w.mailbox.dropped
        cal = self.store.active_calibration()
        job = None
        if self._job is not None and not self._job.task.done():
            job = {
                "id": self._job.record.id,
                "kind": self._job.record.kind,
                "progress": self._job.progress,
            }
        return {
            "state": self.state.value,
            "halted": self.halt_latch.is_set,
            "halt_reason": self.halt_latch.reason,
            "time_s": now,
            "virtual_time": isinstance(self.clock, VirtualClock),
            "joints_deg": [math.degrees(x) for x in js.q],
            "gripper_closed": js.gripper_closed,
            "holding": js.holding,
            "cameras": cams,
            "loop": {**self.stats.report(), "thread": self.loop_priority},
            "job": job,
            "calibration_id": None if cal is None else cal.id,
            "faults": list(self.faults[-10:]),
        }

    # --- operator commands ------------------------------------------------------------------

    async def halt(self, reason: str = "stop requested by the operator") -> None:
        """Halt now: latch the halt, cancel the motion job and tell the robot to stop."""
        self.halt_latch.set(reason)
        if self.machine.allowed(Event.HALT) and self.state is not State.HALTED:
            self.machine.apply(Event.HALT, reason)
        await self.robot.stop()
        if self._job is not None and not self._job.task.done():
            self._job.task.cancel()

    async def reset(self) -> None:
        """Clear the halt latch and the faults; the cell returns to idle."""
        if self._job is not None and not self._job.task.done():
            raise Busy("a job is still running; cancel it before resetting")
        self.halt_latch.reset()
        self.faults.clear()
        if self.state is not State.IDLE:
            self.machine.apply(Event.RESET, "reset by the operator")
        self._q_cmd = (await self.robot.state()).q.copy()

    def _check_can_move(self) -> None:
        if self.halt_latch.is_set:
            raise Halted(f"the cell is halted ({self.halt_latch.reason}); reset it first")
        if self.state is State.FAULT:
            last = self.faults[-1]["message"] if self.faults else "a fault"
            raise Halted(f"the cell has a fault ({last}); reset it first")
        if self._motion_lock.locked() or (self._job is not None and not self._job.task.done()):
            raise Busy("another motion job is running; wait for it or cancel it")

    # --- jobs -------------------------------------------------------------------------------

    def _launch(
        self,
        kind: str,
        request: dict[str, Any],
        event: Event,
        body: Callable[[_ActiveJob], Awaitable[dict[str, Any]]],
    ) -> JobRecord:
        self._check_can_move()
        record = self.store.create_job(kind, request)
        holder: dict[str, _ActiveJob] = {}

        async def run() -> None:
            active = holder["job"]
            async with self._motion_lock:
                try:
                    self.machine.apply(event, f"{kind} job {record.id}")
                    self.store.update_job(record.id, "running")
                    self.events.publish("job", job_id=record.id, kind=kind, state="running")
                    result = await body(active)
                except asyncio.CancelledError:
                    await self._hold()
                    reason = self.halt_latch.reason or "cancelled by the operator"
                    self.store.update_job(
                        record.id,
                        "cancelled",
                        error={"code": "CANCELLED", "message": reason, "details": {}},
                    )
                    self.events.publish("job", job_id=record.id, state="cancelled")
                    self._done()
                    return
                except CellError as err:
                    await self._hold()
                    self.store.update_job(
                        record.id,
                        "failed",
                        error={
                            "code": err.code,
                            "message": err.message,
                            "details": _jsonable(err.details),
                        },
                    )
                    self.events.publish(
                        "job",
                        job_id=record.id,
                        state="failed",
                        code=err.code,
                        message=err.message,
                    )
                    if isinstance(err, MoveFault | DriverUnavailable):
                        self._fault(err)
                    else:
                        self._done()
                    return
                except Exception as exc:  # a bug: fail the job loudly, hold the robot
                    log.exception("job %s crashed", record.id)
                    await self._hold()
                    self.store.update_job(
                        record.id,
                        "failed",
                        error={
                            "code": "INTERNAL",
                            "message": f"internal error: {exc}",
                            "details": {},
                        },
                    )
                    self._fault(CellError(f"internal error in {kind} job: {exc}"))
                    return
                self.store.update_job(record.id, "succeeded", result=_jsonable(result))
                self.events.publish("job", job_id=record.id, state="succeeded")
                self._done()

        task = asyncio.get_running_loop().create_task(run(), name=f"job-{record.id}")
        holder["job"] = self._job = _ActiveJob(record, task)
        return record

    def _done(self) -> None:
        if self.machine.allowed(Event.DONE):
            self.machine.apply(Event.DONE, "job finished")

    async def _hold(self) -> None:
        with contextlib.suppress(Exception):
            await self.robot.stop()
        with contextlib.suppress(Exception):
            self._q_cmd = (await self.robot.state()).q.copy()

    async def wait_job(self, job_id: str) -> JobRecord:
        """Wait until job ``job_id`` has ended and return its record."""
        if self._job is not None and self._job.record.id == job_id:
            with contextlib.suppress(BaseException):
                await asyncio.shield(self._job.task)
        job = self.store.get_job(job_id)
        if job is None:
            raise KeyError(job_id)
        return job

    async def cancel_job(self, job_id: str) -> JobRecord:
        """Stop the job's motion and cancel it; a finished job is returned as it is."""
        job = self.store.get_job(job_id)
        if job is None:
            raise KeyError(job_id)
        if self._job is not None and self._job.record.id == job_id and not self._job.task.done():
            self._job.task.cancel()
            return await self.wait_job(job_id)
        return job

    # --- calibrate --------------------------------------------------------------------------

    def start_calibration(self) -> JobRecord:
        """Start the test movements that estimate the Jacobian; returns the job."""
        return self._launch("calibrate", {}, Event.CALIBRATE, self._calibrate_job)

    async def _calibrate_job(self, job: _ActiveJob) -> dict[str, Any]:
        return await self._calibrate(job.progress)

    async def _calibrate(self, progress: dict[str, Any]) -> dict[str, Any]:
        cfg = self.config.calibration
        q0 = (await self.robot.state()).q.copy()
        steps = cfg.step_deg if isinstance(cfg.step_deg, list) else [cfg.step_deg] * 6
        plan = jacobian.CalibrationPlan(
            steps_deg=tuple(float(x) for x in steps),
            central=cfg.mode == "central",
            frames=cfg.frames,
            start_frames=max(cfg.frames, 10),
        )
        stops = plan.stops(q0, self.limits.safe_lower, self.limits.safe_upper)
        names = list(self.cameras)
        meter: control.AffinePoseMeter | None = None
        samples: list[FloatArray] = []
        reached: list[FloatArray] = []
        for i, stop in enumerate(stops):
            progress.update(stop=i + 1, of=len(stops))
            if i > 0:
                await self._move_joints(stop.q)
            pts = await self._collect(stop.frames, names)
            frames = [np.stack([pts[n][f] for n in names]) for f in range(stop.frames)]
            if meter is None:
                # The first stop is the start pose: its mean image is the reference image.
                reference = np.mean(frames, axis=0)
                meter = control.AffinePoseMeter(reference)
            samples.append(np.stack([meter(f) for f in frames]))
            reached.append((await self.robot.state()).q.copy())
        assert meter is not None
        estimate = jacobian.estimate_from_stops(
            stops, samples, reached, sigma_floor=_sigma_floor(meter.reference, cfg.accuracy_px)
        )
        diag = estimate.diagnostics
        cond = float(diag.condition_number)
        if not math.isfinite(cond) or cond > cfg.max_condition or diag.rank < 6:
            raise JacobianIllConditioned(
                f"the Jacobian is ill-conditioned (condition number {cond:.3g}, rank "
                f"{diag.rank}); place the cameras so they see the marker from more "
                "different directions",
                condition_number=cond if math.isfinite(cond) else None,
                rank=diag.rank,
                warnings=[w.to_dict() for w in diag.warnings],
            )
        record = {"estimate": estimate.to_dict(), "reference_points": meter.reference.tolist()}
        rec = self.store.save_calibration(names, q0.tolist(), record)
        self.telemetry.singular_values(diag.singular_values)
        self.events.publish("info", message="calibrated", calibration_id=rec.id)
        return {
            "calibration_id": rec.id,
            "condition_number": cond,
            "singular_values": diag.singular_values.tolist(),
            "warnings": [w.to_dict() for w in diag.warnings],
        }

    def calibration_info(self) -> dict[str, Any]:
        """The active calibration: Jacobian, singular values, condition number, weak modes."""
        rec = self.store.active_calibration()
        if rec is None:
            raise NotCalibrated("the cell is not calibrated yet; run a calibration first")
        est = jacobian.JacobianEstimate.from_dict(rec.estimate["estimate"])
        d = est.diagnostics.to_dict()
        return {
            "id": rec.id,
            "created_at": rec.created_at,
            "cameras": rec.cameras,
            "joints_deg": [math.degrees(x) for x in rec.joints],
            "jacobian": est.jacobian.tolist(),
            "sigma": est.sigma.tolist(),
            "singular_values": d["singular_values"],
            "condition_number": d["condition_number"],
            "rank": d["rank"],
            "weak_modes": d["weak_modes"],
            "warnings": d["warnings"],
            "diagnostics": d,
        }

    def _active_calibration(self) -> tuple[list[str], FloatArray, jacobian.JacobianEstimate]:
        rec = self.store.active_calibration()
        if rec is None:
            raise NotCalibrated("the cell is not calibrated yet; run a calibration first")
        missing = [c for c in rec.cameras if c not in self.cameras]
        if missing:
            raise NotCalibrated(
                f"the active calibration uses cameras {missing} that this cell does not have; "
                "calibrate again"
            )
        ref = np.asarray(rec.estimate["reference_points"], dtype=float)
        return rec.cameras, ref, jacobian.JacobianEstimate.from_dict(rec.estimate["estimate"])

    # --- jog and teach ----------------------------------------------------------------------

    async def jog(
        self, joints_deg: list[float] | None = None, delta_deg: list[float] | None = None
    ) -> dict[str, Any]:
        """Point-to-point joint move for teaching: absolute ``joints_deg`` or ``delta_deg``.

        Refused before any motion when the target is beyond the limits.
        """
        if (joints_deg is None) == (delta_deg is None):
            raise ConfigError("give exactly one of joints_deg or delta_deg")
        self._check_can_move()
        q_now = (await self.robot.state()).q
        given = joints_deg if joints_deg is not None else delta_deg
        vals = np.radians(np.asarray(given, dtype=float))
        q = vals if joints_deg is not None else q_now + vals
        check_joint_target(self.limits, q, what="the jog target")
        async with self._motion_lock:
            await self._move_joints(q)
            await self._settle()
        js = await self.robot.state()
        return {"joints_deg": [math.degrees(x) for x in js.q]}

    async def teach(self, name: str) -> TargetRecord:
        """Store the current marker image, per camera, as the named affine target."""
        self._active_calibration()
        if self._motion_lock.locked():
            raise Busy("cannot teach while the robot is moving")
        return await self._teach_now(name)

    async def _teach_now(self, name: str) -> TargetRecord:
        """Teach ``name`` from the current images; the caller owns the motion lock or knows
        the robot stands still."""
        cameras, ref, _ = self._active_calibration()
        pts = await self._collect(self.config.calibration.teach_frames, cameras)
        mean = np.stack([np.mean(pts[n], axis=0) for n in cameras])
        affine = control.affine_pose(ref, mean)
        cal = self.store.active_calibration()
        js = await self.robot.state()
        rec = TargetRecord(
            name=name,
            created_at=time.time(),
            calibration=None if cal is None else cal.id,
            cameras=list(cameras),
            affine=[float(x) for x in affine],
            points=mean.tolist(),
            joints=[float(x) for x in js.q],
        )
        self.store.save_target(rec)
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
    ) -> JobRecord:
        """Validate a servo move now, then run it as a job; returns the job.

        Raises (before any motion): ``NotCalibrated``, ``TargetUnknown``, ``ConfigError``
        for a malformed goal, ``UnstableGain`` for gains outside the stability bound.
        """
        cameras, ref, est = self._active_calibration()
        goal = self._goal(cameras, ref, target, affine, relative)
        ctl = self._controller(est, len(cameras))
        if goal.check_reach:
            # Refuse at once when the marker's pose is known; the servo checks again.
            seen = [self.measurements.latest(c) for c in cameras]
            pts = [m.points for m in seen if m is not None and m.points is not None]
            if len(pts) == len(cameras):
                start = control.affine_pose(ref, np.stack(pts))
                aim = (
                    _compose_relative(start, goal.relative)
                    if goal.relative is not None
                    else goal.affine
                )
                assert aim is not None
                self._check_reachable(ref, est, start, aim)
        request = {
            "target": target,
            "affine": affine,
            "relative": relative,
            "duration_s": duration_s,
            "profile": profile,
        }

        async def body(job: _ActiveJob) -> dict[str, Any]:
            res = await self._run_servo(
                cameras, ref, est, ctl, goal, duration_s, profile, job.progress
            )
            return res.as_dict()

        return self._launch("move", request, Event.MOVE, body)

    def _check_reachable(
        self, ref: FloatArray, est: jacobian.JacobianEstimate, start: FloatArray, goal: FloatArray
    ) -> None:
        """Refuse an affine goal that no joint motion reaches, before the robot moves.

        The first-order part of the goal outside J's range is what the servo would be left
        with; beyond ``converge_px`` it could never settle. The 5 % allowance is for J's
        curvature: goals taught by showing read up to 3.4 % on a 69 px move.
        """
        off_px, move_px = control.unreachable_part(ref, start, goal, est.jacobian, est.pinv)
        limit = max(self.config.control.converge_px, _REACH_FRACTION * move_px)
        if off_px > limit:
            raise TargetUnreachable(
                f"the goal is not a motion the marker can make: {off_px:.2f} px of the "
                f"{move_px:.2f} px move is outside what any joint motion produces (limit "
                f"{limit:.2f} px). Several cameras' goals must agree (the same image shift "
                "in two cameras is rarely a rigid motion); teach the pose by showing instead",
                unreachable_px=off_px,
                move_px=move_px,
                limit_px=limit,
            )

    def _goal(
        self,
        cameras: list[str],
        ref: FloatArray,
        target: str | None,
        affine: list[float] | None,
        relative: list[float] | None,
    ) -> _Goal:
        given = [x for x in (target, affine, relative) if x is not None]
        if len(given) != 1:
            raise ConfigError("give exactly one of target, affine or relative")
        k = len(cameras)
        if target is not None:
            rec = self.store.get_target(target)
            if rec is None:
                raise TargetUnknown(f"there is no taught target named {target!r}", name=target)
            if rec.cameras != cameras:
                raise NotCalibrated(
                    f"target {target!r} was taught with cameras {rec.cameras}, but the "
                    f"calibration uses {cameras}; teach it again"
                )
            return _Goal(np.asarray(rec.affine, float), None, np.asarray(rec.points, float))
        vec = np.asarray(affine if affine is not None else relative, dtype=float)
        if vec.shape != (6 * k,) or not np.isfinite(vec).all():
            raise ConfigError(
                f"an affine goal needs {6 * k} finite numbers (6 per camera, {k} cameras)"
            )
        if relative is not None:
            return _Goal(None, vec, None, check_reach=True)
        return _Goal(vec, None, _points_of(ref, vec), check_reach=True)

    def _controller(
        self,
        est: jacobian.JacobianEstimate,
        k: int,
        rows: list[int] | None = None,
        p_scale: float = 1.0,
    ) -> control.Controller:
        """The controller for ``est``; raises ``UnstableGain`` before any motion."""
        c = self.config.control
        g = c.gains.g or [1.0] * 6
        gmat = np.asarray(g * k if len(g) == 6 else g, dtype=float)
        if gmat.shape != (6 * k,):
            raise ConfigError(f"control.gains.g needs 6 or {6 * k} values, got {len(g)}")
        if rows is not None:
            gmat = gmat[rows]
        cfg = control.ControlConfig(
            h=1.0 / c.rate_hz,
            max_joint_speed=(math.radians(c.max_joint_speed_deg_s),) * 6,
            p=c.gains.p * p_scale,
            i=c.gains.i,
            d=c.gains.d,
            gain_matrix=tuple(float(x) for x in gmat),
            lookahead_s=c.lookahead_s,
            error=c.error,
            broyden=c.broyden,
        )
        return control.Controller(cfg, est)

    async def _run_servo(self, *args: Any) -> ServoResult:
        """Run the servo loop, in the real-time loop thread when there is one."""
        if self._loop_thread is not None:
            return await self._loop_thread.run(self._servo(*args))
        return await self._servo(*args)

    async def _servo(
        self,
        cameras: list[str],
        ref: FloatArray,
        est: jacobian.JacobianEstimate,
        ctl: control.Controller,
        goal: _Goal,
        duration_s: float,
        profile: str,
        progress: dict[str, Any],
    ) -> ServoResult:
        """Servo the marker image along a geodesic to ``goal`` and hold until it settles.

        Every tick: latest measurements (stale → hold and fault, or degrade), affine pose,
        one pure controller step, safety limiting, one streamed set-point. Raises a
        ``MoveFault`` (robot holding) on a stale camera, divergence, overrun or timeout.
        """
        c = self.config.control
        h = 1.0 / c.rate_hz
        active = list(range(len(cameras)))
        meter = control.AffinePoseMeter(ref)
        now_pts = await self._fresh_points(cameras)
        start = meter(now_pts)
        if goal.relative is not None:
            goal_vec = _compose_relative(start, goal.relative)
            goal = _Goal(goal_vec, None, _points_of(ref, goal_vec), goal.check_reach)
        assert goal.affine is not None and goal.points is not None
        if goal.check_reach:
            self._check_reachable(ref, est, start, goal.affine)
        prof: Literal["ramp", "min_jerk"] = "ramp" if profile == "ramp" else "min_jerk"
        traj = trajectory.AffineTrajectory.line(start, goal.affine, duration_s, profile=prof)
        goal_pts = goal.points
        self._target_px = {name: goal_pts[i] for i, name in enumerate(cameras)}
        last_tick: float | None = None
        q_cmd = (await self.robot.state()).q.copy()
        v_prev = np.zeros(6)
        state = ctl.initial_state()
        fine = self._controller(ctl.estimate, len(cameras), None, c.settle_gain)
        dog = DivergenceWatchdog(
            grow_ticks=self.config.safety.divergence_ticks,
            factor=self.config.safety.divergence_factor,
            floor=5.0,
        )
        overrun = OverrunWatchdog(self.config.safety.overrun_ticks)
        stale_s = c.stale_ms / 1e3
        last_seq = {name: -1 for name in cameras}
        # On its own thread the loop may block while it waits for a tick.
        clock = self._loop_clock if self._loop_thread is not None else self.clock
        t0 = clock.now()
        if not clock.virtual:
            # Ticks on the grid k·h of the cell clock, the grid triggered cameras aim at.
            t0 = math.ceil(t0 / h) * h
        deadline = t0
        settle_ticks = max(1, round(c.settle_s / h))
        window: collections.deque[FloatArray] = collections.deque(maxlen=settle_ticks)
        ticks = 0
        residual = math.inf
        self.stats.restart()
        while True:
            deadline += h
            await clock.sleep_until(deadline)
            tick_start = clock.now()
            self.stats.tick(tick_start, deadline)
            if self.halt_latch.is_set:
                raise Halted(f"halted: {self.halt_latch.reason}")
            w0 = time.perf_counter()
            # The newest accepted measurement per camera; its age decides staleness.
            ms = {cameras[i]: self.measurements.last_seen(cameras[i]) for i in active}
            ages = {name: None if m is None else tick_start - m.t_capture for name, m in ms.items()}
            bad = stale_cameras(ages, stale_s)
            if bad:
                keep = [i for i in active if cameras[i] not in bad]
                rows = [6 * i + r for i in keep for r in range(6)]
                sub = _restrict(est, rows) if keep else None
                if c.degrade and sub is not None and sub.diagnostics.rank == 6:
                    active = keep
                    ctl = self._controller(sub, len(keep), rows)
                    fine = self._controller(sub, len(keep), rows, c.settle_gain)
                    state = ctl.initial_state()
                    meter = control.AffinePoseMeter(ref[active])
                    self.events.publish(
                        "fault",
                        code="CAMERA_DROPPED",
                        message=f"camera(s) {', '.join(bad)} lost; continuing without them",
                    )
                    continue
                await self._hold()
                lost = [n for n in bad if _marker_lost(self.measurements.latest(n))]
                raise StaleMeasurement(
                    (
                        f"the marker is lost in camera(s) {', '.join(lost)}"
                        if lost
                        else f"no fresh marker measurement from camera(s) {', '.join(bad)} "
                        f"within {c.stale_ms:g} ms"
                    )
                    + "; the robot is holding",
                    cameras=bad,
                )
            pts = np.stack([_points(ms[cameras[i]]) for i in active])
            measured = meter(pts)
            t = tick_start - t0
            ref_now = _rows(traj.sample(t), active)
            ref_next = _rows(traj.sample(ctl.feed_forward_time(t)), active)
            w1 = time.perf_counter()
            # After the trajectory, a lower gain averages the dots' pixel noise over more
            # frames while the marker settles on its target.
            law = ctl if t < traj.duration else fine
            dq, state, _info = law.step(state, measured, ref_now, ref_next)
            w2 = time.perf_counter()
            try:
                cmd = limit_command(self.limits, q_cmd, q_cmd + dq, v_prev, h)
            except LimitViolation:
                await self._hold()
                raise
            await self.robot.stream(cmd.q)
            t_cmd = clock.now()
            q_cmd, v_prev = cmd.q, cmd.velocity
            self._q_cmd = q_cmd
            w3 = time.perf_counter()
            for name, m in ms.items():
                if m is not None and m.seq != last_seq[name]:
                    last_seq[name] = m.seq
                    self.stats.stage("capture_to_command", t_cmd - m.t_capture)
                    # where that latency goes: camera (exposure to host), tracker, loop
                    t_rx = m.t_capture if m.t_received is None else m.t_received
                    self.stats.stage("frame_delivery", t_rx - m.t_capture)
                    self.stats.stage("tracking", m.t_done - t_rx)
                    self.stats.stage("measurement_wait", t_cmd - m.t_done)
                    # the same latency counted from the frame's arrival, as a camera that
                    # stamps frames on arrival (OpenCV capture) would report it
                    self.stats.stage("arrival_to_command", t_cmd - t_rx)
            ticks += 1
            sub_goal = goal_pts[active]
            residual = control.rms_px(pts - sub_goal)
            tracking = control.rms_px(pts - _points_of(ref[active], ref_now))
            reason = dog.update(tracking)
            if reason is not None:
                await self._hold()
                raise Diverged(f"the move diverged: {reason}; the robot is holding")
            self.stats.stage("measure", w1 - w0)
            self.stats.stage("control", w2 - w1)
            self.stats.stage("command", w3 - w2)
            if not self.clock.virtual and time.perf_counter() - w0 > h:
                self.stats.overrun()
                why = overrun.update(True)
                if why is not None:
                    await self._hold()
                    raise Overrun(why)
            else:
                overrun.update(False)
            progress.update(t=t, residual_px=residual, tracking_px=tracking, ticks=ticks)
            if self.telemetry.enabled:
                period = None if last_tick is None else (tick_start - last_tick) * 1e3
                self.telemetry.tick(
                    self.stats.ticks,
                    tick_start,
                    [cameras[i] for i in active],
                    measured,
                    ref_now,
                    q_cmd,
                    tracking,
                    period,
                )
            last_tick = tick_start
            if t >= traj.duration:
                # Arrival: the residual averaged over the last settle_s is below the bound
                # (a single frame's residual carries the dots' pixel noise).
                window.append(pts - sub_goal)
                if len(window) >= settle_ticks:
                    # Average the dots' displacement first: pixel noise cancels, an offset
                    # from the target does not.
                    settled_px = control.rms_px(np.mean(np.stack(window), axis=0))
                    if settled_px < c.converge_px:
                        residual = settled_px
                        break
                if t > traj.duration + c.timeout_s:
                    await self._hold()
                    raise MoveTimeout(
                        f"the move did not converge within {c.timeout_s:g} s after its "
                        f"trajectory ended (residual {_window_rms(window):.2f} px, "
                        f"bound {c.converge_px:g} px)",
                        residual_px=_window_rms(window),
                    )
        await self._hold()
        return ServoResult(residual, ticks, self.clock.now() - t0, [cameras[i] for i in active])

    # --- gripper ----------------------------------------------------------------------------

    async def grip(self, closed: bool) -> dict[str, Any]:
        """Close or open the gripper; a close that grasps nothing raises ``GraspFailed``."""
        self._check_can_move()
        res = await self.robot.set_gripper(closed)
        if closed and res.holding is False:
            raise GraspFailed(f"the gripper closed on nothing: {res.reason}")
        return {"closed": res.closed, "holding": res.holding, "reason": res.reason}

    # --- steps ------------------------------------------------------------------------------

    def start_steps(self, steps: list[dict[str, Any]]) -> JobRecord:
        """Run a sequence of steps (calibrate, jog, teach, move, wait, grip) as one job."""
        if not steps:
            raise ConfigError("a job needs at least one step")
        for i, step in enumerate(steps):
            kind = step.get("step")
            if kind not in _STEP_KINDS:
                raise ConfigError(
                    f"step {i + 1}: unknown step {kind!r}; known: {', '.join(_STEP_KINDS)}"
                )

        async def body(job: _ActiveJob) -> dict[str, Any]:
            results = []
            for i, step in enumerate(steps):
                job.progress.update(step=i + 1, of=len(steps), kind=step["step"])
                self.events.publish(
                    "job",
                    job_id=job.record.id,
                    state="running",
                    step=i + 1,
                    of=len(steps),
                    kind=step["step"],
                )
                results.append(await self._run_step(step))
            return {"steps": results}

        return self._launch("steps", {"steps": steps}, Event.RUN_TASK, body)

    async def _run_step(self, step: dict[str, Any]) -> dict[str, Any]:
        kind = step["step"]
        if kind == "calibrate":
            return await self._calibrate({})
        if kind == "jog":
            q_now = (await self.robot.state()).q
            if "joints_deg" in step:
                q = np.radians(np.asarray(step["joints_deg"], float))
            else:
                q = q_now + np.radians(np.asarray(step["delta_deg"], float))
            check_joint_target(self.limits, q, what="the jog target")
            await self._move_joints(q)
            await self._settle()
            return {"joints_deg": [math.degrees(x) for x in (await self.robot.state()).q]}
        if kind == "teach":
            rec = await self._teach_now(step["name"])
            return {"name": rec.name}
        if kind == "move":
            cameras, ref, est = self._active_calibration()
            goal = self._goal(
                cameras, ref, step.get("target"), step.get("affine"), step.get("relative")
            )
            ctl = self._controller(est, len(cameras))
            res = await self._run_servo(
                cameras,
                ref,
                est,
                ctl,
                goal,
                float(step.get("duration_s", 3.0)),
                str(step.get("profile", "min_jerk")),
                {},
            )
            return res.as_dict()
        if kind == "wait":
            await self.clock.sleep(float(step["seconds"]))
            return {"waited_s": float(step["seconds"])}
        if kind == "grip":
            grip = await self.robot.set_gripper(bool(step["closed"]))
            if step["closed"] and grip.holding is False:
                raise GraspFailed(f"the gripper closed on nothing: {grip.reason}")
            return {"closed": grip.closed, "holding": grip.holding}
        raise ConfigError(f"unknown step {kind!r}")

    # --- helpers ----------------------------------------------------------------------------

    async def _move_joints(self, q: FloatArray) -> None:
        q_now = (await self.robot.state()).q
        speed = math.radians(self.config.control.max_joint_speed_deg_s)
        duration = max(0.2, float(np.max(np.abs(q - q_now))) / speed)
        await self.robot.move_joints(q, duration)
        self._q_cmd = np.asarray(q, dtype=float).copy()

    async def _settle(self) -> None:
        await self.clock.sleep(0.25)

    async def _collect(self, n: int, cameras: list[str]) -> dict[str, list[FloatArray]]:
        """Wait for ``n`` new raw marker detections from each camera, robot standing still."""
        await self._settle()
        start = {c: self.measurements.newest_seq(c) for c in cameras}
        rate = min(self.cameras[c].rate_hz for c in cameras)
        limit = self.clock.now() + 3.0 * n / rate + 1.0
        while True:
            got = {
                c: [m.raw for m in self.measurements.since(c, start[c]) if m.raw is not None]
                for c in cameras
            }
            if all(len(v) >= n for v in got.values()):
                return {c: v[:n] for c, v in got.items()}
            if self.clock.now() > limit:
                missing = [c for c, v in got.items() if len(v) < n]
                raise MarkerNotVisible(
                    f"the marker is not visible in camera(s) {', '.join(missing)}",
                    cameras=missing,
                )
            await self.clock.sleep(0.5 / rate)

    async def _fresh_points(self, cameras: list[str]) -> FloatArray:
        pts = []
        for c in cameras:
            m = self.measurements.latest(c)
            if m is None or m.points is None:
                await self._collect(1, [c])
                m = self.measurements.latest(c)
            if m is None or m.points is None:
                raise MarkerNotVisible(f"the marker is not visible in camera {c}", cameras=[c])
            pts.append(m.points)
        return np.stack(pts)

    def truth(self) -> dict[str, Any]:
        """Simulation only: the simulator's ground truth (see ``drivers.sim``)."""
        if self.sim is None:
            raise DriverUnavailable("ground truth exists only on the simulated cell")
        out: dict[str, Any] = self.sim.truth()
        return out


@dataclass(frozen=True)
class _Goal:
    affine: FloatArray | None
    relative: FloatArray | None
    points: FloatArray | None
    check_reach: bool = False  # a given affine goal, not one taught by showing


_STEP_KINDS = ("calibrate", "jog", "teach", "move", "wait", "grip")


def _virtual_capture(cam: Camera, stage: TrackerStage) -> Callable[[float], None]:
    def capture(_t: float) -> None:
        try:
            frame = cam.capture()
        except Exception:  # a lost camera shows up as a stale measurement
            log.exception("camera %s failed", cam.name)
            return
        stage.process(frame)

    return capture


def _sigma_floor(reference: FloatArray, accuracy_px: float) -> FloatArray:
    """Per-mode noise floor (6k) from the tracker's accuracy and each marker image's size.

    Still frames show only the temporal noise; a tracker's systematic sub-pixel errors do
    not flicker. Flooring σ at the accuracy (px for translations, px over the marker's RMS
    radius for the dimensionless modes) keeps one noise-free camera from taking all the
    weight in J⁺_W.
    """
    out = []
    for pts in reference:
        radius = float(np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1))))
        lin = accuracy_px / max(radius, 1.0)
        out.extend([accuracy_px, accuracy_px, lin, lin, lin, lin])
    return np.asarray(out, dtype=np.float64)


def _points(m: Any) -> FloatArray:
    pts: FloatArray = m.points
    return pts


def _marker_lost(m: Any) -> bool:
    return m is None or m.raw is None


def _rows(v: FloatArray, active: list[int]) -> FloatArray:
    return np.concatenate([v[6 * i : 6 * i + 6] for i in active])


def _points_of(ref: FloatArray, vec: FloatArray) -> FloatArray:
    """Marker points (k, 4, 2) that the affine pose ``vec`` (6k) gives the reference."""
    return control.pose_points(ref, vec)


def _restrict(est: jacobian.JacobianEstimate, rows: list[int]) -> jacobian.JacobianEstimate:
    """The estimate restricted to some cameras' rows (graceful degradation)."""
    return jacobian.JacobianEstimate(
        jacobian=est.jacobian[rows],
        sigma=est.sigma[rows],
        weighting=est.weighting,
        damping=est.damping,
        q0=est.q0,
        excitation=est.excitation,
        movements=est.movements,
    )


def _compose_relative(start: FloatArray, rel: FloatArray) -> FloatArray:
    """Goal = exp(rel)·exp(start) per camera, back in algebra coordinates."""
    out = []
    for i in range(0, start.size, 6):
        out.append(lie.log(lie.compose(lie.exp(rel[i : i + 6]), lie.exp(start[i : i + 6]))))
    return np.concatenate(out)


def _window_rms(window: collections.deque[FloatArray]) -> float:
    return control.rms_px(np.mean(np.stack(window), axis=0)) if window else math.inf


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.floating | np.integer):
        return x.item()
    return x
