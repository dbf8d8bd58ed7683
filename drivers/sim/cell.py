"""The simulated cell: arm, gripper, marker, table, dice and cameras in one pybullet world.

:class:`SimCell` owns a pybullet client of its own (``p.DIRECT``, every call passes its
``physicsClientId``), so several cells live side by side in one process. Physics runs at
240 Hz on a virtual clock that only :meth:`SimCell.advance_to` and :meth:`SimCell.step`
move; in ``realtime`` pacing the clock follows the wall clock instead. The arm is driven
kinematically by :class:`~drivers.sim.motion.JointServo`, which enforces the speed and
acceleration limits that pybullet ignores; dice and clutter are ordinary rigid bodies.

Between two physics steps the arm is shown where the servo puts it at the requested time
(linear within the 1/240 s step), so cameras render exactly at the times asked for.

Every pybullet call happens under one lock: a capture thread and the asyncio loop may use
the same cell. In realtime pacing each camera renders in a worker process of its own
(:mod:`drivers.sim.render_worker`): under the lock the cell only takes a snapshot of what
moves, so a frame being drawn never stalls the control loop.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import tempfile
import threading
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

import cv2
import numpy as np
import numpy.typing as npt
import pybullet as p
from scipy.spatial.transform import Rotation

from cell.core.errors import ConfigError, DriverUnavailable, LimitViolation
from cell.core.types import FloatArray, Image
from drivers.base import GripperResult
from drivers.sim import model
from drivers.sim.motion import JointServo, PointToPoint
from drivers.sim.optics import PinholeCamera
from drivers.sim.render_worker import RenderWorker
from drivers.sim.scene import COLOURS, CameraConfig, ObjectConfig, SceneConfig, load_scene

PHYSICS_HZ: Final = 240
DT: Final = 1.0 / PHYSICS_HZ

GRASP_CENTRE_TOL_M: Final = 0.005
GRASP_SQUARE_TOL_DEG: Final = 8.0
FINGER_SPEED_M_S: Final = 0.10
FINGER_CLEARANCE_M: Final = 0.0005
DICE_DENSITY: Final = 700.0  # kg/m³, wood
CLUTTER_DENSITY: Final = 300.0

# Lighting for the TinyRenderer: a light above and in front of the robot.
_LIGHT: Final[dict[str, Any]] = {
    "lightDirection": [2.0, -0.6, 3.0],
    "lightColor": [1.0, 1.0, 1.0],
    "lightDistance": 6.0,
    "lightAmbientCoeff": 0.55,
    "lightDiffuseCoeff": 0.45,
    "lightSpecularCoeff": 0.0,
}
_FLOOR_RGBA: Final = (0.32, 0.33, 0.34, 1.0)
_WALL_RGBA: Final = (0.55, 0.55, 0.52, 1.0)
_BLUE: Final = (0.05, 0.15, 1.0, 1.0)
_RED: Final = (1.0, 0.05, 0.05, 1.0)
# Decals sit this far (m) in front of the plate so the depth buffer keeps them apart.
_TRAPEZOID_LIFT: Final = 0.0006
_DOT_LIFT: Final = 0.0012
# The 8 corners of a box as (lo, hi) choices per axis: True takes the upper bound.
_BOX_CORNERS: Final = np.array(list(np.ndindex(2, 2, 2)), dtype=bool)


def _cube_rotations() -> FloatArray:
    """The 24 proper rotations that map a cube onto itself (signed permutation matrices)."""
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for signs in np.ndindex(2, 2, 2):
            m = np.zeros((3, 3))
            for row, col in enumerate(perm):
                m[row, col] = 1.0 if signs[row] == 0 else -1.0
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.array(out)


_CUBE_ROTATIONS: Final = _cube_rotations()


def squareness_deg(r_rel: FloatArray) -> tuple[float, FloatArray]:
    """Angle (deg) from ``r_rel`` to the nearest cube symmetry, and that symmetry's rotation.

    ``r_rel`` is a dice's orientation in the tool frame; 0° means its faces are square to
    the fingers.
    """
    best, best_s = 180.0, np.eye(3)
    for s in _CUBE_ROTATIONS:
        c = (np.trace(s.T @ r_rel) - 1.0) / 2.0
        ang = math.degrees(math.acos(max(-1.0, min(1.0, c))))
        if ang < best:
            best, best_s = ang, s
    return best, best_s


def _pose(pos: Any, orn: Any) -> FloatArray:
    t = np.eye(4)
    t[:3, :3] = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    t[:3, 3] = pos
    return t


def _quat(r: FloatArray) -> list[float]:
    """xyzw quaternion (pybullet's order) of a rotation matrix."""
    return [float(v) for v in Rotation.from_matrix(r).as_quat()]


@dataclass
class _SimObject:
    name: str
    kind: Literal["dice", "clutter"]
    body: int
    size: tuple[float, float, float]
    color: tuple[float, float, float]


@dataclass
class _Gripper:
    """Finger state: each finger's travel from the centre line (m) and what is held."""

    position: float
    target: float
    closed: bool = False
    held: _SimObject | None = None
    constraint: int | None = None
    pending: _SimObject | None = None  # a grasp that forms when the fingers arrive
    pending_pose: FloatArray | None = None  # the held object's pose in the TCP frame
    result: GripperResult = field(default_factory=lambda: GripperResult(False, False, ""))


@dataclass
class _Drawn:
    """A camera's moving layer: what the TinyRenderer drew of the moving bodies.

    ``bgr`` and ``depth`` cover the window whose top-left pixel is (``x0``, ``y0``) in
    the full image (possibly the whole image, possibly empty); outside it nothing moving
    is in view, so the static layer shows. ``patch`` is the supersampled marker
    neighbourhood (x0, y0, image) or None.
    """

    x0: int
    y0: int
    bgr: Image
    depth: npt.NDArray[np.float32]
    patch: tuple[int, int, Image] | None


@dataclass
class _SimCameraState:
    config: CameraConfig
    pinhole: PinholeCamera
    view: list[float]
    projection: list[float]
    rng: np.random.Generator
    static_bgr: Image = field(default_factory=lambda: np.zeros((0, 0, 3), np.uint8))
    static_depth: npt.NDArray[np.float32] = field(
        default_factory=lambda: np.zeros((0, 0), np.float32)
    )
    covered: bool = False  # fault injection: the lens is covered, the image is black


class SimCell:
    """The simulated cell. See the module docstring; build it with :meth:`from_scene`.

    Args:
        scene: the validated scene.
        seed: seeds every random draw (camera noise); same seed, same images.
        pacing: ``virtual`` (the clock moves only when asked) or ``realtime`` (the clock
            follows the wall clock; cameras pace to their ``rate_hz``).
    """

    def __init__(
        self,
        scene: SceneConfig,
        *,
        seed: int = 0,
        pacing: Literal["virtual", "realtime"] = "virtual",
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
        self._steps = 0
        self._time = 0.0
        self._presented: float | None = None  # the time the arm is shown at, off the grid
        self._marker_state = "dirty"  # "clean": decals on the plate, un-jittered
        self._wall0 = _time.monotonic()
        self._renderers: dict[str, RenderWorker] = {}
        cid = p.connect(p.DIRECT)
        if cid < 0:
            raise DriverUnavailable("the pybullet simulator could not be started")
        self._cid = cid
        try:
            self._build()
            if pacing == "realtime":
                self._start_renderers()
        except BaseException:
            self._stop_renderers()
            p.disconnect(physicsClientId=cid)
            raise
        self._wall0 = _time.monotonic()  # realtime pacing starts once the cell stands

    @classmethod
    def from_scene(
        cls,
        path_or_none: str | Path | SceneConfig | None = None,
        *,
        seed: int = 0,
        pacing: Literal["virtual", "realtime"] = "virtual",
    ) -> SimCell:
        """A cell from a YAML scene file, a ``SceneConfig``, or ``None`` for the default."""
        scene = path_or_none if isinstance(path_or_none, SceneConfig) else load_scene(path_or_none)
        return cls(scene, seed=seed, pacing=pacing)

    # --- construction -------------------------------------------------------------

    def _build(self) -> None:
        cid = self._cid
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
        p.setTimeStep(DT, physicsClientId=cid)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=cid)
        self._static_visuals: list[int] = []
        self._build_room()
        self._build_table()
        self._cams: dict[str, _SimCameraState] = {}
        for i, cam in enumerate(self.scene.cameras):
            pin = cam.pinhole()
            state = _SimCameraState(
                config=cam,
                pinhole=pin,
                view=pin.view_matrix(),
                projection=pin.projection_matrix(),
                rng=np.random.default_rng([self.seed, i]),
            )
            state.static_bgr, state.static_depth = self._raw_render(state)
            self._cams[cam.name] = state
        # The static layer is in every camera's backdrop now; hide it from the renderer
        # (physics still collides with it) so that each frame draws only what moves.
        for body in self._static_visuals:
            rgba = p.getVisualShapeData(body, physicsClientId=cid)[0][7]
            p.changeVisualShape(body, -1, rgbaColor=[*rgba[:3], 0.0], physicsClientId=cid)
        # The TinyRenderer draws bodies in the order they were made and shades every
        # fragment that passes the depth test: decals before the plate, and dots before
        # the trapezoid, let the depth test skip what they cover (the same picture).
        self._build_marker()
        self._build_robot()
        self._objects: dict[str, _SimObject] = {}
        for obj in self.scene.objects:
            self._objects[obj.name] = self._build_object(obj)
        from drivers.sim.driver import SimCamera, SimRobot

        self.robot = SimRobot(self)
        self.cameras = {name: SimCamera(self, name) for name in self._cams}
        # let the objects settle onto the table before anyone looks; the clock stays at 0
        for _ in range(PHYSICS_HZ // 4):
            p.stepSimulation(physicsClientId=cid)
        self._apply_robot(self._servo.q, np.zeros(6))

    def _start_renderers(self) -> None:
        """Realtime pacing: one render worker process per camera, started side by side."""
        for name in self._cams:
            self._renderers[name] = RenderWorker(self.scene, self.seed, name)
        for worker in self._renderers.values():
            worker.wait_ready()

    def _stop_renderers(self, name: str | None = None) -> None:
        """Stop the render worker of camera ``name``, or all of them."""
        for cam, worker in list(self._renderers.items()):
            if name is None or cam == name:
                worker.close()

    def _static_box(
        self,
        half: tuple[float, float, float],
        pos: tuple[float, float, float],
        rgba: tuple[float, ...],
        collide: bool = True,
    ) -> int:
        cid = self._cid
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=cid)
        col = (
            p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
            if collide
            else -1
        )
        body = int(p.createMultiBody(0.0, col, vis, basePosition=pos, physicsClientId=cid))
        self._static_visuals.append(body)
        return body

    def _build_room(self) -> None:
        self._static_box((6.0, 6.0, 0.05), (0.0, 0.0, -0.05), _FLOOR_RGBA)
        self._static_box((0.05, 6.0, 2.0), (-2.0, 0.0, 2.0), _WALL_RGBA, collide=False)
        # the robot's pedestal never moves: it belongs to the static layer
        self._static_box((0.30, 0.30, 0.10), (0.0, 0.0, 0.10), model.DARK_GREY, collide=False)

    def _build_table(self) -> None:
        t = self.scene.table
        (cx, cy), (sx, sy), h = t.position, t.size_m, t.height_m
        rgba = (*t.color, 1.0)
        thick = 0.04
        self._table = self._static_box((sx / 2, sy / 2, thick / 2), (cx, cy, h - thick / 2), rgba)
        leg = 0.03
        for ex in (-1, 1):
            for ey in (-1, 1):
                pos = (cx + ex * (sx / 2 - leg), cy + ey * (sy / 2 - leg), (h - thick) / 2)
                self._static_box((leg, leg, (h - thick) / 2), pos, rgba, collide=False)

    def _build_robot(self) -> None:
        cid = self._cid
        fd, name = tempfile.mkstemp(suffix=".urdf", prefix="irb2000_")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(model.urdf(self.params))
            self._robot = int(p.loadURDF(name, useFixedBase=True, physicsClientId=cid))
        finally:
            os.unlink(name)
        links: dict[str, int] = {}
        joints: dict[str, int] = {}
        for i in range(p.getNumJoints(self._robot, physicsClientId=cid)):
            info = p.getJointInfo(self._robot, i, physicsClientId=cid)
            joints[info[1].decode()] = i
            links[info[12].decode()] = i
        self._links = links
        # the links that have something to draw (the moving layer's window bounds them)
        self._visual_links = sorted(
            {int(v[1]) for v in p.getVisualShapeData(self._robot, physicsClientId=cid)}
        )
        self._arm_idx = [joints[j] for j in model.ARM_JOINTS]
        self._finger_idx = [joints[j] for j in model.FINGER_JOINTS]
        self._driven = self._arm_idx + self._finger_idx
        rc = self.scene.robot
        amax = (
            np.radians(rc.max_accel_deg_s2)
            if rc.max_accel_deg_s2 is not None
            else self.params.max_accel
        )
        self._servo = JointServo(
            self.params.home, self.params.max_speed, amax, rc.time_constant_s, DT, rc.motion
        )
        self._trajectory: PointToPoint | None = None
        self._gripper = _Gripper(
            position=self.params.max_opening / 2, target=self.params.max_opening / 2
        )
        self._apply_robot(self._servo.q, np.zeros(6))

    def _build_marker(self) -> None:
        """The trapezoid and dots as flat meshes, kept on the plate's face (see _sync_marker)."""
        cid = self._cid
        lay = model.marker_layout(self.params)
        c = lay.corners_uv
        verts = [[float(c[i, 0]), float(c[i, 1]), _TRAPEZOID_LIFT] for i in (0, 1, 2, 3)]
        n = 32
        ang = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        disc = [[0.0, 0.0, _DOT_LIFT]] + [
            [lay.dot_radius * math.cos(a), lay.dot_radius * math.sin(a), _DOT_LIFT] for a in ang
        ]
        idx: list[int] = []
        for i in range(n):
            idx += [0, 1 + i, 1 + (i + 1) % n]
        self._dots = []
        for _ in range(4):
            dvis = p.createVisualShape(
                p.GEOM_MESH,
                vertices=disc,
                indices=idx,
                rgbaColor=_RED,
                normals=[[0.0, 0.0, 1.0]] * len(disc),
                physicsClientId=cid,
            )
            self._dots.append(int(p.createMultiBody(0.0, -1, dvis, physicsClientId=cid)))
        # counter-clockwise seen from the front (+z of the marker frame)
        vis = p.createVisualShape(
            p.GEOM_MESH,
            vertices=verts,
            indices=[0, 3, 2, 0, 2, 1],
            rgbaColor=_BLUE,
            normals=[[0.0, 0.0, 1.0]] * 4,
            physicsClientId=cid,
        )
        self._trapezoid = int(p.createMultiBody(0.0, -1, vis, physicsClientId=cid))
        self._trapezoid_verts = np.array(verts)
        self._dot_radius = float(lay.dot_radius)
        self._dots_uv = lay.dots_uv
        # the marker frame in the plate link's frame
        gripper_plate = model.transform(
            None,
            model.plate_front_offset(self.params) - np.array([self.params.plate_size[0] / 2, 0, 0]),
        )
        self._plate_marker = np.linalg.inv(gripper_plate) @ model.marker_frame_in_flange_tool(
            self.params
        )

    def _build_object(self, obj: ObjectConfig) -> _SimObject:
        cid = self._cid
        half = [s / 2 for s in obj.size_m]
        rgba = (*obj.color, 1.0)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=cid)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        density = DICE_DENSITY if obj.kind == "dice" else CLUTTER_DENSITY
        mass = density * float(np.prod(obj.size_m))
        orn = p.getQuaternionFromEuler([0.0, 0.0, math.radians(obj.yaw_deg)])
        body = int(
            p.createMultiBody(
                mass, col, vis, basePosition=obj.position, baseOrientation=orn, physicsClientId=cid
            )
        )
        p.changeDynamics(
            body,
            -1,
            lateralFriction=0.8,
            spinningFriction=0.001,
            rollingFriction=0.0001,
            restitution=0.0,
            physicsClientId=cid,
        )
        return _SimObject(obj.name, obj.kind, body, obj.size_m, obj.color)

    # --- properties ---------------------------------------------------------------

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
        return self._servo.amax.copy()

    @property
    def camera_names(self) -> list[str]:
        """The cameras' names, in scene order."""
        return list(self._cams)

    @property
    def physics_client(self) -> int:
        """The pybullet client id (for tests that inspect the world)."""
        return int(self._cid)

    def camera_model(self, name: str) -> PinholeCamera:
        """The ideal pinhole model of a camera (intrinsics and pose)."""
        return self._cam(name).pinhole

    def _cam(self, name: str) -> _SimCameraState:
        try:
            return self._cams[name]
        except KeyError:
            raise ConfigError(
                f"camera: no camera named {name!r}; cameras are {', '.join(self._cams)}",
                key="camera",
                reason="unknown camera",
            ) from None

    def _check_open(self) -> None:
        if self._closed:
            raise DriverUnavailable("the simulated cell has been closed")

    # --- kinematic robot ----------------------------------------------------------

    def _apply_robot(self, q: FloatArray, dq: FloatArray) -> None:
        cid, rid = self._cid, self._robot
        g = self._gripper
        for k, j in enumerate(self._arm_idx):
            p.resetJointState(rid, j, float(q[k]), float(dq[k]), physicsClientId=cid)
        for j in self._finger_idx:
            p.resetJointState(rid, j, g.position, 0.0, physicsClientId=cid)
        self._marker_state = "dirty"

    def _validate_q(self, q: Any, what: str) -> FloatArray:
        arr = np.asarray(q, dtype=float)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            raise LimitViolation(
                f"{what}: needs 6 finite joint angles in rad, got {q!r}",
                joints=np.asarray(q).tolist() if np.size(q) < 32 else None,
            )
        lo, hi = self.joint_limits
        bad = np.nonzero((arr < lo - 1e-9) | (arr > hi + 1e-9))[0]
        if len(bad):
            j = int(bad[0])
            raise LimitViolation(
                f"{what}: J{j + 1} = {math.degrees(arr[j]):.2f}° is outside its range "
                f"{math.degrees(lo[j]):.0f}..{math.degrees(hi[j]):.0f}°",
                joint=j + 1,
                value_deg=math.degrees(arr[j]),
                limits_deg=[math.degrees(lo[j]), math.degrees(hi[j])],
            )
        return arr

    def set_joints(self, q: FloatArray) -> None:
        """Teleport the arm to ``q`` (rad), at rest, set-point there too; a held object follows.

        Synchronous and instantaneous, for tests and benchmarks. Raises ``LimitViolation``
        outside the joint limits.
        """
        q = self._validate_q(q, "set_joints")
        with self._lock:
            self._check_open()
            self._trajectory = None
            self._servo.reset(q)
            self._apply_robot(q, np.zeros(6))
            self._presented = None
            g = self._gripper
            if g.held is not None and g.pending_pose is not None:
                t = self._link_pose("tcp") @ g.pending_pose
                p.resetBasePositionAndOrientation(
                    g.held.body, t[:3, 3].tolist(), _quat(t[:3, :3]), physicsClientId=self._cid
                )
                p.resetBaseVelocity(g.held.body, [0, 0, 0], [0, 0, 0], physicsClientId=self._cid)

    def command(self, q: FloatArray) -> None:
        """Set the servo's set-point to ``q`` (rad); the arm moves as the clock advances."""
        q = self._validate_q(q, "set-point")
        with self._lock:
            self._check_open()
            self._trajectory = None
            self._servo.target = q.copy()

    def start_move(self, q: FloatArray, duration: float) -> float:
        """Start a point-to-point move to ``q`` (rad) of at least ``duration`` s.

        Returns the move's actual duration: at least ``duration``, longer when the speed
        or acceleration limits ask for it.
        """
        q = self._validate_q(q, "move_joints")
        if not math.isfinite(duration) or duration < 0:
            raise LimitViolation(f"move_joints: duration must be ≥ 0 s, got {duration!r}")
        with self._lock:
            self._check_open()
            q0 = self._servo.q.copy()
            t_min = PointToPoint.min_duration(q - q0, self._servo.vmax, self._servo.amax)
            dur = max(float(duration), t_min)
            if self._servo.mode == "instant":
                self._trajectory = None
                self._servo.target = q.copy()
            else:
                self._trajectory = PointToPoint(q0, q.copy(), self._steps * DT, dur)
            return dur

    def move_done(self) -> bool:
        """Whether the current move (or set-point) has been reached and the arm rests."""
        with self._lock:
            traj_done = self._trajectory is None or self._trajectory.done(self._steps * DT)
            if self._trajectory is not None and traj_done:
                self._servo.target = self._trajectory.q1.copy()
            return traj_done and self._servo.settled

    def halt(self) -> None:
        """Stop: brake at full deceleration and hold where the arm comes to rest."""
        with self._lock:
            self._trajectory = None
            self._servo.target = self._servo.stopping_point()

    # --- gripper ------------------------------------------------------------------

    def _link_pose(self, link: str) -> FloatArray:
        s = p.getLinkState(
            self._robot, self._links[link], computeForwardKinematics=1, physicsClientId=self._cid
        )
        return _pose(s[4], s[5])

    def _body_pose(self, body: int) -> FloatArray:
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=self._cid)
        return _pose(pos, orn)

    def command_gripper(self, closed: bool) -> None:
        """Start closing or opening the gripper; the result is known when the fingers stop.

        Closing decides at once whether a grasp forms: only for a dice whose centre lies
        within 5 mm of the grasp point (TCP) and whose faces are within 8° of square to
        the fingers. Otherwise the fingers close onto whatever is between them (or fully)
        and nothing is held.
        """
        with self._lock:
            self._check_open()
            self._restore_grid_state()
            g = self._gripper
            if closed:
                g.result = self._plan_grasp()
            else:
                self._release()
                g.target = self.params.max_opening / 2
                g.closed = False
                g.result = GripperResult(closed=False, holding=False, reason="")
            if self._servo.mode == "instant":
                g.position = g.target
                self._finish_gripper()
                self._apply_robot(self._servo.q, self._servo.dq)

    def _plan_grasp(self) -> GripperResult:
        g = self._gripper
        if g.held is not None:
            return GripperResult(True, True, "")
        if g.closed:
            return GripperResult(True, False, "the gripper is already closed")
        g.closed = True
        tcp = self._link_pose("tcp")
        inv = np.linalg.inv(tcp)
        best: tuple[float, _SimObject, FloatArray] | None = None
        reach = self.params.max_opening / 2
        tip = self.params.body_size[2] + self.params.finger_length - self.params.tool_length
        for obj in self._objects.values():
            rel = inv @ self._body_pose(obj.body)
            x, y, z = rel[:3, 3]
            h = max(obj.size) / 2
            between = (
                abs(y) < reach
                and abs(x) < self.params.finger_depth / 2 + h
                and -self.params.finger_length + tip - h < z < tip + h
            )
            if between and (best is None or np.linalg.norm(rel[:3, 3]) < best[0]):
                best = (float(np.linalg.norm(rel[:3, 3])), obj, rel)
        if best is None:
            g.target = 0.0
            return GripperResult(True, False, "nothing between the fingers")
        off, obj, rel = best
        # half the object's extent along the fingers' closing direction (tool y)
        extent_y = 0.5 * float(np.abs(rel[1, :3]) @ np.array(obj.size))
        y = float(rel[1, 3])
        if obj.kind != "dice":
            g.target = self._contact_target(y, extent_y)
            return GripperResult(True, False, f"{obj.name} is clutter, not a dice")
        ang, sym = squareness_deg(rel[:3, :3])
        if off > GRASP_CENTRE_TOL_M:
            g.target = self._contact_target(y, extent_y)
            return GripperResult(
                True,
                False,
                f"{obj.name} is {off * 1000:.1f} mm from the grasp point "
                f"(tolerance {GRASP_CENTRE_TOL_M * 1000:.0f} mm)",
            )
        if ang > GRASP_SQUARE_TOL_DEG:
            g.target = self._contact_target(y, extent_y)
            return GripperResult(
                True,
                False,
                f"{obj.name} is {ang:.1f}° from square to the fingers "
                f"(tolerance {GRASP_SQUARE_TOL_DEG:.0f}°)",
            )
        # a parallel gripper centres the dice between its fingers and squares it
        held = np.eye(4)
        held[:3, :3] = sym
        held[:3, 3] = [rel[0, 3], 0.0, rel[2, 3]]
        g.pending = obj
        g.pending_pose = held
        g.target = obj.size[0] / 2 + FINGER_CLEARANCE_M
        for link in ("gripper", "plate", "finger_left", "finger_right", "tcp", "link6"):
            p.setCollisionFilterPair(
                self._robot, obj.body, self._links[link], -1, 0, physicsClientId=self._cid
            )
        return GripperResult(True, True, "")

    def _contact_target(self, y: float, extent: float) -> float:
        """Finger travel that stops both fingers just short of an object at ``y`` (tool)."""
        left = y + extent + FINGER_CLEARANCE_M  # the +y finger meets the object's +y face
        right = -(y - extent) + FINGER_CLEARANCE_M
        return float(np.clip(max(left, right), 0.0, self.params.max_opening / 2))

    def _finish_gripper(self) -> None:
        g = self._gripper
        if g.pending is None:
            return
        obj, rel = g.pending, g.pending_pose
        assert rel is not None
        g.constraint = int(
            p.createConstraint(
                self._robot,
                self._links["tcp"],
                obj.body,
                -1,
                p.JOINT_FIXED,
                [0, 0, 0],
                parentFramePosition=rel[:3, 3].tolist(),
                childFramePosition=[0, 0, 0],
                parentFrameOrientation=_quat(rel[:3, :3]),
                physicsClientId=self._cid,
            )
        )
        p.changeConstraint(g.constraint, maxForce=200.0, physicsClientId=self._cid)
        g.held, g.pending = obj, None

    def _release(self) -> None:
        g = self._gripper
        if g.constraint is not None:
            p.removeConstraint(g.constraint, physicsClientId=self._cid)
        obj = g.held or g.pending
        if obj is not None:
            for link in ("gripper", "plate", "finger_left", "finger_right", "tcp", "link6"):
                p.setCollisionFilterPair(
                    self._robot, obj.body, self._links[link], -1, 1, physicsClientId=self._cid
                )
        g.held = g.pending = None
        g.constraint = None
        g.pending_pose = None

    def gripper_done(self) -> bool:
        """Whether the fingers have reached their target."""
        with self._lock:
            return self._gripper.position == self._gripper.target

    def gripper_result(self) -> GripperResult:
        """The outcome of the last gripper command (final once ``gripper_done``)."""
        with self._lock:
            return self._gripper.result

    def set_gripper(self, closed: bool) -> GripperResult:
        """Close or open the gripper and advance the clock until the fingers stop (virtual)."""
        self.command_gripper(closed)
        while not self.gripper_done():
            self.step(DT)
        return self.gripper_result()

    @property
    def holding(self) -> str | None:
        """The name of the held object, or None."""
        h = self._gripper.held
        return h.name if h is not None else None

    @property
    def gripper_closed(self) -> bool:
        """The gripper's last commanded state."""
        return self._gripper.closed

    # --- the clock ----------------------------------------------------------------

    def _physics_step(self) -> None:
        cid = self._cid
        if self._trajectory is not None:
            self._servo.target = self._trajectory.at((self._steps + 1) * DT)
        self._servo.step()
        g = self._gripper
        if g.position != g.target:
            d = FINGER_SPEED_M_S * DT
            g.position = (
                g.target
                if abs(g.target - g.position) <= d
                else (g.position + math.copysign(d, g.target - g.position))
            )
            if g.position == g.target:
                self._finish_gripper()
        v = self._servo.dq
        p.setJointMotorControlArray(
            self._robot,
            self._arm_idx,
            p.VELOCITY_CONTROL,
            targetVelocities=v.tolist(),
            forces=[1e5] * 6,
            physicsClientId=cid,
        )
        p.stepSimulation(physicsClientId=cid)
        self._apply_robot(self._servo.q, v)
        self._steps += 1

    def _restore_grid_state(self) -> None:
        """Put the arm back at the last physics step if it was shown in between."""
        if self._presented is not None:
            self._apply_robot(self._servo.q, self._servo.dq)
            self._presented = None

    def _present(self) -> None:
        """Show the arm at the clock's exact time, between two physics steps."""
        t_grid = self._steps * DT
        frac = (self._time - t_grid) / DT
        if frac <= 1e-9:
            self._restore_grid_state()
            return
        if self._presented == self._time:
            return
        ahead = copy.deepcopy(self._servo)
        if self._trajectory is not None:
            ahead.target = self._trajectory.at((self._steps + 1) * DT)
        ahead.step()
        q = self._servo.q + frac * (ahead.q - self._servo.q)
        self._apply_robot(q, ahead.dq)
        self._presented = self._time

    def advance_to(self, t: float) -> None:
        """Run physics up to time ``t`` (s) in 240 Hz steps; the clock then reads ``t``."""
        with self._lock:
            self._check_open()
            if not math.isfinite(t) or t < self._time - 1e-12:
                raise ValueError(f"advance_to: time must not go back (now {self._time}, asked {t})")
            self._restore_grid_state()
            while (self._steps + 1) * DT <= t + 1e-12:
                self._physics_step()
            self._time = max(t, self._steps * DT)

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

    # --- seeing -------------------------------------------------------------------

    def _sync_marker(self, cam: _SimCameraState | None) -> None:
        """Place the marker decals on the plate, jittered for ``cam`` when it has noise."""
        noisy = cam is not None and cam.config.noise_px > 0.0
        if not noisy and self._marker_state == "clean":
            return
        cid = self._cid
        m = self._link_pose("plate") @ self._plate_marker
        orn = _quat(m[:3, :3])
        p.resetBasePositionAndOrientation(
            self._trapezoid, m[:3, 3].tolist(), orn, physicsClientId=cid
        )
        duv = np.zeros((4, 2))
        if noisy:
            assert cam is not None
            duv = self._dot_jitter(cam, m)
        uv = self._dots_uv + duv
        centres = uv @ m[:3, :2].T + m[:3, 3]
        for i, body in enumerate(self._dots):
            p.resetBasePositionAndOrientation(body, centres[i].tolist(), orn, physicsClientId=cid)
        self._marker_state = "noisy" if noisy else "clean"

    def _dot_jitter(self, cam: _SimCameraState, m: FloatArray) -> FloatArray:
        """Marker-plane offsets (m) that move each dot's image by N(0, noise_px²) px."""
        pin = cam.pinhole
        d_px = cam.rng.normal(0.0, cam.config.noise_px, size=(4, 2))
        pc = pin.to_camera(self._dots_uv @ m[:3, :2].T + m[:3, 3])
        x, y, z = pc[:, 0], pc[:, 1], np.maximum(pc[:, 2], 1e-6)
        # d(pixel)/d(camera point) per dot, then per m of (u, v) on the marker plane
        d_proj = np.zeros((4, 2, 3))
        k = pin.focal_px / z
        d_proj[:, 0, 0] = d_proj[:, 1, 1] = k
        d_proj[:, 0, 2] = k * (-x / z)
        d_proj[:, 1, 2] = k * (-y / z)
        jac = d_proj @ (pin.world_to_camera[:3, :3] @ m[:3, :2])
        ok = (pc[:, 2] > 1e-6) & (np.abs(np.linalg.det(jac)) > 1e-6)
        out = np.zeros((4, 2))
        if ok.any():
            out[ok] = np.linalg.solve(jac[ok], d_px[ok][:, :, None])[:, :, 0]
        return out

    def _raw_render(self, cam: _SimCameraState) -> tuple[Image, npt.NDArray[np.float32]]:
        """What the TinyRenderer draws of the visible bodies: BGR image and depth buffer."""
        w, h = cam.config.resolution
        return self._tiny_render(int(w), int(h), cam.view, cam.projection)

    def _tiny_render(
        self, w: int, h: int, view: list[float], projection: list[float]
    ) -> tuple[Image, npt.NDArray[np.float32]]:
        """One TinyRenderer image of w×h px: BGR image and depth buffer."""
        _, _, rgba, depth, _ = p.getCameraImage(
            w,
            h,
            view,
            projection,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            shadow=0,
            physicsClientId=self._cid,
            **_LIGHT,
        )
        bgr: Image = cv2.cvtColor(
            np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4), cv2.COLOR_RGBA2BGR
        ).astype(np.uint8, copy=False)
        return bgr, np.asarray(depth, dtype=np.float32).reshape(h, w)

    def _draw_moving(self, cam: _SimCameraState, *, full_frame: bool = False) -> _Drawn:
        """Decals placed for ``cam``, then the moving bodies drawn as the world stands,
        plus the supersampled marker neighbourhood when ``antialias`` > 1.

        The moving bodies are drawn only inside the image window their bounding boxes
        project to (:meth:`_moving_window`): the TinyRenderer pays for every pixel of its
        image, drawn or not (about 19 ns), besides every shaded fragment (about 170 ns).
        ``full_frame`` draws the whole image instead, the reference the window is checked
        against (tests/drivers). (Leaving out the marker patch's pixels, which the patch
        replaces, saved no time: each extra TinyRenderer call costs about 0.08 ms.)
        """
        self._sync_marker(cam)
        w, h = (int(v) for v in cam.config.resolution)
        patch = self._marker_patch(cam) if cam.config.antialias > 1 else None
        win = (0, 0, w, h) if full_frame else self._moving_window(cam)
        if win is None:
            return _Drawn(0, 0, np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), np.float32), patch)
        x0, y0, x1, y1 = win
        bgr, depth = self._window_render(cam, x0, y0, x1, y1)
        return _Drawn(x0, y0, bgr, depth, patch)

    def _window_render(
        self, cam: _SimCameraState, x0: int, y0: int, x1: int, y1: int
    ) -> tuple[Image, npt.NDArray[np.float32]]:
        """The TinyRenderer's image of pixels [x0, x1) × [y0, y1) of the camera: an
        off-axis camera whose pixel (0, 0) is the full image's (x0, y0)."""
        pin = cam.pinhole
        if (x0, y0, x1, y1) == (0, 0, pin.width, pin.height):
            return self._raw_render(cam)
        sub = PinholeCamera(
            x1 - x0, y1 - y0, pin.focal_px, pin.cx - x0, pin.cy - y0, pin.pose, pin.near, pin.far
        )
        return self._tiny_render(x1 - x0, y1 - y0, cam.view, sub.projection_matrix())

    def _moving_points(self) -> FloatArray:
        """N×3 world points (m) whose convex hull holds every visible moving body.

        The corners of each robot link's and object's bounding box (pybullet's, from its
        collision shape, which is the visual box here) and of the marker decals: the
        trapezoid's corners and a cube around each dot, however jittered.
        """
        cid = self._cid
        boxes = [p.getAABB(self._robot, link, physicsClientId=cid) for link in self._visual_links]
        boxes += [p.getAABB(o.body, -1, physicsClientId=cid) for o in self._objects.values()]
        lo = np.array([b[0] for b in boxes])
        hi = np.array([b[1] for b in boxes])
        corners = np.where(_BOX_CORNERS[None, :, :], hi[:, None, :], lo[:, None, :]).reshape(-1, 3)
        pos, orn = p.getBasePositionAndOrientation(self._trapezoid, physicsClientId=cid)
        trap = _pose(pos, orn)
        decals = [self._trapezoid_verts @ trap[:3, :3].T + trap[:3, 3]]
        r = self._dot_radius + _DOT_LIFT
        for body in self._dots:
            c = np.asarray(p.getBasePositionAndOrientation(body, physicsClientId=cid)[0])
            decals.append(c + r * (2.0 * _BOX_CORNERS - 1.0))
        return np.vstack([corners, *decals])

    def _moving_window(self, cam: _SimCameraState) -> tuple[int, int, int, int] | None:
        """The image window (x0, y0, x1, y1), px, end-exclusive, outside which no moving
        body can appear; None when none is in view, the whole image when one reaches
        behind the camera's near plane (its projection is then no bound)."""
        pin = cam.pinhole
        pc = pin.to_camera(self._moving_points())
        if (pc[:, 2] <= pin.near).any():
            return 0, 0, pin.width, pin.height
        uv = pin.focal_px * pc[:, :2] / pc[:, 2:] + np.array([pin.cx, pin.cy])
        # 2 px margin: the renderer's pixel grid sits up to a pixel from OpenCV's
        x0 = max(int(np.floor(uv[:, 0].min())) - 2, 0)
        y0 = max(int(np.floor(uv[:, 1].min())) - 2, 0)
        x1 = min(int(np.ceil(uv[:, 0].max())) + 3, pin.width)
        y1 = min(int(np.ceil(uv[:, 1].max())) + 3, pin.height)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def render(self, camera_name: str) -> Image:
        """The camera's image at the current time: H×W×3 BGR uint8.

        The moving bodies are drawn over the camera's pre-rendered static layer (room,
        table, pedestal), pixel by pixel by depth: the same picture as drawing everything,
        at a fraction of the TinyRenderer's cost. In realtime pacing the camera's render
        worker draws it from a snapshot of the world taken now.
        """
        return self._capture(camera_name)[0]

    def _capture(self, camera_name: str) -> tuple[Image, float]:
        """The camera's image at the current time and that time (s, cell clock)."""
        cam = self._cam(camera_name)
        worker = self._renderers.get(camera_name)
        with self._lock:
            self._check_open()
            t = self._time
            if cam.covered:
                w, h = cam.config.resolution
                return np.zeros((int(h), int(w), 3), np.uint8), t
            self._present()
            if worker is not None:
                snapshot = self._snapshot()
            else:
                drawn = self._draw_moving(cam)
        if worker is not None:
            # outside the lock: the worker draws while physics and the control loop go on
            return worker.render(snapshot), t
        return _compose(cam, drawn), t

    def _snapshot(self) -> bytes:
        """What a render worker needs of the world as shown now, as float64 bytes.

        The driven joints' positions (arm, then fingers; rad, m) and every object's base
        position (m) and xyzw quaternion, in scene order. The caller holds the lock and
        has called ``_present``.
        """
        cid = self._cid
        vals = [s[0] for s in p.getJointStates(self._robot, self._driven, physicsClientId=cid)]
        for obj in self._objects.values():
            pos, orn = p.getBasePositionAndOrientation(obj.body, physicsClientId=cid)
            vals += [*pos, *orn]
        return np.array(vals, dtype=np.float64).tobytes()

    def _show_snapshot(self, snapshot: FloatArray) -> None:
        """Pose this cell's world as another cell's ``_snapshot`` describes, for rendering.

        Only a render worker does this: it leaves the servo and physics as they are.
        """
        n = len(self._driven)
        if snapshot.shape != (n + 7 * len(self._objects),):
            raise ValueError(
                f"snapshot: {snapshot.shape} values do not describe this scene's "
                f"{n} joints and {len(self._objects)} objects"
            )
        with self._lock:
            cid, rid = self._cid, self._robot
            for k, j in enumerate(self._driven):
                p.resetJointState(rid, j, float(snapshot[k]), 0.0, physicsClientId=cid)
            for i, obj in enumerate(self._objects.values()):
                v = snapshot[n + 7 * i : n + 7 * i + 7]
                p.resetBasePositionAndOrientation(
                    obj.body, v[:3].tolist(), v[3:].tolist(), physicsClientId=cid
                )
            self._marker_state = "dirty"

    def _render_now(self, camera_name: str, out: Image | None = None) -> Image:
        """Render the camera as the world stands, into ``out`` when given (a render worker)."""
        cam = self._cam(camera_name)
        with self._lock:
            drawn = self._draw_moving(cam)
        return _compose(cam, drawn, out)

    def _marker_patch(self, cam: _SimCameraState) -> tuple[int, int, Image] | None:
        """The marker's neighbourhood rendered at ``antialias``² samples per pixel.

        A real sensor integrates light over each pixel's area; the TinyRenderer samples
        pixel centres, so a dot of a few pixels would have a centroid that jumps as it
        crosses the pixel grid. Only a window around the marker is supersampled (it is
        where sub-pixel detail matters, and it is small), then area-averaged down.
        """
        s = int(cam.config.antialias)
        pin = cam.pinhole
        m = self._link_pose("plate") @ self._plate_marker
        corners = np.column_stack([self._dots_uv * 1.9, np.zeros(4)]) @ m[:3, :3].T + m[:3, 3]
        if (pin.to_camera(corners)[:, 2] <= pin.near).any():
            return None
        uv = pin.project(corners)
        x0 = max(int(np.floor(uv[:, 0].min())) - 2, 0)
        y0 = max(int(np.floor(uv[:, 1].min())) - 2, 0)
        x1 = min(int(np.ceil(uv[:, 0].max())) + 3, pin.width)
        y1 = min(int(np.ceil(uv[:, 1].max())) + 3, pin.height)
        if x1 - x0 < 2 or y1 - y0 < 2 or (x1 - x0) * (y1 - y0) > 40000:
            return None
        w, h = (x1 - x0) * s, (y1 - y0) * s
        # Sub-pixel j of the window covers full-image x0 − ½ + (j + ½)/s (pixel centres).
        sub = PinholeCamera(
            w,
            h,
            pin.focal_px * s,
            s * (pin.cx - x0 + 0.5) - 0.5,
            s * (pin.cy - y0 + 0.5) - 0.5,
            pin.pose,
            pin.near,
            pin.far,
        )
        moving, d = self._tiny_render(w, h, cam.view, sub.projection_matrix())
        back = cv2.resize(cam.static_bgr[y0:y1, x0:x1], (w, h), interpolation=cv2.INTER_NEAREST)
        back_d = cv2.resize(cam.static_depth[y0:y1, x0:x1], (w, h), interpolation=cv2.INTER_NEAREST)
        cv2.copyTo(moving, (d < back_d).view(np.uint8), back)
        small = cv2.resize(back, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        return x0, y0, small.astype(np.uint8, copy=False)

    def set_covered(self, camera_name: str, covered: bool) -> None:
        """Fault injection: cover (black image) or uncover a camera's lens."""
        self._cam(camera_name).covered = bool(covered)

    def truth(self) -> dict[str, Any]:
        """Ground truth at the current time, noise-free.

        Keys: ``time`` (s); ``joints`` (6, rad); ``tool_pose`` (4×4, TCP in world);
        ``marker_world`` (4×3, dot centres, m, tracker order); ``marker_normal`` (3);
        ``marker_px`` {camera: 4×2 exact pinhole projections, px}; ``marker_in_view``
        {camera: bool}; ``dice`` and ``clutter`` {name: {pose 4×4, size_m, color}};
        ``gripper`` {closed, opening_m, holding}; ``cameras`` {name: {K, pose}}.
        """
        with self._lock:
            self._check_open()
            self._present()
            q = self._joint_positions()
            tool = self._link_pose("tcp")
            m = self._link_pose("plate") @ self._plate_marker
            # the dots' own surface, which sits _DOT_LIFT in front of the plate
            dots = np.column_stack([self._dots_uv, np.full(4, _DOT_LIFT)]) @ m[:3, :3].T + m[:3, 3]
            objects: dict[str, dict[str, dict[str, Any]]] = {"dice": {}, "clutter": {}}
            for obj in self._objects.values():
                objects[obj.kind][obj.name] = {
                    "pose": self._body_pose(obj.body),
                    "size_m": obj.size[0] if obj.kind == "dice" else obj.size,
                    "color": _colour_name(obj.color),
                }
            g = self._gripper
            t = self._time
        px = {name: c.pinhole.project(dots) for name, c in self._cams.items()}
        return {
            "time": t,
            "joints": q,
            "tool_pose": tool,
            "marker_world": dots,
            "marker_normal": m[:3, 2].copy(),
            "marker_px": px,
            "marker_in_view": {
                name: bool(
                    c.pinhole.contains(px[name])
                    and (c.pinhole.to_camera(dots)[:, 2] > 0).all()
                    and float(m[:3, 2] @ (c.pinhole.pose[:3, 3] - m[:3, 3])) > 0
                )
                for name, c in self._cams.items()
            },
            "dice": objects["dice"],
            "clutter": objects["clutter"],
            "gripper": {
                "closed": g.closed,
                "opening_m": 2 * g.position,
                "holding": g.held.name if g.held else None,
            },
            "cameras": {
                n: {"K": c.pinhole.intrinsic_matrix, "pose": c.pinhole.pose.copy()}
                for n, c in self._cams.items()
            },
        }

    def _joint_positions(self) -> FloatArray:
        states = p.getJointStates(self._robot, self._arm_idx, physicsClientId=self._cid)
        return np.array([s[0] for s in states])

    def joint_state(self) -> tuple[FloatArray, FloatArray]:
        """Joint positions (rad) and velocities (rad/s) at the current time."""
        with self._lock:
            self._check_open()
            self._present()
            states = p.getJointStates(self._robot, self._arm_idx, physicsClientId=self._cid)
            return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    @property
    def moving(self) -> bool:
        """Whether the arm is in motion or has a set-point it has not reached."""
        with self._lock:
            return not (self._trajectory is None and self._servo.settled)

    def forward_kinematics(self, q: FloatArray) -> FloatArray:
        """The TCP pose (4×4, world) for ``q`` (rad), from the parameter table, not pybullet."""
        return model.forward_kinematics(np.asarray(q, dtype=float), self.params)

    def close(self) -> None:
        """Stop the render workers, disconnect pybullet; later calls raise ``DriverUnavailable``."""
        with self._lock:
            if not self._closed:
                self._closed = True
                p.disconnect(physicsClientId=self._cid)
        self._stop_renderers()

    def __enter__(self) -> SimCell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # at interpreter shutdown pybullet may already be gone
        with contextlib.suppress(Exception):
            self.close()


def _compose(cam: _SimCameraState, drawn: _Drawn, out: Image | None = None) -> Image:
    """The final image: the moving bodies over the static layer where nearer, the
    supersampled marker patch, then the brightness.

    Writes into ``out`` (H×W×3 uint8) when given, else into a new array; returns it.
    """
    if out is None:
        out = cam.static_bgr.copy()
    else:
        np.copyto(out, cam.static_bgr)
    h, w = drawn.depth.shape
    if h and w:
        y0, x0 = drawn.y0, drawn.x0
        nearer = (drawn.depth < cam.static_depth[y0 : y0 + h, x0 : x0 + w]).view(np.uint8)
        cv2.copyTo(drawn.bgr, nearer, out[y0 : y0 + h, x0 : x0 + w])  # in place: a view
    if drawn.patch is not None:
        px, py, img = drawn.patch
        out[py : py + img.shape[0], px : px + img.shape[1]] = img
    if cam.config.brightness != 1.0:
        cv2.convertScaleAbs(out, dst=out, alpha=cam.config.brightness)
    return out


def _colour_name(rgb: tuple[float, float, float]) -> str | tuple[float, float, float]:
    for name, c in COLOURS.items():
        if np.allclose(c, rgb):
            return name
    return rgb
