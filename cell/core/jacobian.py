"""The image Jacobian: test-movement calibration, noise weighting, diagnostics (thesis §3.4).

The Jacobian J (6k × 6) maps a small joint displacement dq (rad) to the change dA of the
stacked affine pose (6k, camera by camera, in :func:`cell.core.control.affine_pose` coordinates):
``dA ≈ J·dq`` (eq. 3.15, 3.17). Nothing here knows the cameras or the kinematics; J is
measured by moving each joint a little and looking.

Workflow. The runtime owns the robot; this module only plans and estimates::

    plan  = CalibrationPlan()                      # 3° per joint, central differences
    stops = plan.stops(q0, lower, upper)           # LimitViolation if a stop leaves the limits
    samples = []
    for stop in stops:                             # start pose, +3° J1, start, −3° J1, start, …
        move to stop.q, stand still, record stop.frames affine poses (each 6k)
        samples.append(np.stack(poses))            # (stop.frames, 6k)
    est = estimate_from_stops(stops, samples)      # JacobianEstimate
    est.pinv                                       # J⁺_W = (W·J)⁺·W, 6 × 6k, for the controller
    est.diagnostics.warnings                       # named extrinsic-degeneracy warnings
    text = json.dumps(est.to_dict()); JacobianEstimate.from_dict(json.loads(text))

Weighting. The six affine modes have different units and noise (translations in pixels,
the rest dimensionless), so each row of J is scaled by the inverse of that mode's noise σ,
measured from the frames taken while the robot stands still at each stop:
``W = diag(1/σ)`` and ``J⁺_W = (W·J)⁺·W``, the best linear unbiased inverse under that noise.
Without it the translation rows drown the others and stereo does worse than mono.

Diagnostics (all on W·J, i.e. in units of noise σ per rad):

- singular values, condition number and numerical rank;
- per joint: signal-to-noise of its test movement, and the resolution (rad) with which one
  frame determines that joint when all six are unknown;
- per mode: signal-to-noise per rad (how strongly any joint moves it);
- per camera, ``tilt_sensitivity = ‖J[shear rows]‖ / ‖J[rotation row]‖`` (dimensionless,
  roughly 1.2·tan of the angle between the camera's optical axis and the marker normal): a
  camera nearly parallel to the marker plane sees the two out-of-plane tilts only to second
  order, and its block drops from rank 6 to 4 (thesis §3.4.1, [DC00] extrinsic degeneracy);
- per camera pair, ``stereo_angle_deg``, the largest principal angle between the joint-space
  row spaces of the two cameras' translation rows: near 0 when the cameras look along nearly
  the same direction and the second camera adds no depth (thesis §3.4.2, §5.2).

Errors::

    CellError
     ├── ConfigError              malformed plan, samples or stored estimate (key named)
     ├── LimitViolation           a planned stop outside the joint limits (joint named)
     └── JacobianIllConditioned   test movements that do not span joint space
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cell.core.errors import ConfigError, JacobianIllConditioned, LimitViolation
from cell.core.lie import MODE_NAMES

__all__ = [
    "CalibrationPlan",
    "CalibrationStop",
    "DiagnosticWarning",
    "JacobianDiagnostics",
    "JacobianEstimate",
    "estimate_from_stops",
    "estimate_jacobian",
    "mode_label",
    "noise_sigma",
    "weighted_pinv",
]

FloatArray = NDArray[np.float64]
N_JOINTS = 6
DEFAULT_STEP_DEG = 3.0
SCHEMA_VERSION = 1

Weighting = Literal["noise", "none"]

# Noise floors per mode, so that a noise-free measurement (simulation without noise, or a
# mode that never flickers) does not give an infinite weight: 1e-4 px for translations,
# and for the dimensionless modes about 1e-4 px over a 50 px marker radius.
SIGMA_FLOOR: tuple[float, ...] = (1e-4, 1e-4, 2e-6, 2e-6, 2e-6, 2e-6)

# Warning thresholds (see the module docstring for what each figure means).
# Thesis §4.2.2: a single camera 11° off the marker normal went unstable, 22.5° was fine.
# The limit sits at about 16° (1.2·tan 16°); the simulated cell reads 0.30 at 11° (whose
# servo then misses the 0.2° orientation target) and 0.56 at 22.5°.
TILT_SENSITIVITY_MIN = 0.35
# Thesis §4.2.3: stereo was stable for cameras 15°–90° apart; 15° apart reads about 9° here.
STEREO_ANGLE_MIN_DEG = 6.0
CONDITION_MAX = 1e3
RANK_RTOL = 1e-3
TEST_MOVEMENT_SNR_MIN = 10.0


def mode_label(index: int) -> str:
    """Human name of stacked mode ``index``: ``"camera 1 rotation"`` (cameras count from 0)."""
    return f"camera {index // 6} {MODE_NAMES[index % 6]}"


# --- the plan ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CalibrationStop:
    """One place the robot stands still during calibration.

    Attributes:
        q: joint target in rad.
        frames: how many frames to record there, standing still.
        movement: index of the test movement this stop belongs to, or None for the start
            pose q0 (visited first and again after every test movement).
        dq: the planned displacement from q0 in rad (zeros at the start pose).
    """

    q: FloatArray
    frames: int
    movement: int | None
    dq: FloatArray


@dataclass(frozen=True)
class CalibrationPlan:
    """Test movements for estimating J (thesis §3.4.1, §4.2.1).

    Attributes:
        steps_deg: test-movement step k_i per joint in degrees (default 3° each).
        central: visit +k and −k (central differences, second-order accurate) rather than
            only +k (the thesis's one-sided steps).
        directions: optional n×6 joint displacements in degrees, n ≥ 6 and of rank 6,
            used instead of the per-joint steps ("arbitrary linearly independent
            directions"); ``central`` applies to them too.
        frames: frames averaged per measurement while standing still (N).
        start_frames: frames recorded at the first visit of the start pose; they also feed
            the noise estimate.
    """

    steps_deg: tuple[float, ...] = (DEFAULT_STEP_DEG,) * N_JOINTS
    central: bool = True
    directions: tuple[tuple[float, ...], ...] | None = None
    frames: int = 5
    start_frames: int = 20

    def __post_init__(self) -> None:
        steps = np.asarray(self.steps_deg, dtype=np.float64)
        if steps.shape != (N_JOINTS,) or not np.isfinite(steps).all() or np.any(steps == 0.0):
            raise ConfigError(
                "calibration.steps_deg needs six finite, non-zero steps in degrees",
                key="calibration.steps_deg",
                value=list(map(float, np.ravel(steps))),
            )
        if self.directions is not None:
            d = np.asarray(self.directions, dtype=np.float64)
            if d.ndim != 2 or d.shape[1] != N_JOINTS or d.shape[0] < N_JOINTS:
                raise ConfigError(
                    "calibration.directions must be n×6 joint displacements with n ≥ 6",
                    key="calibration.directions",
                    shape=list(d.shape),
                )
            if not np.isfinite(d).all() or np.linalg.matrix_rank(d) < N_JOINTS:
                raise ConfigError(
                    "calibration.directions must be finite and span all six joints (rank 6)",
                    key="calibration.directions",
                )
        if self.frames < 1:
            raise ConfigError(
                "calibration.frames must be at least 1", key="calibration.frames", value=self.frames
            )
        if self.start_frames < 1:
            raise ConfigError(
                "calibration.start_frames must be at least 1",
                key="calibration.start_frames",
                value=self.start_frames,
            )

    @classmethod
    def with_step(cls, step_deg: float, **kw: Any) -> CalibrationPlan:
        """The same step for every joint."""
        return cls(steps_deg=(float(step_deg),) * N_JOINTS, **kw)

    def movements(self) -> FloatArray:
        """The test movements as joint displacements from q0, (n, 6) in rad."""
        if self.directions is not None:
            base = np.radians(np.asarray(self.directions, dtype=np.float64))
        else:
            base = np.diag(np.radians(np.asarray(self.steps_deg, dtype=np.float64)))
        if not self.central:
            return base
        out = np.empty((2 * base.shape[0], N_JOINTS))
        out[0::2] = base
        out[1::2] = -base
        return out

    def stops(self, q0: ArrayLike, lower: ArrayLike, upper: ArrayLike) -> list[CalibrationStop]:
        """Every stop to visit, in order: q0, then each test movement followed by q0 again.

        Args:
            q0: the start (calibration) pose in rad.
            lower, upper: joint limits in rad.

        Raises:
            LimitViolation: if q0 or any test stop is outside the limits; the message names
                the joint (J1..J6), the stop and the limit.
            ConfigError: for arrays of the wrong shape.
        """
        q0a = _joint_vector(q0, "q0")
        lo, hi = _joint_vector(lower, "lower"), _joint_vector(upper, "upper")
        _check_limits(q0a, lo, hi, "the start pose")
        zeros = np.zeros(N_JOINTS)
        out = [
            CalibrationStop(
                q=q0a.copy(), frames=max(self.start_frames, self.frames), movement=None, dq=zeros
            )
        ]
        for m, dq in enumerate(self.movements()):
            target = q0a + dq
            _check_limits(target, lo, hi, f"test movement {m}")
            out.append(CalibrationStop(q=target, frames=self.frames, movement=m, dq=dq.copy()))
            out.append(CalibrationStop(q=q0a.copy(), frames=self.frames, movement=None, dq=zeros))
        return out


def _check_limits(q: FloatArray, lo: FloatArray, hi: FloatArray, what: str) -> None:
    for j in range(N_JOINTS):
        for bound, name, bad in ((lo[j], "lower", q[j] < lo[j]), (hi[j], "upper", q[j] > hi[j])):
            if bad:
                raise LimitViolation(
                    f"Calibration refused: {what} puts J{j + 1} at {math.degrees(q[j]):.2f}°, "
                    f"beyond its {name} limit of {math.degrees(bound):.2f}°.",
                    joint=f"J{j + 1}",
                    limit=name,
                    target_deg=math.degrees(q[j]),
                    limit_deg=math.degrees(bound),
                )


# --- the estimate --------------------------------------------------------------------------


@dataclass(frozen=True)
class DiagnosticWarning:
    """A named finding about a Jacobian, for an operator.

    Attributes:
        code: stable name, e.g. ``CAMERA_FACING_MARKER``, ``CAMERAS_PARALLEL``.
        message: one sentence.
        details: the figures behind it (JSON-serialisable).
    """

    code: str
    message: str
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"code": self.code, "message": self.message, "details": dict(self.details)}


@dataclass(frozen=True, eq=False)
class JacobianDiagnostics:
    """How well a Jacobian determines the joints; see the module docstring for the figures.

    Attributes:
        singular_values: of W·J, descending (σ-units per rad).
        condition_number: of W·J (inf if rank-deficient).
        rank: singular values above ``RANK_RTOL`` × the largest.
        joint_snr: calibration signal-to-noise per joint, ‖W·J·e_i‖·√(Σ dq_i²) over the
            test movements (per frame; averaging N frames multiplies it by √N).
        joint_resolution_rad: per joint, the standard deviation of that joint as read from
            one frame with all six unknown, √diag((WJ)ᵀWJ)⁻¹ (inf when unobservable).
        mode_snr_per_rad: per stacked mode, ‖row of W·J‖: noise-σ of change per rad.
        tilt_sensitivity: per camera (see module docstring).
        stereo_angle_deg: ``{(i, j): angle}`` per camera pair (see module docstring).
        warnings: named findings.
    """

    singular_values: FloatArray
    condition_number: float
    rank: int
    joint_snr: FloatArray
    joint_resolution_rad: FloatArray
    mode_snr_per_rad: FloatArray
    tilt_sensitivity: FloatArray
    stereo_angle_deg: dict[tuple[int, int], float]
    warnings: tuple[DiagnosticWarning, ...]

    @property
    def warning_codes(self) -> tuple[str, ...]:
        return tuple(w.code for w in self.warnings)

    def weak_modes(self, rtol: float = 0.01) -> list[str]:
        """Modes moved less than ``rtol`` × the best-observed mode, by label."""
        top = float(self.mode_snr_per_rad.max()) if self.mode_snr_per_rad.size else 0.0
        return [mode_label(i) for i, s in enumerate(self.mode_snr_per_rad) if s < rtol * top]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able figures (what GET /calibration shows)."""
        return {
            "singular_values": self.singular_values.tolist(),
            "condition_number": _finite_or_none(self.condition_number),
            "rank": self.rank,
            "joint_snr": self.joint_snr.tolist(),
            "joint_resolution_rad": [_finite_or_none(x) for x in self.joint_resolution_rad],
            "mode_snr_per_rad": self.mode_snr_per_rad.tolist(),
            "tilt_sensitivity": self.tilt_sensitivity.tolist(),
            "stereo_angle_deg": [
                {"cameras": [i, j], "angle_deg": a} for (i, j), a in self.stereo_angle_deg.items()
            ],
            "weak_modes": self.weak_modes(),
            "warnings": [w.to_dict() for w in self.warnings],
        }


@dataclass(frozen=True, eq=False)
class JacobianEstimate:
    """An estimated image Jacobian with its noise model (thesis §3.4).

    Attributes:
        jacobian: J_est, (6k, 6): stacked affine modes per rad of each joint.
        sigma: (6k,) per-mode noise standard deviation from still frames (px for
            translations, dimensionless otherwise), floored at ``SIGMA_FLOOR``.
        weighting: ``"noise"`` (W = diag(1/σ), the default) or ``"none"`` (W = I, the
            thesis's plain pseudo-inverse, eq. 3.19).
        damping: λ ≥ 0 of the damped (Levenberg–Marquardt) inverse
            ``((WJ)ᵀWJ + λ²I)⁻¹(WJ)ᵀW``; 0 is the plain weighted pseudo-inverse.
        q0: the joint pose the Jacobian was measured at (rad), if known.
        excitation: Σ dq·dqᵀ over the test movements (6×6, rad²), if known; the online
            refinement starts its covariance from its inverse.
        residual_rms: (6k,) RMS of the least-squares residual per mode, in that mode's
            units, if there were more movements than joints.
        movements: how many test movements were used.
    """

    jacobian: FloatArray
    sigma: FloatArray
    weighting: Weighting = "noise"
    damping: float = 0.0
    q0: FloatArray | None = None
    excitation: FloatArray | None = None
    residual_rms: FloatArray | None = None
    movements: int = 0

    def __post_init__(self) -> None:
        j = np.asarray(self.jacobian, dtype=np.float64)
        if j.ndim != 2 or j.shape[1] != N_JOINTS or j.shape[0] == 0 or j.shape[0] % 6:
            raise ConfigError(
                "a Jacobian must be (6k, 6): six affine modes per camera, six joints",
                key="jacobian",
                shape=list(j.shape),
            )
        if not np.isfinite(j).all():
            raise ConfigError("the Jacobian contains NaN or infinite values", key="jacobian")
        s = np.asarray(self.sigma, dtype=np.float64)
        if s.shape != (j.shape[0],) or not np.isfinite(s).all() or np.any(s <= 0.0):
            raise ConfigError(
                f"sigma must hold {j.shape[0]} positive noise levels, one per mode",
                key="sigma",
            )
        if self.weighting not in ("noise", "none"):
            raise ConfigError(
                f"weighting must be 'noise' or 'none', got {self.weighting!r}", key="weighting"
            )
        if not (math.isfinite(self.damping) and self.damping >= 0.0):
            raise ConfigError("damping must be a finite number ≥ 0", key="damping")
        object.__setattr__(self, "jacobian", j)
        object.__setattr__(self, "sigma", s)
        for name, shape in (
            ("q0", (N_JOINTS,)),
            ("excitation", (N_JOINTS, N_JOINTS)),
            ("residual_rms", (j.shape[0],)),
        ):
            val = getattr(self, name)
            if val is not None:
                arr = np.asarray(val, dtype=np.float64)
                if arr.shape != shape or not np.isfinite(arr).all():
                    raise ConfigError(f"{name} must be a finite array of shape {shape}", key=name)
                object.__setattr__(self, name, arr)

    @property
    def cameras(self) -> int:
        """k, the number of cameras."""
        return int(self.jacobian.shape[0] // 6)

    @cached_property
    def weights(self) -> FloatArray:
        """The diagonal of W, (6k,)."""
        if self.weighting == "none":
            return np.ones_like(self.sigma)
        return 1.0 / self.sigma

    @cached_property
    def pinv(self) -> FloatArray:
        """J⁺_W, (6, 6k): joint displacement (rad) per stacked affine change."""
        return weighted_pinv(self.jacobian, self.weights, self.damping)

    @cached_property
    def diagnostics(self) -> JacobianDiagnostics:
        return _diagnose(self)

    def with_jacobian(self, jacobian: ArrayLike) -> JacobianEstimate:
        """The same noise model and options around another J (e.g. after refinement)."""
        return JacobianEstimate(
            jacobian=np.asarray(jacobian, dtype=np.float64),
            sigma=self.sigma,
            weighting=self.weighting,
            damping=self.damping,
            q0=self.q0,
            excitation=self.excitation,
            residual_rms=None,
            movements=self.movements,
        )

    def with_options(
        self, *, weighting: Weighting | None = None, damping: float | None = None
    ) -> JacobianEstimate:
        """The same measurement with another weighting or damping."""
        return JacobianEstimate(
            jacobian=self.jacobian,
            sigma=self.sigma,
            weighting=self.weighting if weighting is None else weighting,
            damping=self.damping if damping is None else damping,
            q0=self.q0,
            excitation=self.excitation,
            residual_rms=self.residual_rms,
            movements=self.movements,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain dicts and lists (JSON-able). ``diagnostics`` is derived and informational."""

        def opt(a: FloatArray | None) -> Any:
            return None if a is None else a.tolist()

        return {
            "version": SCHEMA_VERSION,
            "cameras": self.cameras,
            "jacobian": self.jacobian.tolist(),
            "sigma": self.sigma.tolist(),
            "weighting": self.weighting,
            "damping": self.damping,
            "q0": opt(self.q0),
            "excitation": opt(self.excitation),
            "residual_rms": opt(self.residual_rms),
            "movements": self.movements,
            "diagnostics": self.diagnostics.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> JacobianEstimate:
        """Inverse of :meth:`to_dict`; diagnostics are recomputed, not trusted.

        Raises:
            ConfigError: naming the missing or malformed key.
        """
        if not isinstance(data, Mapping):
            raise ConfigError("a stored Jacobian must be a JSON object", key="calibration")
        version = data.get("version")
        if version != SCHEMA_VERSION:
            raise ConfigError(
                f"unsupported stored Jacobian version {version!r} (expected {SCHEMA_VERSION})",
                key="version",
            )
        for key in ("jacobian", "sigma"):
            if key not in data:
                raise ConfigError(f"the stored Jacobian lacks {key!r}", key=key)

        def arr(key: str) -> FloatArray | None:
            val = data.get(key)
            if val is None:
                return None
            try:
                return np.asarray(val, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{key!r} is not a numeric array", key=key) from exc

        movements = data.get("movements", 0)
        damping = data.get("damping", 0.0)
        if not isinstance(movements, int) or isinstance(movements, bool):
            raise ConfigError("'movements' must be an integer", key="movements")
        if not isinstance(damping, int | float) or isinstance(damping, bool):
            raise ConfigError("'damping' must be a number", key="damping")
        jac, sig = arr("jacobian"), arr("sigma")
        assert jac is not None and sig is not None
        return cls(
            jacobian=jac,
            sigma=sig,
            weighting=data.get("weighting", "noise"),
            damping=float(damping),
            q0=arr("q0"),
            excitation=arr("excitation"),
            residual_rms=arr("residual_rms"),
            movements=movements,
        )


def weighted_pinv(jacobian: ArrayLike, weights: ArrayLike, damping: float = 0.0) -> FloatArray:
    """J⁺_W = (W·J)⁺·W with W = diag(weights), or its damped form for ``damping`` > 0.

    Damped (Levenberg–Marquardt): ``((WJ)ᵀWJ + λ²I)⁻¹(WJ)ᵀW``, which bounds the joint step
    along weakly observed directions at the price of a bias there.
    """
    j = np.asarray(jacobian, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    b = j * w[:, None]
    if damping > 0.0:
        u, s, vt = np.linalg.svd(b, full_matrices=False)
        f = s / (s * s + damping * damping)
        return np.asarray((vt.T * f) @ u.T * w[None, :], dtype=np.float64)
    return np.asarray(np.linalg.pinv(b) * w[None, :], dtype=np.float64)


def noise_sigma(still: Sequence[ArrayLike], floor: ArrayLike | None = None) -> FloatArray:
    """Per-mode noise σ pooled over groups of still frames.

    Each group is (m_i, 6k): frames taken at one pose without motion. The variance is
    pooled within groups (each group's own mean removed), so different poses can be
    combined; σ is then floored at ``floor`` (default ``SIGMA_FLOOR``).

    Raises:
        ConfigError: for mismatched shapes or no group with two or more frames.
    """
    groups = [np.asarray(g, dtype=np.float64) for g in still]
    if not groups:
        raise ConfigError("no still frames to measure the noise from", key="samples")
    width = groups[0].shape[-1] if groups[0].ndim == 2 else -1
    if width <= 0 or width % 6:
        raise ConfigError("still frames must be (m, 6k) arrays of affine poses", key="samples")
    ss = np.zeros(width)
    dof = 0
    for i, g in enumerate(groups):
        if g.ndim != 2 or g.shape[1] != width:
            raise ConfigError(
                f"still-frame group {i} has shape {list(g.shape)}, expected (m, {width})",
                key="samples",
                index=i,
            )
        if not np.isfinite(g).all():
            raise ConfigError(f"still-frame group {i} contains NaN or inf", key="samples", index=i)
        if g.shape[0] >= 2:
            ss += ((g - g.mean(axis=0)) ** 2).sum(axis=0)
            dof += g.shape[0] - 1
    if dof == 0:
        raise ConfigError(
            "the noise needs at least one stop with two or more still frames", key="samples"
        )
    sigma = np.sqrt(ss / dof)
    fl = np.tile(SIGMA_FLOOR, width // 6) if floor is None else np.asarray(floor, np.float64)
    if fl.shape != (width,):
        raise ConfigError(f"the noise floor needs {width} entries", key="sigma_floor")
    return np.asarray(np.maximum(sigma, fl), dtype=np.float64)


def estimate_jacobian(
    dq: ArrayLike,
    da: ArrayLike,
    still: Sequence[ArrayLike] | None = None,
    *,
    sigma: ArrayLike | None = None,
    weighting: Weighting = "noise",
    damping: float = 0.0,
    q0: ArrayLike | None = None,
) -> JacobianEstimate:
    """J_est by least squares over n ≥ 6 test movements (eq. 3.16, 3.17).

    Args:
        dq: (n, 6) joint displacements of the test movements, rad.
        da: (n, 6k) the affine-pose changes they caused (averaged over still frames).
        still: groups of still frames, each (m_i, 6k), for the noise σ (see
            :func:`noise_sigma`); or give ``sigma`` (6k,) directly.
        weighting, damping: see :class:`JacobianEstimate`.
        q0: the calibration pose, rad, kept with the estimate.

    Raises:
        JacobianIllConditioned: if the movements do not span all six joints.
        ConfigError: for malformed inputs.
    """
    x = np.asarray(dq, dtype=np.float64)
    y = np.asarray(da, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != N_JOINTS:
        raise ConfigError("dq must be (n, 6) joint displacements", key="dq", shape=list(x.shape))
    if y.ndim != 2 or y.shape[0] != x.shape[0] or y.shape[1] == 0 or y.shape[1] % 6:
        raise ConfigError(
            f"dA must be (n, 6k) with n = {x.shape[0]} rows like dq", key="da", shape=list(y.shape)
        )
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ConfigError("dq or dA contains NaN or infinite values", key="da")
    if x.shape[0] < N_JOINTS or np.linalg.matrix_rank(x) < N_JOINTS:
        raise JacobianIllConditioned(
            "The test movements do not excite all six joints independently; at least six "
            "linearly independent movements are needed (thesis eq. 3.16).",
            movements=int(x.shape[0]),
            rank=int(np.linalg.matrix_rank(x)),
        )
    jt, *_ = np.linalg.lstsq(x, y, rcond=None)
    jac = np.ascontiguousarray(jt.T)
    resid = None
    if x.shape[0] > N_JOINTS:
        r = y - x @ jt
        resid = np.sqrt((r * r).sum(axis=0) / (x.shape[0] - N_JOINTS))
    if sigma is not None:
        sig = np.asarray(sigma, dtype=np.float64)
    elif still is not None:
        sig = noise_sigma(still)
    else:
        raise ConfigError("give still frames or sigma for the noise model", key="sigma")
    if sig.shape != (y.shape[1],):
        raise ConfigError(f"sigma must have {y.shape[1]} entries", key="sigma")
    return JacobianEstimate(
        jacobian=jac,
        sigma=sig,
        weighting=weighting,
        damping=damping,
        q0=None if q0 is None else _joint_vector(q0, "q0"),
        excitation=x.T @ x,
        residual_rms=resid,
        movements=int(x.shape[0]),
    )


def estimate_from_stops(
    stops: Sequence[CalibrationStop],
    samples: Sequence[ArrayLike],
    q_reached: Sequence[ArrayLike] | None = None,
    *,
    weighting: Weighting = "noise",
    damping: float = 0.0,
    sigma_floor: ArrayLike | None = None,
) -> JacobianEstimate:
    """J_est from the frames recorded at a plan's stops.

    Each test stop's dA is its mean pose minus the mean of the start-pose visits just
    before and after it, which cancels slow drift. dq is the planned displacement, or
    the displacement actually reached when ``q_reached`` (one joint reading per stop, rad)
    is given. All stops' frames feed the noise σ.

    Args:
        stops: from :meth:`CalibrationPlan.stops`.
        samples: per stop, (frames, 6k) affine poses recorded there.
        q_reached: optional per-stop joint readings in rad.
        sigma_floor: (6k,) lower bound on the noise σ (default ``SIGMA_FLOOR``); a
            deterministic image (a noise-free simulated camera) would otherwise get an
            almost infinite weight and drown out the other cameras.

    Raises:
        ConfigError: if the samples do not match the stops.
    """
    if len(samples) != len(stops):
        raise ConfigError(
            f"got samples for {len(samples)} stops but the plan has {len(stops)}",
            key="samples",
        )
    if q_reached is not None and len(q_reached) != len(stops):
        raise ConfigError("q_reached needs one joint reading per stop", key="q_reached")
    groups = [np.asarray(s, dtype=np.float64) for s in samples]
    for i, g in enumerate(groups):
        if g.ndim != 2 or g.shape[0] == 0:
            raise ConfigError(f"samples[{i}] must be a (frames, 6k) array", key="samples", index=i)
    means = [g.mean(axis=0) for g in groups]
    qs = (
        [s.q for s in stops]
        if q_reached is None
        else [_joint_vector(q, f"q_reached[{i}]") for i, q in enumerate(q_reached)]
    )
    dq_rows, da_rows = [], []
    starts = [i for i, s in enumerate(stops) if s.movement is None]
    if not starts:
        raise ConfigError("the stops contain no visit of the start pose", key="stops")
    for i, stop in enumerate(stops):
        if stop.movement is None:
            continue
        before = [j for j in starts if j < i]
        after = [j for j in starts if j > i]
        near = ([before[-1]] if before else []) + ([after[0]] if after else [])
        base_a = np.mean([means[j] for j in near], axis=0)
        base_q = np.mean([qs[j] for j in near], axis=0)
        da_rows.append(means[i] - base_a)
        dq_rows.append(qs[i] - base_q if q_reached is not None else stop.dq)
    return estimate_jacobian(
        np.array(dq_rows),
        np.array(da_rows),
        None,
        sigma=noise_sigma(groups, floor=sigma_floor),
        weighting=weighting,
        damping=damping,
        q0=stops[starts[0]].q,
    )


# --- diagnostics ---------------------------------------------------------------------------


def _diagnose(est: JacobianEstimate) -> JacobianDiagnostics:
    j = est.jacobian
    b = j * est.weights[:, None]
    sv = np.asarray(np.linalg.svd(b, compute_uv=False), dtype=np.float64)
    top = float(sv[0]) if sv.size else 0.0
    rank = int(np.sum(sv > RANK_RTOL * top)) if top > 0.0 else 0
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0.0 else math.inf
    if est.excitation is not None:
        steps = np.sqrt(np.clip(np.diag(est.excitation), 0.0, None))
    else:
        # One central-difference pair of the default step.
        steps = np.full(N_JOINTS, math.sqrt(2.0) * math.radians(DEFAULT_STEP_DEG))
    col = np.linalg.norm(b, axis=0)
    joint_snr = col * steps
    gram = b.T @ b
    try:
        resolution = np.sqrt(np.clip(np.diag(np.linalg.inv(gram)), 0.0, None))
    except np.linalg.LinAlgError:
        resolution = np.full(N_JOINTS, math.inf)
    mode_snr = np.linalg.norm(b, axis=1)
    k = est.cameras
    tilt = np.empty(k)
    for c in range(k):
        rot = float(np.linalg.norm(j[6 * c + 2]))
        shear = float(np.linalg.norm(j[6 * c + 4 : 6 * c + 6], 2))
        tilt[c] = shear / rot if rot > 0.0 else 0.0
    stereo: dict[tuple[int, int], float] = {}
    for c1 in range(k):
        for c2 in range(c1 + 1, k):
            stereo[(c1, c2)] = _largest_principal_angle_deg(
                j[6 * c1 : 6 * c1 + 2], j[6 * c2 : 6 * c2 + 2]
            )

    warns: list[DiagnosticWarning] = []
    if rank < N_JOINTS:
        warns.append(
            DiagnosticWarning(
                "RANK_DEFICIENT",
                f"The weighted Jacobian has rank {rank} of 6: some joint motions are not seen "
                "by any camera above the noise.",
                {"rank": rank, "singular_values": sv.tolist()},
            )
        )
    elif cond > CONDITION_MAX:
        warns.append(
            DiagnosticWarning(
                "ILL_CONDITIONED",
                f"The weighted Jacobian is ill-conditioned (condition number {cond:.0f} > "
                f"{CONDITION_MAX:.0f}): control will be noisy or unstable along its weakest "
                "direction.",
                {"condition_number": cond, "limit": CONDITION_MAX},
            )
        )
    for c in range(k):
        if tilt[c] < TILT_SENSITIVITY_MIN:
            warns.append(
                DiagnosticWarning(
                    "CAMERA_FACING_MARKER",
                    f"Camera {c} looks at the marker nearly face-on (its image plane is nearly "
                    "parallel to the marker plane): it sees the marker's two out-of-plane "
                    f"tilts only weakly (tilt sensitivity {tilt[c]:.3f} < "
                    f"{TILT_SENSITIVITY_MIN}). Move it further off the marker normal.",
                    {
                        "camera": c,
                        "tilt_sensitivity": float(tilt[c]),
                        "limit": TILT_SENSITIVITY_MIN,
                    },
                )
            )
    for (c1, c2), ang in stereo.items():
        if ang < STEREO_ANGLE_MIN_DEG:
            warns.append(
                DiagnosticWarning(
                    "CAMERAS_PARALLEL",
                    f"Cameras {c1} and {c2} look along nearly the same direction (stereo angle "
                    f"{ang:.1f}° < {STEREO_ANGLE_MIN_DEG}°): the second one adds almost no "
                    "depth. Place them further apart.",
                    {
                        "cameras": [c1, c2],
                        "stereo_angle_deg": ang,
                        "limit_deg": STEREO_ANGLE_MIN_DEG,
                    },
                )
            )
    for i in range(N_JOINTS):
        if joint_snr[i] < TEST_MOVEMENT_SNR_MIN:
            warns.append(
                DiagnosticWarning(
                    "JOINT_WEAKLY_OBSERVED",
                    f"The test movement of J{i + 1} changes the images by only "
                    f"{joint_snr[i]:.1f} noise levels; use a larger step for it.",
                    {
                        "joint": f"J{i + 1}",
                        "snr": float(joint_snr[i]),
                        "limit": TEST_MOVEMENT_SNR_MIN,
                    },
                )
            )
    return JacobianDiagnostics(
        singular_values=sv,
        condition_number=cond,
        rank=rank,
        joint_snr=joint_snr,
        joint_resolution_rad=resolution,
        mode_snr_per_rad=mode_snr,
        tilt_sensitivity=tilt,
        stereo_angle_deg=stereo,
        warnings=tuple(warns),
    )


def _largest_principal_angle_deg(a: FloatArray, b: FloatArray) -> float:
    """Largest principal angle between the row spaces of two 2×6 blocks, in degrees."""
    qa, ra = np.linalg.qr(a.T)
    qb, rb = np.linalg.qr(b.T)
    if min(abs(np.diag(ra)).min(), abs(np.diag(rb)).min()) <= 1e-12:
        return 0.0
    cosines = np.linalg.svd(qa.T @ qb, compute_uv=False)
    return float(math.degrees(math.acos(min(1.0, max(-1.0, float(cosines.min()))))))


def _joint_vector(v: ArrayLike, key: str) -> FloatArray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{key} must be six joint values in rad", key=key) from exc
    if a.shape != (N_JOINTS,) or not np.isfinite(a).all():
        raise ConfigError(f"{key} must be six finite joint values in rad", key=key)
    return a


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
