"""Settling on a goal under pixel noise: the averaging gain and the arrival test (pure).

After the reference trajectory has ended the servo holds the marker on its goal, and every
new frame is one more noisy look at where it is. With 0.2 px per dot and a 13 px marker,
one frame reads the tool's orientation to about 1.2° (60° stereo at 2.8 m); a constant
settle gain k keeps √(k·T_frame/2) of that, 0.17° at 1.2/s, however long it settles.

1. **Averaging** (:func:`averaging_gain`). After the trajectory the law's gain falls as
   ``k/(1 + k·t)``: the loop then holds the mean of every frame since the trajectory ended
   (Robbins–Monro), and its noise falls as σ/√N. The loop's own response, not a model,
   carries each frame's reading to where the arm is now. (Steering on frames moved by J
   instead does worse: at a pose 13° from calibration ‖J⁺_est·J − I‖ reads 0.8, and any
   motion the noise causes then biases the average.)

2. **Arrival** (:class:`SettleWindow`, :class:`ArrivalCriterion`). Arrived once ``settle_s``
   has passed since the trajectory ended and the joint correction that the frames of the
   last ``settle_s`` still ask for, ``d = J⁺_W·ê``, is within its own standard error: with
   ``z = √N·ê/σ`` and ``B = √N·J/σ`` per camera, ``‖B·(BᵀB)⁻¹·Bᵀ·z‖²`` is χ² with 6 degrees
   of freedom when the marker sits on its goal, and is compared with that distribution's
   ``confidence`` quantile. σ is the noise calibration measured; no pixel constant is
   involved. An optional ``converge_px`` stays as the user's own bound on the window's mean
   dot displacement.

The precision this buys (thesis §3.4 weighting, propagated): one frame of all cameras reads
the joints to ``Cov(q) = (Jᵀ·diag(σ⁻²)·J)⁻¹`` (:func:`pose_covariance`), N frames to
Cov(q)/N, so the settle time trades for precision as 1/√settle_s. The taught target, itself
an average of ``teach_frames`` frames, adds its own Cov(q)/N_teach.

Usage in the loop, after the trajectory (t_s = time since its end)::

    dq = law.step(...) · averaging_gain(t_s, k)     # k = the settle law's gain, 1/s
    for each camera c with a new frame: window.add(c, t, e_c, q_cmd)
    verdict = criterion.decide(t_s, window, q_cmd, residual_px)
"""

from __future__ import annotations

import collections
import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from cell.core.errors import ConfigError

__all__ = [
    "ArrivalCriterion",
    "ArrivalVerdict",
    "SettleWindow",
    "averaging_gain",
    "chi2_quantile",
    "dot_noise_px",
    "pose_covariance",
    "precision_frames",
    "systematic_floor",
]

