"""A synthetic plant for the controller tests: no simulator, just geometry.

q (rad) → tool pose through a nonlinear 6R forward kinematics shaped like the ABB IRB-2000
(J1 vertical, J2 0.78 m up, upper arm 0.71 m, forearm 0.85 m, spherical wrist, 0.15 m
wrist to flange), a marker plate on the tool (a trapezoid of four dots, 120 mm wide, facing
+x at home, centred near (0.95, 0, 0.80) m), and a *true perspective* pinhole projection of
the four dots into each camera, with Gaussian pixel noise. Because the projection is
perspective, the affine (weak-perspective) reading of the marker is only approximately
right, as on a real cell.

Also here: the two loops a runtime would run, written as plainly as possible so the tests
can drive the pure core (``calibrate`` visits the plan's stops and averages frames; ``servo``
closes the loop tick by tick with an ideal robot that moves exactly by dq).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cell.core.control import Controller, ControlState, StepInfo, affine_pose
from cell.core.jacobian import CalibrationPlan, JacobianEstimate, estimate_from_stops

FloatArray = NDArray[np.float64]

SHOULDER_Z = 0.78
UPPER_ARM = 0.71
FOREARM = 0.85
WRIST_TO_FLANGE = 0.15

# Home: the forearm leans slightly down, the flange points down over the table.
Q_HOME = np.radians([0.0, 15.0, 17.6, 0.0, 57.4, 0.0])
LOWER = np.radians([-170.0, -70.0, -70.0, -200.0, -115.0, -400.0])
UPPER = np.radians([170.0, 70.0, 70.0, 200.0, 115.0, 400.0])

# Marker dots in the plate frame (u right, v up, metres), clockwise from the upper-left.
MARKER_UV = np.array([[-0.06, 0.04], [0.06, 0.04], [0.04, -0.04], [-0.04, -0.04]])
# Plate centre in the flange frame (local x is the flange axis, pointing down at home;
# local z points +x in the world at home, which is the plate's normal).
PLATE_OFFSET = np.array([0.06, 0.0, 0.05])


def _rx(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def flange_pose(q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(R, p): the flange frame in the world, R 3×3 and p in metres."""
    q1, q2, q3, q4, q5, q6 = (float(x) for x in q)
    r = _rz(q1)
    p = np.array([0.0, 0.0, SHOULDER_Z])
    r = r @ _ry(q2)
    p = p + r @ np.array([0.0, 0.0, UPPER_ARM])
    r = r @ _ry(q3)
    p = p + r @ np.array([FOREARM, 0.0, 0.0])
    r = r @ _rx(q4) @ _ry(q5) @ _rx(q6)
    p = p + r @ np.array([WRIST_TO_FLANGE, 0.0, 0.0])
    return r, p


def marker_world(q: FloatArray) -> FloatArray:
    """The four marker dots in world coordinates (4×3, metres)."""
    r, p = flange_pose(q)
    u, v = MARKER_UV[:, 0], MARKER_UV[:, 1]
    # Plate axes in the flange frame: u along local y, v along −local x (up at home).
    local = PLATE_OFFSET + np.outer(u, [0.0, 1.0, 0.0]) + np.outer(v, [-1.0, 0.0, 0.0])
    return np.asarray(p + local @ r.T, dtype=np.float64)


def marker_centre(q: FloatArray) -> FloatArray:
    return np.asarray(marker_world(q).mean(axis=0), dtype=np.float64)


MARKER_HOME = marker_centre(Q_HOME)


@dataclass(frozen=True)
class PinholeCamera:
    """A true perspective pinhole: world → pixels, image y pointing down."""

    position: FloatArray
    rotation: FloatArray  # rows: image right, image down, optical axis (world frame)
    focal_px: float
    centre_px: tuple[float, float]

    @classmethod
    def looking_at(
        cls,
        position: FloatArray,
        target: FloatArray,
        fov_deg: float = 30.0,
        resolution: tuple[int, int] = (640, 480),
    ) -> PinholeCamera:
        fwd = np.asarray(target, float) - np.asarray(position, float)
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        f = 0.5 * resolution[0] / math.tan(math.radians(fov_deg) / 2.0)
        return cls(
            position=np.asarray(position, float),
            rotation=np.stack([right, down, fwd]),
            focal_px=f,
            centre_px=(resolution[0] / 2.0, resolution[1] / 2.0),
        )

    def project(self, points: FloatArray) -> FloatArray:
        pc = (points - self.position) @ self.rotation.T
        return np.stack(
            [
                self.focal_px * pc[:, 0] / pc[:, 2] + self.centre_px[0],
                self.focal_px * pc[:, 1] / pc[:, 2] + self.centre_px[1],
            ],
            axis=1,
        )


def camera_at(angle_deg: float, distance: float = 2.5, elevation_deg: float = 0.0) -> PinholeCamera:
    """A camera looking at the home marker from ``angle_deg`` off its normal (about z)."""
    a, e = math.radians(angle_deg), math.radians(elevation_deg)
    offset = distance * np.array(
        [math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), math.sin(e)]
    )
    return PinholeCamera.looking_at(MARKER_HOME + offset, MARKER_HOME)


