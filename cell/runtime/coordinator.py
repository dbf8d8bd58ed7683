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
import contextlib
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from cell.config import CellConfig
from cell.core import arrival, control, jacobian
from cell.core.errors import (
    Busy,
    CellError,
    ConfigError,
    DriverUnavailable,
    GraspFailed,
    Halted,
    JacobianIllConditioned,
    MarkerNotVisible,
    MoveFault,
    NotCalibrated,
    TargetUnknown,
)
from cell.core.safety import (
    HaltLatch,
    SafetyLimits,
    check_joint_target,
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
from cell.runtime.servo_loop import (
    Goal,
    Profile,
    ServoContext,
    ServoLoop,
    ServoRequest,
    ServoResult,
    check_reachable,
    compose_relative,
)
from cell.runtime.store import JobRecord, Store, TargetRecord
from cell.runtime.telemetry import Telemetry, TelemetrySettings
from drivers.base import Camera, RobotDriver

log = logging.getLogger(__name__)


_GIL_SWITCH_S = 0.0001  # wall time: the longest a thread waits for the GIL (s)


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
        self._servo: ServoLoop | None = None  # the running or last servo loop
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
        """Build the runtime for ``config``; only the simulated robot exists so far."""
        from cell.runtime.tracking import build_detector
        from drivers.sim import SimCell

        if config.driver != "sim":
            raise ConfigError(f"robot.driver {config.driver!r} is not available")
        pacing: Literal["virtual", "realtime"] = (
            "virtual" if config.time_mode == "virtual" else "realtime"
        )
        sim = SimCell(config.scene(), seed=config.seed, pacing=pacing)
        clock: Clock = VirtualClock(sim) if pacing == "virtual" else WallClock(sim.wall_origin)
        cams: dict[str, Camera] = {name: sim.cameras[name] for name in sim.camera_names}
        detectors = {name: build_detector(config, name) for name in cams}
        return cls(
            config,
            robot=sim.robot,
            cameras=cams,
            clock=clock,
            store=store or Store(config.store.path),
            detectors=detectors,
            sim=sim,
        )

    async def start(self) -> None:
        """Connect the robot, start the cameras, and fail jobs a crash left behind."""
        interrupted = self.store.fail_interrupted_jobs()
        for job_id in interrupted:
            self.events.publish("job", job_id=job_id, state="failed", reason="interrupted")
        self.telemetry.start()
        await self.robot.connect()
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
            None if self._servo is None else self._servo.goal_image(frame.camera),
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
                    compose_relative(start, goal.relative)
                    if goal.relative is not None
                    else goal.affine
                )
                assert aim is not None
                check_reachable(ref, est, start, aim, self.config.control.converge_px)
        request = {
            "target": target,
            "affine": affine,
            "relative": relative,
            "duration_s": duration_s,
            "profile": profile,
        }

        async def body(job: _ActiveJob) -> dict[str, Any]:
            res = await self._run_servo(
                ServoRequest(
                    cameras,
                    ref,
                    est,
                    ctl,
                    goal,
                    start_points=await self._fresh_points(cameras),
                    duration_s=duration_s,
                    profile=_profile(profile),
                    progress=job.progress,
                )
            )
            return res.as_dict()

        return self._launch("move", request, Event.MOVE, body)

    def _goal(
        self,
        cameras: list[str],
        ref: FloatArray,
        target: str | None,
        affine: list[float] | None,
        relative: list[float] | None,
    ) -> Goal:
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
            return Goal(np.asarray(rec.affine, float), None, np.asarray(rec.points, float))
        vec = np.asarray(affine if affine is not None else relative, dtype=float)
        if vec.shape != (6 * k,) or not np.isfinite(vec).all():
            raise ConfigError(
                f"an affine goal needs {6 * k} finite numbers (6 per camera, {k} cameras)"
            )
        if relative is not None:
            return Goal(None, vec, None, check_reach=True)
        return Goal(vec, None, control.pose_points(ref, vec), check_reach=True)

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
            broyden=control.BroydenConfig(enabled=c.broyden),
        )
        return control.Controller(cfg, est)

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
        )
        return ServoLoop(ctx, request)

    async def _run_servo(self, request: ServoRequest) -> ServoResult:
        """Run one servo move, in the real-time loop thread when there is one.

        The loop owns the ticks; the caller records what it returns or raises.
        """
        loop = self._servo = self.servo_loop(request)
        if self._loop_thread is not None:
            return await self._loop_thread.run(loop.run())
        return await loop.run()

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
                ServoRequest(
                    cameras,
                    ref,
                    est,
                    ctl,
                    goal,
                    start_points=await self._fresh_points(cameras),
                    duration_s=float(step.get("duration_s", 3.0)),
                    profile=_profile(str(step.get("profile", "min_jerk"))),
                )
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


_STEP_KINDS = ("calibrate", "jog", "teach", "move", "wait", "grip")


def _profile(name: str) -> Profile:
    return "ramp" if name == "ramp" else "min_jerk"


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
    return arrival.systematic_floor(reference, accuracy_px)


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
