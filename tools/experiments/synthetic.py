"""The synthetic plant: the simulated cell's geometry without its renderer, tracker or runtime.

q (rad) → tool pose by the simulated arm's own forward kinematics
(:func:`drivers.sim.model.forward_kinematics`), the marker's four dots on the tool
(:func:`drivers.sim.model.marker_points_tool`), and the exact perspective projection of each
camera the scene describes (:meth:`drivers.sim.config.CameraConfig.pinhole`), plus Gaussian
dot noise. The robot is ideal (it moves by exactly the commanded dq each tick) and every
measurement is of the current tick (no delay). What it keeps from the cell: the
non-linearity of kinematics and perspective, which is what the thesis's open-loop,
feed-forward, weighting and Jacobian experiments are about. What it leaves out: rendering,
the tracker's own errors, robot dynamics and latency (the camera-geometry and gain
experiments run the real runtime for those).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cell.core.control import Controller, ControlState, affine_pose
from cell.core.jacobian import CalibrationPlan, JacobianEstimate, estimate_from_stops
from cell.core.types import FloatArray
from drivers.sim.config import CameraConfig
from drivers.sim.model import IRB2000, forward_kinematics, marker_points_tool
from drivers.sim.optics import PinholeCamera

HOME: FloatArray = IRB2000.home
LOWER, UPPER = IRB2000.limits
MARKER_TOOL: FloatArray = marker_points_tool()


def cameras_from(entries: Sequence[dict[str, Any]]) -> list[PinholeCamera]:
    """The exact pinhole cameras of scene camera entries (``cameras:`` dicts)."""
    return [CameraConfig.model_validate({"source": "sim", **e}).pinhole() for e in entries]


def marker_world(q: FloatArray) -> FloatArray:
    """The marker's four dots in the world (4×3, m) at joints ``q`` (rad)."""
    t = forward_kinematics(np.asarray(q, dtype=float))
    return np.asarray(MARKER_TOOL @ t[:3, :3].T + t[:3, 3], dtype=np.float64)


@dataclass
class Plant:
    """Robot, marker and cameras; :meth:`observe` is what a perfect tracker would report,
    with ``noise_px`` of Gaussian noise per dot coordinate (px)."""

    cameras: list[PinholeCamera]
    noise_px: float = 0.1
    seed: int = 0
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    @property
    def k(self) -> int:
        return len(self.cameras)

    def points(self, q: FloatArray) -> FloatArray:
        """Noise-free dots (k, 4, 2) px."""
        world = marker_world(q)
        return np.stack([c.project(world) for c in self.cameras])

    def observe(self, q: FloatArray) -> FloatArray:
        """Noisy dots (k, 4, 2) px."""
        pts = self.points(q)
        if self.noise_px > 0.0:
            pts = pts + self.rng.normal(scale=self.noise_px, size=pts.shape)
        return pts

    def visible(self, q: FloatArray) -> bool:
        """Every dot inside every image."""
        pts = self.points(q)
        return bool(np.isfinite(pts).all()) and all(
            c.contains(p) for c, p in zip(self.cameras, pts, strict=True)
        )

    def calibrate(
        self, q0: FloatArray, reference: FloatArray, frames: int = 5, **options: Any
    ) -> JacobianEstimate:
        """Test movements at ``q0`` as the runtime makes them (3° per joint, central
        differences, ``frames`` frames per stop averaged), estimated by the core."""
        plan = CalibrationPlan(frames=frames)
        stops = plan.stops(q0, LOWER, UPPER)
        samples = [
            np.stack([affine_pose(reference, self.observe(s.q)) for _ in range(s.frames)])
            for s in stops
        ]
        return estimate_from_stops(stops, samples, **options)

    def true_jacobian(self, q: FloatArray, reference: FloatArray, eps: float = 1e-6) -> FloatArray:
        """Noise-free central-difference dA/dq (6k × 6) at ``q``."""
        cols = []
        for d in np.eye(6) * eps:
            plus = affine_pose(reference, self.points(q + d))
            minus = affine_pose(reference, self.points(q - d))
            cols.append((plus - minus) / (2 * eps))
        return np.stack(cols, axis=1)


@dataclass
class Run:
    """One closed-loop run on the plant, tick by tick.

    Attributes:
        t: tick times (s).
        measured: noise-free affine pose after each tick (ticks, 6k).
        reference: A_ref(t) at each tick (ticks, 6k).
        q: joints after each tick (ticks, 6) rad.
        failed: the marker left a view, or the loop blew up.
        state: the controller's last state.
    """

    t: FloatArray
    measured: FloatArray
    reference: FloatArray
    q: FloatArray
    failed: bool
    state: ControlState | None

    def tracking_px(self, reference_points: FloatArray) -> FloatArray:
        """Per tick, the RMS dot distance (px) between the measured and reference image."""
        from cell.core.control import pose_points, rms_px

        return np.array(
            [
                rms_px(pose_points(reference_points, a) - pose_points(reference_points, r))
                for a, r in zip(self.measured, self.reference, strict=True)
            ]
        )


def servo(
    plant: Plant,
    controller: Controller,
    q_start: FloatArray,
    reference_points: FloatArray,
    ref_at: Callable[[float], FloatArray],
    ticks: int,
    *,
    q_feedback: bool = False,
) -> Run:
    """Close the loop for ``ticks`` ticks along ``ref_at(t)`` (6k, the reference pose at
    t s), with an ideal robot. ``q_feedback`` passes the joint reading to the controller
    (the online Jacobian update uses it)."""
    h = controller.config.h
    q = np.array(q_start, dtype=float)
    state = controller.initial_state()
    ts, meas, refs, qs = [], [], [], []
    failed = False
    for n in range(ticks):
        t = n * h
        if not plant.visible(q):
            failed = True
            break
        try:
            a = affine_pose(reference_points, plant.observe(q))
            dq, state, _ = controller.step(
                state,
                a,
                ref_at(t),
                ref_at(controller.feed_forward_time(t)),
                q=q if q_feedback else None,
            )
        except ValueError:
            failed = True
            break
        q = q + dq
        try:
            exact = affine_pose(reference_points, plant.points(q))
        except ValueError:
            failed = True
            break
        ts.append(t + h)
        meas.append(exact)
        refs.append(ref_at(t + h))
        qs.append(q.copy())
        if not np.isfinite(exact).all() or float(np.abs(exact[:2]).max()) > 1e4:
            failed = True
            break
    n_modes = 6 * plant.k
    return Run(
        t=np.asarray(ts),
        measured=np.asarray(meas).reshape(-1, n_modes),
        reference=np.asarray(refs).reshape(-1, n_modes),
        q=np.asarray(qs).reshape(-1, 6),
        failed=failed,
        state=state,
    )


def direction(seed: int) -> FloatArray:
    """A unit joint-space direction (rad per rad), reproducible from ``seed``; the wrist
    joints weigh as much as the arm's."""
    u = np.random.default_rng(seed).normal(size=6)
    return np.asarray(u / np.linalg.norm(u), dtype=np.float64)


def tool_distance_mm(q_a: FloatArray, q_b: FloatArray) -> float:
    """Distance (mm) between the marker centres at two joint positions."""
    return 1e3 * float(np.linalg.norm(marker_world(q_a).mean(0) - marker_world(q_b).mean(0)))


def tool_angle_deg(q_a: FloatArray, q_b: FloatArray) -> float:
    """Angle (deg) between the tool orientations at two joint positions."""
    ra, rb = forward_kinematics(q_a)[:3, :3], forward_kinematics(q_b)[:3, :3]
    c = (float(np.trace(ra.T @ rb)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