@dataclass
class Plant:
    """Robot + marker + cameras; ``observe`` is what the tracker would report."""

    cameras: list[PinholeCamera]
    noise_px: float = 0.1
    seed: int = 0
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    @property
    def k(self) -> int:
        return len(self.cameras)

    def image_points(self, q: FloatArray) -> FloatArray:
        """Noise-free marker dots in every camera, (k, 4, 2) pixels."""
        world = marker_world(q)
        return np.stack([cam.project(world) for cam in self.cameras])

    def visible(self, q: FloatArray, max_tilt_deg: float = 60.0) -> bool:
        """All dots inside every image, and the plate facing every camera within the tilt."""
        world = marker_world(q)
        centre = world.mean(axis=0)
        normal = np.cross(world[3] - world[0], world[1] - world[0])
        normal /= np.linalg.norm(normal)
        for cam in self.cameras:
            to_cam = cam.position - centre
            cos = float(normal @ to_cam) / float(np.linalg.norm(to_cam))
            if cos < math.cos(math.radians(max_tilt_deg)):
                return False
            px = cam.project(world)
            w, h = 2.0 * cam.centre_px[0], 2.0 * cam.centre_px[1]
            if np.any(px < 0.0) or np.any(px[:, 0] > w) or np.any(px[:, 1] > h):
                return False
        return True

    def observe(self, q: FloatArray) -> FloatArray:
        pts = self.image_points(q)
        if self.noise_px > 0.0:
            pts = pts + self.rng.normal(scale=self.noise_px, size=pts.shape)
        return pts


def stereo(angle_deg: float = 45.0, **kw: float) -> list[PinholeCamera]:
    """Two cameras ``angle_deg`` apart, symmetric about the marker normal."""
    half = angle_deg / 2.0
    return [camera_at(-half, **kw), camera_at(half, **kw)]


def calibrate(
    plant: Plant,
    plan: CalibrationPlan,
    q0: FloatArray,
    reference: FloatArray,
    **estimate_options: Any,
) -> JacobianEstimate:
    """What the runtime does for /calibrate: visit each stop, average frames, estimate."""
    stops = plan.stops(q0, LOWER, UPPER)
    samples = [
        np.stack([affine_pose(reference, plant.observe(stop.q)) for _ in range(stop.frames)])
        for stop in stops
    ]
    return estimate_from_stops(stops, samples, **estimate_options)


def true_jacobian(
    plant: Plant, q0: FloatArray, reference: FloatArray, eps: float = 1e-6
) -> FloatArray:
    """Noise-free central-difference Jacobian of the plant at q0 (for comparisons only)."""
    cols = []
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        plus = affine_pose(reference, plant.image_points(q0 + d))
        minus = affine_pose(reference, plant.image_points(q0 - d))
        cols.append((plus - minus) / (2 * eps))
    return np.stack(cols, axis=1)


@dataclass
class ServoRun:
    """The record of one closed-loop run."""

    q: list[FloatArray]
    residual_px: list[float]  # true (noise-free) RMS distance to the target dots
    infos: list[StepInfo]
    state: ControlState

    def final_residual(self, last: int = 20) -> float:
        return float(np.mean(self.residual_px[-last:]))

    failed: bool = False  # the marker left the view or had no affine reading

    def diverged(self) -> bool:
        """Lost the marker, or ended farther from the target than the first tick."""
        r = self.residual_px
        return self.failed or not r or not math.isfinite(r[-1]) or r[-1] > r[0]


def servo(
    plant: Plant,
    controller: Controller,
    q_start: FloatArray,
    reference: FloatArray,
    target_points: FloatArray,
    ticks: int,
    ref_at: Callable[[float], FloatArray] | None = None,
    q_feedback: bool = False,
) -> ServoRun:
    """Close the loop for ``ticks`` ticks towards fixed target dots (or a trajectory).

    ``ref_at(t)`` gives A_ref(t) (6k,); without it the target is a constant reference.
    The robot is ideal: it moves by exactly the commanded dq each tick.
    """
    h = controller.config.h
    lookahead = controller.config.lookahead_s
    target_a = affine_pose(reference, target_points)
    sample = ref_at if ref_at is not None else (lambda _t: target_a)
    q = np.array(q_start, dtype=float)
    state = controller.initial_state()
    qs, res, infos = [q.copy()], [], []
    failed = False
    for n in range(ticks):
        t = n * h
        if not plant.visible(q):
            failed = True
            break
        try:
            measured = affine_pose(reference, plant.observe(q))
        except ValueError:
            failed = True
            break
        dq, state, info = controller.step(
            state,
            measured,
            sample(t),
            sample(t + h + lookahead),
            q=q if q_feedback else None,
        )
        q = q + dq
        qs.append(q.copy())
        infos.append(info)
        err = plant.image_points(q) - target_points
        res.append(float(np.sqrt(np.mean(np.sum(err * err, axis=-1)))))
        if not math.isfinite(res[-1]) or res[-1] > 1e4:
            failed = True
            break
    return ServoRun(q=qs, residual_px=res, infos=infos, state=state, failed=failed)
