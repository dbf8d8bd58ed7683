"""The simulated cell: arm, gripper, marker, table, dice and cameras in one pybullet world.

:class:`SimCell` owns a pybullet client of its own (``p.DIRECT``, every call passes its
``physicsClientId``), so several cells live side by side in one process. Physics runs at
240 Hz on a virtual clock that only :meth:`SimCell.advance_to` and :meth:`SimCell.step`
move; in ``realtime`` pacing the clock follows the wall clock instead, and a physics
thread of the cell's own takes each step as wall time passes (:meth:`SimCell._keep_up`),
as a robot controller's servo runs: the robot driver reads the state it publishes and
hands it set-points without stepping the cell itself.

The cell is a facade over parts, each in a module of its own:

- :mod:`~drivers.sim.bodies`: the pybullet bodies, built by
  :func:`~drivers.sim.rendering.build_scene` in the order rendering needs;
- :mod:`~drivers.sim.physics`: the arm's kinematic motion and the physics steps;
- :mod:`~drivers.sim.gripper`: the fingers and the 5 mm / 8° grasp rule;
- :mod:`~drivers.sim.rendering`: the cameras; :mod:`~drivers.sim.render_worker` draws
  them in processes of their own in realtime pacing;
- :mod:`~drivers.sim.truth`: ground truth.

Every pybullet call happens under the cell's lock: a capture thread and the asyncio loop
may use the same cell. The parts (``bodies``, ``physics``, ``gripper``, ``renderer``) are
public for tests and benchmarks; they are not locked.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import threading
import time as _time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import pybullet as p

from cell.core.errors import ConfigError, DriverUnavailable, LimitViolation
from cell.core.types import FloatArray, Image
from drivers.base import GripperResult
from drivers.sim import model
from drivers.sim.config import CameraConfig, SceneConfig, load_scene
from drivers.sim.driver import SimCamera, SimRobot
from drivers.sim.gripper import Gripper
from drivers.sim.optics import PinholeCamera
from drivers.sim.physics import Physics
from drivers.sim.render_worker import RenderWorker
from drivers.sim.rendering import CameraState, build_scene, compose
from drivers.sim.timing import DT, PHYSICS_HZ
from drivers.sim.truth import ground_truth

__all__ = ["DT", "PHYSICS_HZ", "SimCell"]

log = logging.getLogger(__name__)

# Realtime pacing: a joint state published by the physics thread is read without the
# cell's lock for this long after its step (s); older (the thread starved), a read steps
# the cell itself.
_FRESH_S = 2 * DT
# ... and its thread's SCHED_FIFO priority where the OS allows it (a robot controller's
# servo is real-time): below the cell's camera threads (40) and control loop (50), above
# every normal thread. At normal priority a render process preempted it while it held the
# GIL, and every Python thread waited for it (overruns at 250 Hz).
PHYSICS_FIFO_PRIORITY = 30


@dataclasses.dataclass(frozen=True)
class _Published:
    """The arm as the last physics step left it (realtime pacing): ``version`` is the
    cell's change count then; a command or teleport since makes it out of date."""

    t: float
    version: int
    q: FloatArray
    dq: FloatArray
    moving: bool
    gripper_closed: bool
    holding: bool


