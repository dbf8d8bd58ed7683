"""The arm's motion and the physics steps of the simulated cell.

pybullet ignores a URDF's speed and acceleration limits, so the arm is driven
kinematically: :class:`~drivers.sim.motion.JointServo` moves the joints within the limits
at the physics rate, and each step writes them into pybullet; dice and clutter are
ordinary rigid bodies. Between two physics steps the arm can be *presented* where the
servo puts it at the requested time (linear within the step), so cameras and ground
truth see the arm at exactly the times asked for.

:class:`Physics` is not locked; its world calls it under the world's lock.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pybullet as p

from cell.core.errors import LimitViolation
from cell.core.types import FloatArray
from drivers.sim import model
from drivers.sim.bodies import Bodies
from drivers.sim.config import RobotConfig
from drivers.sim.gripper import Gripper
from drivers.sim.motion import JointServo, PointToPoint
from drivers.sim.timing import DT


class Physics:
    """The arm's servo and trajectory, the fingers, and the 240 Hz physics steps.

    ``steps`` counts the physics steps done: the physics grid's time is ``steps * DT``.

    Args:
        world: the bodies.
        params: the arm's parameter table (home pose, limits).
        robot: the scene's robot section (motion mode, time constant, acceleration).
        gripper: the fingers, moved with each step.
    """

    def __init__(
        self, world: Bodies, params: model.ArmParameters, robot: RobotConfig, gripper: Gripper
    ) -> None:
        self._w = world
        self._params = params
        self.gripper = gripper
        amax = (
            np.radians(robot.max_accel_deg_s2)
            if robot.max_accel_deg_s2 is not None
            else params.max_accel
        )
        self.servo = JointServo(
            params.home, params.max_speed, amax, robot.time_constant_s, DT, robot.motion
        )
        self.trajectory: PointToPoint | None = None
        self.steps = 0
        self._presented: float | None = None  # the time the arm is shown at, off the grid
        # what apply() last wrote: the arm is kinematic, so pybullet holds exactly this
        self._q = self.servo.q.copy()
        self._dq = np.zeros(6)
        self.apply(self.servo.q, np.zeros(6))

    @property
    def instant(self) -> bool:
        """Whether the joints jump to their set-points (``instant`` motion)."""
        return self.servo.mode == "instant"

    @property
    def moving(self) -> bool:
        """Whether the arm is in motion or has a set-point it has not reached."""
        return not (self.trajectory is None and self.servo.settled)

    def apply(self, q: FloatArray, dq: FloatArray) -> None:
        """Write arm joints ``q`` (rad), ``dq`` (rad/s) and the fingers into pybullet."""
        cid, rob = self._w.cid, self._w.robot
        for k, j in enumerate(rob.arm):
            p.resetJointState(rob.body, j, float(q[k]), float(dq[k]), physicsClientId=cid)
        for j in rob.fingers:
            p.resetJointState(rob.body, j, self.gripper.position, 0.0, physicsClientId=cid)
        self._q = np.array(q, dtype=float)
        self._dq = np.array(dq, dtype=float)
        self._w.marker.state = "dirty"

    def joint_state(self) -> tuple[FloatArray, FloatArray]:
        """Arm joint positions (rad) and velocities (rad/s) as pybullet has them now.

        The arm is kinematic: every change of its joints goes through :meth:`apply`, so
        this is what that wrote, without a call into pybullet (the control loop reads the
        joints at every tick).
        """
        return self._q.copy(), self._dq.copy()

    def validate(self, q: Any, what: str) -> FloatArray:
        """``q`` as 6 joint angles (rad) within the limits; raises ``LimitViolation``."""
        arr = np.asarray(q, dtype=float)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            raise LimitViolation(
                f"{what}: needs 6 finite joint angles in rad, got {q!r}",
                joints=np.asarray(q).tolist() if np.size(q) < 32 else None,
            )
        lo, hi = self._params.limits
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

    # --- commands (``q`` already validated) ---------------------------------------

    def teleport(self, q: FloatArray) -> None:
        """Put the arm at ``q`` (rad) at rest, set-point there too; a held object follows."""
        self.trajectory = None
        self.servo.reset(q)
        self.apply(q, np.zeros(6))
        self._presented = None
        self.gripper.carry()

    def command(self, q: FloatArray) -> None:
        """Set the servo's set-point to ``q`` (rad); the arm follows as physics steps."""
        self.trajectory = None
        self.servo.target = q.copy()

    def start_move(self, q: FloatArray, duration: float) -> float:
        """Start a point-to-point move to ``q`` (rad); returns its duration (s), at least
        ``duration``, longer when the speed or acceleration limits ask for it."""
        q0 = self.servo.q.copy()
        t_min = PointToPoint.min_duration(q - q0, self.servo.vmax, self.servo.amax)
        dur = max(float(duration), t_min)
        if self.instant:
            self.trajectory = None
            self.servo.target = q.copy()
        else:
            self.trajectory = PointToPoint(q0, q.copy(), self.steps * DT, dur)
        return dur

    def move_done(self) -> bool:
        """Whether the current move (or set-point) has been reached and the arm rests."""
        traj_done = self.trajectory is None or self.trajectory.done(self.steps * DT)
        if self.trajectory is not None and traj_done:
            self.servo.target = self.trajectory.q1.copy()
        return traj_done and self.servo.settled

    def halt(self) -> None:
        """Brake at full deceleration and hold where the arm comes to rest."""
        self.trajectory = None
        self.servo.target = self.servo.stopping_point()

    # --- stepping -----------------------------------------------------------------

    def step(self) -> None:
        """One physics step of ``DT``: servo, fingers, then pybullet's rigid bodies."""
        if self.trajectory is not None:
            self.servo.target = self.trajectory.at((self.steps + 1) * DT)
        self.servo.step()
        self.gripper.advance(DT)
        v = self.servo.dq
        rob = self._w.robot
        p.setJointMotorControlArray(
            rob.body,
            rob.arm,
            p.VELOCITY_CONTROL,
            targetVelocities=v.tolist(),
            forces=[1e5] * 6,
            physicsClientId=self._w.cid,
        )
        p.stepSimulation(physicsClientId=self._w.cid)
        self.apply(self.servo.q, v)
        self.steps += 1

    def settle(self, n: int) -> None:
        """Step the rigid bodies ``n`` times, the arm held where it is; the grid stays."""
        for _ in range(n):
            p.stepSimulation(physicsClientId=self._w.cid)
        self.apply(self.servo.q, np.zeros(6))

    def restore_grid(self) -> None:
        """Put the arm back at the last physics step if it was presented in between."""
        if self._presented is not None:
            self.apply(self.servo.q, self.servo.dq)
            self._presented = None

    def present(self, t: float) -> None:
        """Show the arm at time ``t`` (s), which lies in the step after the grid's time."""
        frac = (t - self.steps * DT) / DT
        if frac <= 1e-9:
            self.restore_grid()
            return
        if self._presented == t:
            return
        ahead = copy.deepcopy(self.servo)
        if self.trajectory is not None:
            ahead.target = self.trajectory.at((self.steps + 1) * DT)
        ahead.step()
        q = self.servo.q + frac * (ahead.q - self.servo.q)
        self.apply(q, ahead.dq)
        self._presented = t