FloatArray = NDArray[np.float64]
N_JOINTS = 6
# The settle's averaging gain falls as AVERAGING_STRENGTH/t (averaging_gain: why 2).
AVERAGING_STRENGTH = 2.0


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of the χ² distribution with ``dof`` degrees of freedom.

    Raises:
        ConfigError: for p outside (0, 1) or dof < 1.
    """
    if not 0.0 < p < 1.0:
        raise ConfigError("a confidence must lie in (0, 1)", key="confidence")
    if dof < 1:
        raise ConfigError("χ² needs at least one degree of freedom", key="dof")
    return _chi2_ppf(float(p), int(dof))


@functools.lru_cache(maxsize=64)
def _chi2_ppf(p: float, dof: int) -> float:
    # scipy's ppf takes 0.25 ms; the settle asks for the same bound at every tick
    return float(chi2.ppf(p, dof))


def dot_noise_px(sigma: ArrayLike) -> FloatArray:
    """Per camera, the noise σ (px) of one dot's coordinate implied by the mode noise σ (6k).

    A marker of n = 4 dots: the translation modes are the dots' mean, so their σ is the
    dots' σ over √4.
    """
    s = _sigma(sigma)
    return np.asarray(2.0 * 0.5 * (s[0::6] + s[1::6]), dtype=np.float64)


def systematic_floor(reference_points: ArrayLike, accuracy_px: float) -> FloatArray:
    """Per-mode error (6k) of the tracker that does not flicker, so no averaging removes it.

    ``accuracy_px`` for the translations and ``accuracy_px`` over each marker image's RMS
    radius (px) for the dimensionless modes; ``reference_points`` is (k, N, 2) px. The same
    floor bounds the noise σ that weights J⁺_W (still frames show only the temporal noise).
    """
    ref = np.asarray(reference_points, dtype=np.float64)
    if ref.ndim != 3 or ref.shape[2] != 2 or ref.shape[0] == 0:
        raise ConfigError("the reference must be (k, N, 2) points", key="reference")
    if not (math.isfinite(accuracy_px) and accuracy_px > 0.0):
        raise ConfigError("the tracker accuracy must be > 0 px", key="accuracy_px")
    out = []
    for pts in ref:
        radius = float(np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1))))
        lin = accuracy_px / max(radius, 1.0)
        out.extend([accuracy_px, accuracy_px, lin, lin, lin, lin])
    return np.asarray(out, dtype=np.float64)


def pose_covariance(jacobian: ArrayLike, sigma: ArrayLike, frames: float = 1.0) -> FloatArray:
    """Cov(q) (6×6, rad²) of the joints that the weighted pseudo-inverse reads from
    ``frames`` averaged frames, with independent mode noise σ (6k)."""
    j = _jacobian(jacobian)
    s = _sigma(sigma)
    if s.shape != (j.shape[0],):
        raise ConfigError(f"sigma needs {j.shape[0]} entries", key="sigma")
    b = j / s[:, None]
    return np.asarray(np.linalg.pinv(b.T @ b) / max(frames, 1e-12), dtype=np.float64)


def precision_frames(jacobian: ArrayLike, sigma: ArrayLike, sd_rad: float) -> float:
    """Frames of every camera whose average reads each joint to ``sd_rad`` (rad).

    One frame reads joint i to ``√Cov(q)ᵢᵢ`` (:func:`pose_covariance`), N averaged frames
    to that over √N, so N = max_i Cov(q)ᵢᵢ / sd². The settle holds the mean of every frame
    since the trajectory ended (:func:`averaging_gain`), so this many frames after it the
    arm stands that precisely on the goal its frames read; the taught target's own error,
    an average of its frames, adds to it.

    Raises:
        ConfigError: for a non-positive ``sd_rad``.
    """
    if not (math.isfinite(sd_rad) and sd_rad > 0.0):
        raise ConfigError("the settle precision must be > 0", key="control.settle_sd_deg")
    return float(np.max(np.diag(pose_covariance(jacobian, sigma)))) / sd_rad**2


def averaging_gain(
    settled_s: float, gain_per_s: float, strength: float = AVERAGING_STRENGTH
) -> float:
    """Scale (0, 1] for the settle law's gain ``settled_s`` after the trajectory ended.

    ``a / (a + k·t)`` for a law of gain k (1/s) and ``strength`` a: the loop's gain
    ``a·k / (a + k·t)`` falls as a/t, a stochastic approximation (Robbins–Monro) whose
    pixel noise falls as 1/√t instead of levelling off at a constant gain's √(k·T_frame/2)
    of one frame's. With a = 1 a loop whose response is exact holds the mean of every frame
    since the trajectory ended; but J_est is not exact away from its calibration pose, and a
    mode the loop corrects at λ times the rate (λ an eigenvalue of J⁺_W·J) forgets the
    trajectory's end offset only as (1 + k·t)^(−a·λ), and slower than its noise averages
    (1/√t) where a·λ < ½. On cameras 30° apart at 3.5 m, λ reads 0.64 at a goal 13° from
    the calibration pose: with a = 1 the tool sat 1.2 mm off after 11 s. a = 2 keeps a·λ
    above 1 down to λ = ½ and costs an exact mode a²/(2a − 1) = 4/3 of the variance (15 %
    in standard deviation) (:data:`AVERAGING_STRENGTH`). No model is involved: the loop's
    own response, not J, moves each frame's reading to where the arm is now.

    Raises:
        ConfigError: for a negative time or a non-positive gain or strength.
    """
    if not (math.isfinite(settled_s) and settled_s >= 0.0):
        raise ConfigError("the settle time must be ≥ 0 s", key="settled_s")
    if not (math.isfinite(gain_per_s) and gain_per_s > 0.0):
        raise ConfigError("the settle gain must be > 0 per s", key="gain_per_s")
    if not (math.isfinite(strength) and strength > 0.0):
        raise ConfigError("the averaging strength must be > 0", key="strength")
    return strength / (strength + gain_per_s * settled_s)


@dataclass(frozen=True)
class _Sample:
    t: float
    error: FloatArray  # (6,) e = A* − A for one camera
    q: FloatArray  # (6,) joint set-point at the frame (rad)


class SettleWindow:
    """The frames of the last ``window_s``, per camera, for the arrival test.

    Each camera's frames are kept with the joint set-point they were seen at; moved to the
    current set-point by J (``ê_c(q) = mean_i(e_i,c − J_c·(q − q_i))``), their mean is the
    affine error the window reads now, with noise σ_c/√N_c. The settling arm moves only by
    noise-sized steps, so J's error over them does not matter.

    Args:
        jacobian: J (6k × 6) of the cameras in use, affine modes per rad.
        sigma: (6k,) per-mode noise σ of one frame (calibration).
        window_s: how far back frames count (s); older ones are dropped.
        floor: (6k,) per-mode error that does not average away (:func:`systematic_floor`);
            the mean's standard error is ``√(σ²/N + floor²)``. None: zero.

    Raises:
        ConfigError: for mismatched shapes, non-positive σ or window.
    """

    def __init__(
        self,
        jacobian: ArrayLike,
        sigma: ArrayLike,
        window_s: float,
        floor: ArrayLike | None = None,
    ) -> None:
        self.jacobian = _jacobian(jacobian)
        self.sigma = _sigma(sigma)
        if self.sigma.shape != (self.jacobian.shape[0],):
            raise ConfigError(f"sigma needs {self.jacobian.shape[0]} entries", key="sigma")
        fl = np.zeros_like(self.sigma) if floor is None else np.asarray(floor, np.float64)
        if fl.shape != self.sigma.shape or not (np.isfinite(fl).all() and (fl >= 0).all()):
            raise ConfigError(f"floor needs {self.sigma.size} entries ≥ 0", key="floor")
        self.floor = fl
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ConfigError("the settle window must be a positive time (s)", key="settle_s")
        self.window_s = float(window_s)
        self.k = self.jacobian.shape[0] // 6
        self._samples: list[collections.deque[_Sample]] = [
            collections.deque() for _ in range(self.k)
        ]
        # per camera, the window's sums of errors and of joints: the estimate at every
        # tick then costs the same whatever the window holds
        self._sum_e = np.zeros((self.k, 6))
        self._sum_q = np.zeros((self.k, N_JOINTS))
        self._adds = [0] * self.k
        self._sd_for: tuple[tuple[int, ...], FloatArray] | None = None

    def add(self, camera: int, t: float, error: ArrayLike, q: ArrayLike) -> None:
        """One new frame of camera ``camera`` at time ``t`` (s): its error e = A* − A (6,)
        and the joint set-point q (6, rad) it was seen at."""
        if not 0 <= camera < self.k:
            raise ConfigError(f"camera index {camera} outside 0..{self.k - 1}", key="camera")
        e = np.asarray(error, dtype=np.float64).reshape(6)
        qq = np.asarray(q, dtype=np.float64).reshape(N_JOINTS)
        if not (np.isfinite(e).all() and np.isfinite(qq).all()):
            raise ConfigError("a settle sample contains NaN or infinite values", key="error")
        window = self._samples[camera]
        window.append(_Sample(float(t), e, qq))
        self._sum_e[camera] += e
        self._sum_q[camera] += qq
        while window and window[0].t <= t - self.window_s:
            old = window.popleft()
            self._sum_e[camera] -= old.error
            self._sum_q[camera] -= old.q
        self._adds[camera] += 1
        if len(window) == 1 or self._adds[camera] % 256 == 0:  # no rounding builds up
            self._sum_e[camera] = np.sum([s.error for s in window], axis=0)
            self._sum_q[camera] = np.sum([s.q for s in window], axis=0)

    def clear(self) -> None:
        """Forget every frame (the cameras in use changed)."""
        for w in self._samples:
            w.clear()
        self._sum_e[:] = 0.0
        self._sum_q[:] = 0.0

    @property
    def counts(self) -> NDArray[np.int64]:
        """Frames in the window per camera."""
        return np.array([len(w) for w in self._samples], dtype=np.int64)

    def estimate(self, q: ArrayLike) -> FloatArray:
        """ê(q) (6k): each camera's mean error, moved to joints ``q`` by J (zero for a
        camera with no frame yet)."""
        qq = np.asarray(q, dtype=np.float64).reshape(N_JOINTS)
        out = np.zeros(6 * self.k)
        for c, window in enumerate(self._samples):
            if not window:
                continue
            e = self._sum_e[c] / len(window)
            q_mean = self._sum_q[c] / len(window)
            out[6 * c : 6 * c + 6] = e - self.jacobian[6 * c : 6 * c + 6] @ (qq - q_mean)
        return out

    def statistic(self, q: ArrayLike) -> float:
        """χ² (6 dof when arrived) of the joint correction ê asks for, against its noise.

        With ``z = ê/s`` and ``B = J/s`` for the mean's standard error
        ``s = √(σ²/N + floor²)`` (per mode), ``‖B·(BᵀB)⁻¹·Bᵀ·z‖²``.
        """
        n = np.repeat(self.counts.astype(np.float64), 6)
        if not (n > 0).all():
            return math.inf
        root = 1.0 / self._standard_error(n)
        z = root * self.estimate(q)
        b = root[:, None] * self.jacobian
        coef, *_ = np.linalg.lstsq(b, z, rcond=None)
        fitted = b @ coef
        return float(fitted @ fitted)

    def correction_sd(self) -> FloatArray:
        """Standard deviation (6, rad) of each joint's correction read from the window."""
        counts = tuple(int(c) for c in np.maximum(self.counts, 1))
        if self._sd_for is None or self._sd_for[0] != counts:
            # it depends on the frame counts only, which a full window keeps for a while
            n = np.repeat(np.array(counts, dtype=np.float64), 6)
            b = self.jacobian / self._standard_error(n)[:, None]
            sd = np.asarray(np.sqrt(np.diag(np.linalg.pinv(b.T @ b))), dtype=np.float64)
            self._sd_for = (counts, sd)
        return self._sd_for[1].copy()

    def _standard_error(self, n: FloatArray) -> FloatArray:
        return np.asarray(np.sqrt(self.sigma**2 / n + self.floor**2), dtype=np.float64)

    def noise_px(self) -> float:
        """The RMS (px) that the window's mean dot displacement reads from noise alone."""
        n = np.maximum(self.counts, 1).astype(np.float64)
        return float(np.sqrt(np.mean(2.0 * dot_noise_px(self.sigma) ** 2 / n)))