class SimCell:
    """The simulated cell. See the module docstring; build it with :meth:`from_scene`.

    ``robot`` and ``cameras[name]`` are its ``RobotDriver`` and ``Camera``.

    Args:
        scene: the validated scene.
        seed: seeds every random draw (camera noise); same seed, same images.
        pacing: ``virtual`` (the clock moves only when asked) or ``realtime`` (the clock
            follows the wall clock; cameras pace to their ``rate_hz`` and render in
            worker processes).
        render_workers: on virtual time, render each camera in a worker process of its
            own too (realtime pacing always does), so that the cameras due at one moment
            render side by side (:meth:`prepare`): the same images, in about half the wall
            time with two cameras on two cores, for ~1–2 s of start-up.
    """

    def __init__(
        self,
        scene: SceneConfig,
        *,
        seed: int = 0,
        pacing: Literal["virtual", "realtime"] = "virtual",
        render_workers: bool = False,
    ) -> None:
        if pacing not in ("virtual", "realtime"):
            raise ConfigError(
                f"pacing: must be 'virtual' or 'realtime', not {pacing!r}",
                key="pacing",
                reason="unknown pacing",
            )
        self.scene = scene
        self.seed = int(seed)
        self.pacing = pacing
        self.params = model.IRB2000
        self._lock = threading.RLock()
        self._closed = False
        self._time = 0.0
        self._renderers: dict[str, RenderWorker] = {}
        # virtual time with workers: camera -> the snapshot its worker is rendering now
        self._prepared: dict[str, bytes] = {}
        # realtime pacing: camera -> (exposure time, the covered lens's image or None while
        # its worker draws it), from begin_capture to end_capture
        self._exposed: dict[str, tuple[float, Image | None]] = {}
        # realtime pacing (see _keep_up): the physics thread, the set-point streamed and
        # not yet stepped (time, q) behind a lock of its own, and the published arm
        self._stop_stepping = threading.Event()
        self._stepper: threading.Thread | None = None
        self._slot = threading.Lock()
        self._setpoint: tuple[float, FloatArray] | None = None
        self._version = 0  # counts the changes of the arm's state outside a physics step
        self._published: _Published | None = None
        cid = p.connect(p.DIRECT)
        if cid < 0:
            raise DriverUnavailable("the pybullet simulator could not be started")
        self._cid = cid
        try:
            p.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
            p.setTimeStep(DT, physicsClientId=cid)
            p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=cid)
            self.bodies, self.renderer = build_scene(cid, scene, self.params, self.seed)
            self.gripper = Gripper(self.bodies, self.params)
            self.physics = Physics(self.bodies, self.params, scene.robot, self.gripper)
            # let the objects settle onto the table before anyone looks; the clock stays at 0
            self.physics.settle(PHYSICS_HZ // 4)
            self.robot = SimRobot(self)
            self.cameras = {name: SimCamera(self, name) for name in self.renderer.cameras}
            if pacing == "realtime" or render_workers:
                self._start_renderers()
        except BaseException:
            self._stop_renderers()
            self._closed = True  # so that __del__ does not disconnect a reused client id
            p.disconnect(physicsClientId=cid)
            raise
        self._wall0 = _time.monotonic()  # realtime pacing starts once the cell stands
        if pacing == "realtime":
            self._stepper = threading.Thread(target=self._keep_up, name="sim-physics", daemon=True)
            self._stepper.start()

    @classmethod
    def from_scene(
        cls,
        path_or_none: str | Path | SceneConfig | None = None,
        *,
        seed: int = 0,
        pacing: Literal["virtual", "realtime"] = "virtual",
        render_workers: bool = False,
    ) -> SimCell:
        """A cell from a YAML scene file, a ``SceneConfig``, or ``None`` for the default."""
        scene = path_or_none if isinstance(path_or_none, SceneConfig) else load_scene(path_or_none)
        return cls(scene, seed=seed, pacing=pacing, render_workers=render_workers)

    def _start_renderers(self) -> None:
        """Realtime pacing: one render worker process per camera, started side by side."""
        for name in self.renderer.cameras:
            self._renderers[name] = RenderWorker(self.scene, self.seed, name)
        for worker in self._renderers.values():
            worker.wait_ready()

    def _stop_renderers(self, name: str | None = None) -> None:
        for cam, worker in list(self._renderers.items()):
            if name is None or cam == name:
                worker.close()

    # --- what the cell is ---------------------------------------------------------

    @property
    def time(self) -> float:
        """The cell's clock, s (virtual, or wall time since start in realtime pacing)."""
        return self._time

    @property
    def home_q(self) -> FloatArray:
        """The home pose, rad."""
        return self.params.home.copy()

    @property
    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        """(lower, upper) joint limits, rad."""
        return self.params.limits

    @property
    def max_joint_speed(self) -> FloatArray:
        """Per-joint speed limits, rad/s."""
        return self.params.max_speed.copy()

    @property
    def max_joint_accel(self) -> FloatArray:
        """Per-joint acceleration limits in force, rad/s²."""
        return self.physics.servo.amax.copy()

    @property
    def camera_names(self) -> list[str]:
        """The cameras' names, in scene order."""
        return list(self.renderer.cameras)

    @property
    def physics_client(self) -> int:
        """The pybullet client id (for tests that inspect the world)."""
        return int(self._cid)

    @property
    def render_workers(self) -> Mapping[str, RenderWorker]:
        """Each camera's render worker: realtime pacing, or virtual time with
        ``render_workers`` (else empty)."""
        return dict(self._renderers)

    def camera_model(self, name: str) -> PinholeCamera:
        """The ideal pinhole model of a camera (intrinsics and pose)."""
        return self.renderer.camera(name).pinhole

    def camera_config(self, name: str) -> CameraConfig:
        """A camera's scene section; raises ``ConfigError`` for an unknown name."""
        return self.renderer.camera(name).config

    def check_open(self) -> None:
        """Raise ``DriverUnavailable`` once the cell has been closed."""
        if self._closed:
            raise DriverUnavailable("the simulated cell has been closed")

    def forward_kinematics(self, q: FloatArray) -> FloatArray:
        """The TCP pose (4×4, world) for ``q`` (rad), from the parameter table, not pybullet."""
        return model.forward_kinematics(np.asarray(q, dtype=float), self.params)

    # --- the arm ------------------------------------------------------------------

    def set_joints(self, q: FloatArray) -> None:
        """Teleport the arm to ``q`` (rad), at rest, set-point there too; a held object follows.

        Synchronous and instantaneous, for tests and benchmarks. Raises ``LimitViolation``
        outside the joint limits.
        """
        q = self.physics.validate(q, "set_joints")
        with self._lock:
            self.check_open()
            self._supersede()
            self.physics.teleport(q)

    def command(self, q: FloatArray) -> None:
        """Set the servo's set-point to ``q`` (rad); the arm moves as the clock advances."""
        q = self.physics.validate(q, "set-point")
        with self._lock:
            self.check_open()
            self._supersede()
            self.physics.command(q)

    def start_move(self, q: FloatArray, duration: float) -> float:
        """Start a point-to-point move to ``q`` (rad) of at least ``duration`` s.

        Returns the move's actual duration: at least ``duration``, longer when the speed
        or acceleration limits ask for it.
        """
        q = self.physics.validate(q, "move_joints")
        if not math.isfinite(duration) or duration < 0:
            raise LimitViolation(f"move_joints: duration must be ≥ 0 s, got {duration!r}")
        with self._lock:
            self.check_open()
            self._supersede()
            return self.physics.start_move(q, duration)

    def move_done(self) -> bool:
        """Whether the current move (or set-point) has been reached and the arm rests."""
        with self._lock:
            return self.physics.move_done()

    def _supersede(self) -> None:
        """A command or teleport (under the lock): a set-point streamed before it is
        dropped, and the published state is out of date."""
        with self._slot:
            self._setpoint = None
        self._version += 1

    def stream(self, q: FloatArray) -> None:
        """Realtime pacing: set-point ``q`` (rad) for the servo from now on, as a robot
        controller takes one: at its next physics step, which the physics thread takes
        on time (``_keep_up``). The caller never waits for the cell's lock, nor for a step.
        Raises ``LimitViolation`` before anything moves."""
        q = self.physics.validate(q, "set-point")
        self.check_open()
        with self._slot:
            self._setpoint = (_time.monotonic() - self._wall0, q)

    def state_now(self) -> tuple[float, FloatArray, FloatArray, bool, bool, bool]:
        """Realtime pacing: (time s, q rad, dq rad/s, moving, gripper closed, holding) now,
        from the state the last physics step published, moved on by its velocity to now
        (at most ``_FRESH_S``: a small fraction of a degree within one step), without the
        cell's lock. When that state is older, or a command changed the arm since, the
        cell is stepped to now and read under its lock."""
        now = _time.monotonic() - self._wall0
        pub = self._published
        if pub is not None and pub.version == self._version and 0.0 <= now - pub.t <= _FRESH_S:
            return (
                now,
                pub.q + pub.dq * (now - pub.t),
                pub.dq.copy(),
                pub.moving or self._setpoint is not None,
                pub.gripper_closed,
                pub.holding,
            )
        self.sync_wall_clock()
        with self._lock:
            self.check_open()
            self.physics.present(self._time)
            q, dq = self.physics.joint_state()
            return (
                self._time,
                q,
                dq,
                self.physics.moving or self._setpoint is not None,
                self.gripper.closed,
                self.gripper.held is not None,
            )

    def halt(self) -> None:
        """Stop: brake at full deceleration and hold where the arm comes to rest."""
        with self._lock:
            self._supersede()
            self.physics.halt()

    @property
    def instant_motion(self) -> bool:
        """Whether the joints jump to their set-points (the scene's ``robot.motion``)."""
        return self.physics.instant

    @property
    def moving(self) -> bool:
        """Whether the arm is in motion or has a set-point it has not reached."""
        with self._lock:
            return self.physics.moving

    def joint_state(self) -> tuple[FloatArray, FloatArray]:
        """Joint positions (rad) and velocities (rad/s) at the current time."""
        with self._lock:
            self.check_open()
            self.physics.present(self._time)
            return self.physics.joint_state()

    # --- the gripper --------------------------------------------------------------

    def command_gripper(self, closed: bool) -> None:
        """Start closing or opening the gripper; the result is known when the fingers stop.

        Closing decides at once whether a grasp forms (:mod:`drivers.sim.gripper`).
        """
        with self._lock:
            self.check_open()
            self.physics.restore_grid()
            self._version += 1
            self.gripper.command(closed)
            if self.physics.instant:
                self.gripper.snap()
                self.physics.apply(self.physics.servo.q, self.physics.servo.dq)

    def gripper_done(self) -> bool:
        """Whether the fingers have reached their target."""
        with self._lock:
            return self.gripper.done

    def gripper_result(self) -> GripperResult:
        """The outcome of the last gripper command (final once ``gripper_done``)."""
        with self._lock:
            return self.gripper.result

    def set_gripper(self, closed: bool) -> GripperResult:
        """Close or open the gripper and advance the clock until the fingers stop (virtual)."""
        self.command_gripper(closed)
        while not self.gripper_done():
            self.step(DT)
        return self.gripper_result()

    @property
    def holding(self) -> str | None:
        """The name of the held object, or None."""
        h = self.gripper.held
        return h.name if h is not None else None

    @property
    def gripper_closed(self) -> bool:
        """The gripper's last commanded state."""
        return self.gripper.closed

    # --- the clock ----------------------------------------------------------------

    def advance_to(self, t: float) -> None:
        """Run physics up to time ``t`` (s) in 240 Hz steps; the clock then reads ``t``."""
        with self._lock:
            self.check_open()
            if not math.isfinite(t) or t < self._time - 1e-12:
                raise ValueError(f"advance_to: time must not go back (now {self._time}, asked {t})")
            physics = self.physics
            physics.restore_grid()
            with self._slot:
                pending, self._setpoint = self._setpoint, None
            while (physics.steps + 1) * DT <= t + 1e-12:
                # a streamed set-point counts from the first step that ends after it
                if pending is not None and (physics.steps + 1) * DT > pending[0]:
                    physics.command(pending[1])
                    pending = None
                physics.step()
            if pending is not None:
                physics.command(pending[1])
            self._time = max(t, physics.steps * DT)
            if self.pacing == "realtime":
                q, dq = physics.joint_state()
                self._published = _Published(
                    t=physics.steps * DT,
                    version=self._version,
                    q=q,
                    dq=dq,
                    moving=physics.moving,
                    gripper_closed=self.gripper.closed,
                    holding=self.gripper.held is not None,
                )

    def step(self, dt: float = DT) -> None:
        """Advance the clock by ``dt`` s."""
        self.advance_to(self._time + dt)

    @property
    def wall_origin(self) -> float:
        """``time.monotonic()`` at the cell's time 0 (realtime pacing's time base)."""
        return self._wall0

    def sync_wall_clock(self) -> None:
        """In realtime pacing, bring the clock (and physics) up to the wall clock."""
        if self.pacing == "realtime":
            # Under the lock: another thread may advance the clock between read and call.
            with self._lock:
                self.advance_to(max(self._time, _time.monotonic() - self._wall0))

    def _keep_up(self) -> None:
        """Realtime pacing: take each 240 Hz physics step as the wall clock passes it, as
        a robot controller's servo runs on its own, and publish the arm's state after it.
        The control loop then reads the joints (:meth:`state_now`) and streams set-points
        (:meth:`stream`) without stepping the cell or waiting for its lock: stepping it at
        every tick cost 2–3 steps of 0.15 ms plus waits for the lock, about 1 ms of a
        100 Hz tick. Anyone else who needs the cell at this moment (a camera's exposure)
        still brings it up to the wall clock under the lock. Runs at
        ``PHYSICS_FIFO_PRIORITY`` where the OS allows it."""
        with contextlib.suppress(AttributeError, OSError):  # else at normal priority
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PHYSICS_FIFO_PRIORITY))
        while True:
            with self._lock:
                if self._closed:
                    return
                due = self._wall0 + (self.physics.steps + 1) * DT
            if self._stop_stepping.wait(max(0.0, due - _time.monotonic())):
                return
            try:
                self.sync_wall_clock()
            except DriverUnavailable:
                return  # closed meanwhile
            except Exception:  # readers step the cell themselves once the state is stale
                log.exception("the simulated cell's physics thread stopped")
                return

    # --- seeing -------------------------------------------------------------------

    def render(self, camera_name: str) -> Image:
        """The camera's image at the current time: H×W×3 BGR uint8.

        The moving bodies are drawn over the camera's pre-rendered static layer (room,
        table, pedestal), pixel by pixel by depth (:mod:`drivers.sim.rendering`). In
        realtime pacing the camera's render worker draws it from a snapshot taken now.
        """
        return self.capture(camera_name)[0]

    def capture(self, camera_name: str) -> tuple[Image, float]:
        """The camera's image at the current time and that time (s, cell clock).

        Raises ``ConfigError`` for an unknown camera, ``DriverUnavailable`` once the cell
        or the camera's render worker is gone.
        """
        cam = self.renderer.camera(camera_name)
        worker = self._renderers.get(camera_name)
        with self._lock:
            self.check_open()
            t = self._time
            prepared = self._prepared.pop(camera_name, None)
            if cam.covered:
                w, h = cam.config.resolution
                return np.zeros((int(h), int(w), 3), np.uint8), t
            self.physics.present(t)
            if worker is not None:
                snapshot = self.renderer.snapshot()
            else:
                drawn = self.renderer.draw_moving(cam)
        if worker is not None:
            # outside the lock: the worker draws while physics and the control loop go on
            if prepared is not None and worker.pending:
                image = worker.collect()
                if prepared == snapshot:
                    return _bumped(cam, image), t
                # the world changed since prepare (a teleport): that frame is not this one
            return _bumped(cam, worker.render(snapshot)), t
        return _bumped(cam, compose(cam, drawn)), t

    def begin_capture(self, camera_name: str) -> None:
        """Realtime pacing: expose ``camera_name`` now and have its render worker draw the
        frame while the caller goes on; :meth:`end_capture` takes it. A camera with a frame
        in flight is read out first (that frame is dropped).

        Raises ``DriverUnavailable`` once the cell or the camera's worker is gone."""
        worker = self._renderers.get(camera_name)
        if worker is None:
            raise DriverUnavailable(
                f"camera {camera_name!r} has no render worker", camera=camera_name
            )
        cam = self.renderer.camera(camera_name)
        with self._lock:
            self.check_open()
            t = self._time
            if cam.covered:
                w, h = cam.config.resolution
                self._exposed[camera_name] = (t, np.zeros((int(h), int(w), 3), np.uint8))
                return
            self.physics.present(t)
            snapshot = self.renderer.snapshot()
            self._exposed[camera_name] = (t, None)
        worker.submit(snapshot)

    def capture_ready(self, camera_name: str, timeout: float) -> bool:
        """Whether the frame :meth:`begin_capture` started is drawn within ``timeout`` (s)."""
        exposed = self._exposed.get(camera_name)
        if exposed is None:
            return False
        if exposed[1] is not None:
            return True
        return self._renderers[camera_name].ready(timeout)

    def end_capture(self, camera_name: str) -> tuple[Image, float]:
        """The frame :meth:`begin_capture` started and its exposure time (s, cell clock),
        waiting for its render if need be. Raises ``RuntimeError`` when none was begun."""
        exposed = self._exposed.pop(camera_name, None)
        if exposed is None:
            raise RuntimeError(f"camera {camera_name!r}: no exposure was begun")
        t, image = exposed
        if image is not None:
            return image, t
        cam = self.renderer.camera(camera_name)
        return _bumped(cam, self._renderers[camera_name].collect()), t

    def prepare(self, camera_name: str) -> None:
        """A frame of ``camera_name`` is to be captured at this moment: on virtual time with
        render workers, its worker starts drawing it now, so that the cameras due together
        draw side by side; :meth:`capture` then collects it. Otherwise nothing."""
        worker = self._renderers.get(camera_name)
        if self.pacing != "virtual" or worker is None:
            return
        with self._lock:
            self.check_open()
            if self.renderer.camera(camera_name).covered:
                return
            self.physics.present(self._time)
            snapshot = self.renderer.snapshot()
            self._prepared[camera_name] = snapshot
        worker.submit(snapshot)

    def close_camera(self, camera_name: str) -> None:
        """A camera is closed: stop its render worker (realtime pacing), if it has one."""
        self._stop_renderers(camera_name)

    def set_covered(self, camera_name: str, covered: bool) -> None:
        """Fault injection: cover (black image) or uncover a camera's lens."""
        self.renderer.camera(camera_name).covered = bool(covered)

    def set_bumped(self, camera_name: str, dx_px: float, dy_px: float) -> None:
        """Fault injection: the camera was knocked. From now on its images slide by
        (``dx_px``, ``dy_px``) px (+x right, +y down), the background and the arm alike, as
        a small pan or tilt of θ rad slides them by f·θ px; (0, 0) puts it back. The
        ground truth (:meth:`truth`) keeps the camera where it was configured."""
        d = (float(dx_px), float(dy_px))
        self.renderer.camera(camera_name).bump_px = None if d == (0.0, 0.0) else d

    def truth(self) -> dict[str, Any]:
        """Ground truth at the current time, noise-free: see
        :func:`drivers.sim.truth.ground_truth` for the keys."""
        with self._lock:
            self.check_open()
            self.physics.present(self._time)
            q = self.physics.joint_state()[0]
            return ground_truth(
                self._time,
                q,
                self.bodies,
                self.gripper,
                self.renderer.cameras,
                self.scene.places,
            )

    # --- the end ------------------------------------------------------------------

    def close(self) -> None:
        """Stop the render workers, disconnect pybullet; later calls raise ``DriverUnavailable``."""
        self._stop_stepping.set()
        with self._lock:
            if not self._closed:
                self._closed = True
                p.disconnect(physicsClientId=self._cid)
        if self._stepper is not None and self._stepper is not threading.current_thread():
            self._stepper.join(timeout=1.0)
        self._stop_renderers()

    def __enter__(self) -> SimCell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # at interpreter shutdown pybullet may already be gone
        with contextlib.suppress(Exception):
            self.close()


def _bumped(cam: CameraState, image: Image) -> Image:
    """``image`` as the knocked camera ``cam`` sees it (:meth:`SimCell.set_bumped`)."""
    if cam.bump_px is None:
        return image
    dx, dy = cam.bump_px
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    size = (image.shape[1], image.shape[0])
    return np.asarray(cv2.warpAffine(image, m, size, borderMode=cv2.BORDER_REPLICATE), np.uint8)
