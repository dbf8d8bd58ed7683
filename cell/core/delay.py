"""Camera delay compensation: the image pose at the control tick, from an older frame (pure).

Beyond the thesis. A frame exposed at ``t_e`` reaches the control law ``d = t − t_e`` later:
the camera's delivery delay (readout and USB or GigE transfer; for the simulated camera its
render and ``delay_ms``), tracking, and the wait for the tick. Servoing on A(t_e) as if it
were A(t) puts that delay inside the loop the thesis analyses without one (Fig. 3.3's
latency blocks, eq. 3.31). With d = n·h and a perfect Jacobian each mode follows
``A_{k+1} = A_k + hGP·(r − A_{k−n})``: the stable range of hGP shrinks from (0, 2) at n = 0
to (0, 1) at n = 1 and about (0, 0.45) at n = 3, so the gains that
:func:`cell.core.control.check_stability` accepts (eq. 3.35 assumes n = 0) may ring or
diverge, and a ramp is tracked with the frame's age added to the loop's own lag.

**The predictor.** Each camera's block of the stacked pose (6 rows) is moved forward by the
joint motion since that camera's frame was exposed::

    Â_c(t) = A_c(t_e,c) + J_c·(q(t) − q(t_e,c))                   (eq. 3.15, per camera)

where q(t_e) is read from the robot driver's joint-state history (linear interpolation
between the samples, :func:`joints_at`) and J_c is camera c's 6×6 block of the Jacobian the
law uses. With J_est = J the loop then sees A(t) and is the delay-free loop of eq. 3.33.

**Why this form and not a Smith predictor.** A Smith predictor adds the output of a
delay-free model of the plant driven by the controller's own commands and subtracts the
same model's output delayed by a fixed d: here ``Â = A(t_e) + J·Σ dq_cmd`` over the last d.
That needs a model of everything between the command and the joints (the robot's servo
lag, 30 ms in the simulation, the ABB's cascaded axis controllers, the set-point limiter,
the EGM path) and one fixed delay for all frames. The joints are measured: the encoder
reading already contains whatever the robot did with the commands, and each frame's own
timestamps give its age, frame by frame and camera by camera, so delivery jitter and a
camera that delivers later than the other are compensated as they happen. The only model
left is J, which the cell has calibrated anyway. For an ideal robot and a constant delay the
two forms coincide.

Properties: standing still (Δq = 0) the prediction is the measurement, so the loop's fixed
point, the settle average and the arrival test are untouched; a frame of age 0 is
returned as it is; the prediction is linear in Δq; its error is (J − J_est)·Δq + O(|Δq|²),
so it is as good as the calibration over the short motion of one delay.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cell.core.errors import ConfigError

__all__ = ["joints_at", "predict_pose"]

FloatArray = NDArray[np.float64]
N_JOINTS = 6


def joints_at(times: ArrayLike, joints: ArrayLike, t: float) -> FloatArray:
    """The joint positions at time ``t``, from a history of joint readings.

    Args:
        times: reading times (n,), s, strictly increasing, on the cell clock.
        joints: the readings (n, 6), rad.
        t: when (s, same clock).

    Returns:
        q(t) (6,) rad: linear interpolation between the two readings around ``t``; before
        the first reading the first, after the last the last (the robot is taken to hold
        outside the history: it does before a move, which is when the oldest frames of a
        move were exposed).

    Raises:
        ConfigError: for an empty history or mismatched shapes.
    """
    ts = np.asarray(times, dtype=np.float64)
    qs = np.asarray(joints, dtype=np.float64)
    if ts.ndim != 1 or qs.shape != (ts.size, N_JOINTS) or ts.size == 0:
        raise ConfigError(
            f"a joint history needs n times and n×6 joints (n ≥ 1), got {list(ts.shape)} "
            f"and {list(qs.shape)}",
            key="joints",
        )
    if t <= ts[0]:
        first: FloatArray = qs[0].copy()
        return first
    if t >= ts[-1]:
        last: FloatArray = qs[-1].copy()
        return last
    i = int(np.searchsorted(ts, t, side="right"))  # ts[i-1] <= t < ts[i]
    w = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
    out: FloatArray = (1.0 - w) * qs[i - 1] + w * qs[i]
    return out


def predict_pose(measured: ArrayLike, jacobian: ArrayLike, dq: ArrayLike) -> FloatArray:
    """The stacked image pose moved forward by each camera's joint motion since exposure.

    Args:
        measured: the stacked affine pose A (6k,) of the frames the law would use, algebra
            coordinates against the reference image (:func:`cell.core.control.affine_pose`).
        jacobian: J (6k × 6), dA/dq in the same coordinates, per rad.
        dq: (k, 6) rad, row c the joint motion from camera c's frame's exposure to now,
            q(t) − q(t_e,c); or (6,) for one motion shared by every camera.

    Returns:
        Â (6k,): per camera c, rows 6c..6c+5, ``A_c + J_c·dq_c``.

    Raises:
        ConfigError: for shapes that do not match.
    """
    a = np.asarray(measured, dtype=np.float64)
    jac = np.asarray(jacobian, dtype=np.float64)
    d = np.asarray(dq, dtype=np.float64)
    n = a.size
    if a.ndim != 1 or n == 0 or n % 6 or jac.shape != (n, N_JOINTS):
        raise ConfigError(
            f"measured must be 6k long and the Jacobian 6k×6, got {list(a.shape)} and "
            f"{list(jac.shape)}",
            key="measured",
        )
    k = n // 6
    if d.shape == (N_JOINTS,):
        d = np.broadcast_to(d, (k, N_JOINTS))
    if d.shape != (k, N_JOINTS):
        raise ConfigError(
            f"dq must be (6,) or ({k}, 6) for {k} camera(s), got {list(d.shape)}", key="dq"
        )
    # One 6×6 block per camera, as a batched product (k, 6, 6) @ (k, 6, 1).
    moved = np.matmul(jac.reshape(k, 6, N_JOINTS), d[:, :, None]).reshape(n)
    out: FloatArray = a + moved
    return out