@dataclass(frozen=True)
class ArrivalVerdict:
    """One arrival check.

    Attributes:
        arrived: settled on the goal.
        statistic: χ² of the correction still to make against its covariance (6 dof).
        bound: the χ² quantile it is compared with.
        frames: the fewest frames of any camera in the settle window.
        residual_px: the mean dot displacement from the goal over settle_s, RMS (px).
        noise_px: what ``residual_px`` reads from pixel noise alone (px).
        correction_sd_rad: the largest joint's standard deviation after averaging (rad).
        reason: why not arrived (empty when arrived).
    """

    arrived: bool
    statistic: float
    bound: float
    frames: int
    residual_px: float
    noise_px: float
    correction_sd_rad: float
    reason: str = ""


@dataclass(frozen=True)
class ArrivalCriterion:
    """When a settling servo has arrived.

    Attributes:
        settle_s: the least time after the trajectory before arrival (s); the precision
            improves as 1/√settle_s.
        confidence: the χ² quantile (0.99: a marker sitting on its goal passes 99 % of
            checks).
        converge_px: optional user bound on the mean dot displacement over settle_s (px); None
            leaves arrival to the noise.
        min_frames: fewest frames per camera before any verdict.
        precision_frames: frames per camera since the trajectory ended before arrival
            (:func:`precision_frames`): past ``settle_s``, the settle goes on until the
            average reads the joints that precisely, or ``max_s`` has passed.
        max_s: the longest ``precision_frames`` keeps a settle going (s).
    """

    settle_s: float
    confidence: float = 0.99
    converge_px: float | None = None
    min_frames: int = 3
    precision_frames: float = 0.0
    max_s: float = math.inf

    def __post_init__(self) -> None:
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0.0):
            raise ConfigError("control.settle_s must be ≥ 0 s", key="control.settle_s")
        if self.converge_px is not None and not self.converge_px > 0.0:
            raise ConfigError("control.converge_px must be > 0 px", key="control.converge_px")
        if self.min_frames < 1:
            raise ConfigError("min_frames must be ≥ 1", key="min_frames")
        if not (self.precision_frames >= 0.0 and self.max_s > 0.0):
            raise ConfigError(
                "precision_frames must be ≥ 0 and max_s > 0 s", key="control.settle_max_s"
            )
        chi2_quantile(self.confidence, N_JOINTS)  # checks the confidence

    @property
    def bound(self) -> float:
        """The χ² bound (6 dof) at the configured confidence."""
        return chi2_quantile(self.confidence, N_JOINTS)

    def decide(
        self,
        settled_s: float,
        window: SettleWindow,
        q: ArrayLike,
        residual_px: float,
        averaged: int | None = None,
    ) -> ArrivalVerdict:
        """Check arrival ``settled_s`` seconds after the trajectory ended.

        Args:
            settled_s: time since the trajectory's end (s).
            window: the settle window, up to date.
            q: the current joint set-point (rad).
            residual_px: the mean dot displacement from the goal over settle_s, RMS (px).
            averaged: the fewest frames of any camera since the trajectory ended (what the
                settle has averaged); None: the window's.
        """
        frames = int(window.counts.min()) if window.k else 0
        stat = window.statistic(q) if frames >= self.min_frames else math.inf
        bound = self.bound
        noise = window.noise_px()
        sd = float(window.correction_sd().max())
        reason = ""
        seen = frames if averaged is None else averaged
        if settled_s < self.settle_s:
            reason = f"settling for {settled_s:.2f} of {self.settle_s:g} s"
        elif seen < self.precision_frames and settled_s < self.max_s:
            reason = (
                f"averaging {seen} of {math.ceil(self.precision_frames)} frames for the "
                "settle's precision"
            )
        elif frames < self.min_frames:
            reason = f"only {frames} frames in the settle window"
        elif not stat <= bound:
            reason = (
                f"the correction still asked for is {math.sqrt(stat):.1f} standard errors "
                f"(bound {math.sqrt(bound):.1f})"
            )
        elif self.converge_px is not None and not residual_px < self.converge_px:
            reason = (
                f"residual {residual_px:.3f} px above control.converge_px "
                f"{self.converge_px:g} px (the noise alone reads {noise:.3f} px)"
            )
        return ArrivalVerdict(
            arrived=not reason,
            statistic=stat,
            bound=bound,
            frames=frames,
            residual_px=residual_px,
            noise_px=noise,
            correction_sd_rad=sd,
            reason=reason,
        )


def _jacobian(jacobian: ArrayLike) -> FloatArray:
    j = np.asarray(jacobian, dtype=np.float64)
    if j.ndim != 2 or j.shape[1] != N_JOINTS or j.shape[0] == 0 or j.shape[0] % 6:
        raise ConfigError("the Jacobian must be (6k, 6)", key="jacobian", shape=list(j.shape))
    if not np.isfinite(j).all():
        raise ConfigError("the Jacobian contains NaN or infinite values", key="jacobian")
    return j


def _sigma(sigma: ArrayLike) -> FloatArray:
    s = np.asarray(sigma, dtype=np.float64)
    if s.ndim != 1 or s.size == 0 or s.size % 6 or not (np.isfinite(s).all() and (s > 0).all()):
        raise ConfigError("sigma must hold 6k positive, finite noise levels", key="sigma")
    return s
