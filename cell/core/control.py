"""The affine-space servo: measurement, PID + feed-forward law, stability check (thesis §3.5–3.6).

Three pieces, all pure (no I/O, no clock; the sampling period h comes from the config):

1. **Measurement.** :func:`affine_pose` turns the reference and current marker dots of k
   cameras, (k, 4, 2) pixels, into the stacked affine pose A (6k,): per camera the log of
   the least-squares affine map from the reference image to the current one (eq. 3.10,
   3.12), in pixel coordinates centred on that camera's reference centroid so that rotation
   and dilation act about the marker, not the image corner (which keeps J well conditioned).

2. **Control law.** :meth:`Controller.step` is one tick, a pure function of an explicit
   :class:`ControlState`::

       e   = A_ref(t) − A                                        (6k)
       Σe ← clamp(Σe + e·h)                                      anti-windup, part 1
       dq  = J⁺_W·G·(P·e + I·Σe + D·Δe/h)·h                      feedback
           + J⁺_W·(A_ff(t+h) − A_ff(t)),  A_ff(t) = A_ref(t+Δt)  feed-forward
       dq ← dq·min(1, min_i v_max,i·h/|dq_i|)                   velocity clamp
       (Σe is kept at its old value on a clamped tick)           anti-windup, part 2

   G is diagonal, one entry per mode per camera (thesis §4.2.5). The caller passes
   ``ref_now = A_ref(t)`` and ``ref_next = A_ref(t + h + Δt)``; the state remembers the
   previous ``ref_next``, so the feed-forward is the one-tick increment of the reference
   shifted Δt ahead (thesis §4.3). With Δt = 0 this is exactly ``A_ref(t+h) − A_ref(t)``;
   with Δt > 0 the first tick carries the first Δt of the reference at once, and summed
   over a move the feed-forward adds up to exactly the reference's total change. (Read
   literally, ``A_ref(t+h+Δt) − A_ref(t)`` on every tick would scale the feed-forward by
   (h+Δt)/h.) The clamp scales the whole dq, so the joint-space direction is kept.

   **Error, default ``"vector"``.** The thesis takes ``e = A_ref − A``, the plain difference
   of algebra coordinates. J is the derivative of exactly these coordinates (it was
   calibrated as dA/dq), so the vector difference is the error in the coordinates J maps,
   and P, I, D and the feed-forward all live in one coordinate system. The group error
   ``e = log(exp(A_ref)·exp(A)⁻¹)`` (``"group"``, via :func:`cell.core.lie.between`) is the
   image-space correction from where the marker is now; it agrees with the vector
   difference to first order near the reference image, has the same fixed point, but
   drifts from J's coordinates far from it (the translation part is mixed by rotation and
   dilation) and costs an exp, an inverse and a log per camera per tick. Geodesic motion,
   which is what the group error would buy, is obtained instead by planning the reference
   on the group (:mod:`cell.core.trajectory`).

3. **Stability check, before any move.** :func:`check_stability` refuses h·G_i·P outside
   (0, 2) for any mode (eq. 3.35) and reports the eigenvalues of the joint-space loop
   Φ = I − h·J⁺_W·G·P·J_est and its margin 1 − ρ(Φ); with I or D gains it also checks the
   full PID loop. ``Controller(config, estimate)`` runs it and raises
   :class:`cell.core.errors.UnstableGain`.

Online refinement (thesis §5.4, off by default): with ``config.broyden.enabled`` the
controller refines J during motion by a Broyden rank-one update with forgetting (recursive
least squares), from the joint displacement and affine change since the last update. Steps
shorter than ``min_step_rad`` are skipped (accumulated), and an update that pushes the
condition number of W·J past ``max_condition_ratio`` × its calibrated value is rolled back.

Runtime usage::

    ctl   = Controller(ControlConfig(h=0.02, p=4.0, max_joint_speed=vmax), estimate)
    state = ctl.initial_state()                     # a fresh state for each move
    every tick at time t:
        a = affine_pose(reference_points, latest_points)
        dq, state, info = ctl.step(state, a, traj.sample(t), traj.sample(ctl.feed_forward_time(t)))
        command q + dq

Errors::

    CellError
     ├── ConfigError    malformed config or inputs (key named)
     └── UnstableGain   gains outside the bound of eq. 3.35, or an unstable estimated loop
    ValueError
     └── AffineError    marker points with no affine reading (cell.core.lie)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Annotated, Any, Final, Literal, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    Field,
    ModelWrapValidatorHandler,
    ValidationError,
    field_validator,
    model_validator,
)

from cell.core import lie
from cell.core.errors import ConfigError, UnstableGain
from cell.core.jacobian import JacobianEstimate, mode_label, weighted_pinv
from cell.core.lie import AffineError
from cell.core.schema import Section, config_error

__all__ = [
    "AffinePoseMeter",
    "BroydenConfig",
    "BroydenState",
    "ControlConfig",
    "ControlState",
    "Controller",
    "DotDistance",
    "Gain",
    "GainDiagonal",
    "LookaheadS",
    "StabilityReport",
    "StepInfo",
    "affine_pose",
    "broyden_update",
    "check_stability",
    "pose_points",
    "rms_px",
    "unreachable_part",
]

FloatArray = NDArray[np.float64]
N_JOINTS = 6
ErrorMode = Literal["vector", "group"]


# --- measurement ---------------------------------------------------------------------------


def affine_pose(reference_points: ArrayLike, points: ArrayLike) -> FloatArray:
    """The stacked affine pose A (6k,) of the marker, camera by camera.

    Args:
        reference_points: (k, N, 2) marker dots of the reference image per camera, pixels
            (N ≥ 3; the marker has 4).
        points: (k, N, 2) the current dots, same order.

    Returns:
        Per camera, ``log(fit(ref − c, pts − c))`` with c the camera's reference centroid:
        [tx px, ty px, rotation rad, dilation, shear, shear45], stacked.

    Raises:
        AffineError: for mismatched or malformed arrays, non-finite values, collinear
            reference dots, or a map with no principal logarithm (mirror, half turn).
    """
    ref = np.asarray(reference_points, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if ref.ndim != 3 or ref.shape[2] != 2 or ref.shape[0] == 0 or ref.shape != pts.shape:
        raise AffineError(
            "affine_pose needs (k, N, 2) reference and current points of the same shape, "
            f"got {ref.shape} and {pts.shape}"
        )
    # One broadcast for all cameras: numpy's per-call overhead dominates for 4 points.
    centres = ref.mean(axis=1, keepdims=True)
    refc, ptsc = ref - centres, pts - centres
    return np.concatenate([lie.log(lie.fit(r, p).matrix) for r, p in zip(refc, ptsc, strict=True)])


class AffinePoseMeter:
    """:func:`affine_pose` for a fixed reference, for the control loop's hot path.

    With the reference dots fixed, half of the least-squares fit is fixed too: for
    centred reference dots P_c the fitted linear part is ``M = Qᵀ·P_c·(P_cᵀP_c)⁻¹`` for
    current dots Q (the current centroid drops out because the columns of P_c sum to
    zero), and the translation is the current centroid minus the reference one. This
    gives the same numbers as :func:`affine_pose` (to rounding) at about half the cost.

    Raises:
        AffineError: at construction, for malformed or collinear reference dots; when
            called, for malformed or non-finite dots or a map with no principal log.
    """

    def __init__(self, reference_points: ArrayLike) -> None:
        ref = np.asarray(reference_points, dtype=np.float64)
        if ref.ndim != 3 or ref.shape[2] != 2 or ref.shape[0] == 0 or ref.shape[1] < 3:
            raise AffineError(f"the reference needs (k, N ≥ 3, 2) points, got shape {ref.shape}")
        for r in ref:
            lie.fit(r, r)  # the collinearity and finiteness checks of the fit
        self.reference = ref.copy()
        self.k = ref.shape[0]
        self._centres = ref.mean(axis=1)
        refc = ref - self._centres[:, None, :]
        scatter = np.einsum("kni,knj->kij", refc, refc)
        self._gain = np.einsum("kni,kij->knj", refc, np.linalg.inv(scatter))
        # The hot path works on plain floats: per camera the gain's rows (g_n0, g_n1) and
        # the reference centroid, and 1/N for the current centroid.
        self._plain = [
            (g.tolist(), float(c[0]), float(c[1]))
            for g, c in zip(self._gain, self._centres, strict=True)
        ]
        self._inv_n = 1.0 / ref.shape[1]

    def __call__(self, points: ArrayLike) -> FloatArray:
        """The stacked affine pose (6k,) of ``points`` (k, N, 2) against the reference."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape != self.reference.shape:
            raise AffineError(f"expected points of shape {self.reference.shape}, got {pts.shape}")
        out: list[float] = []
        inv_n = self._inv_n
        for cam, (gain, cx, cy) in zip(pts.tolist(), self._plain, strict=True):
            # M = Qᵀ·gain (2×2) and the centroid shift, summed by hand: numpy's per-call
            # overhead would be most of the cost for 4 dots.
            m00 = m01 = m10 = m11 = sx = sy = 0.0
            for (x, y), (g0, g1) in zip(cam, gain, strict=True):
                m00 += x * g0
                m01 += x * g1
                m10 += y * g0
                m11 += y * g1
                sx += x
                sy += y
            if not math.isfinite(m00 + m01 + m10 + m11 + sx + sy):
                raise AffineError("the marker points contain NaN or infinite values")
            out.extend(lie.log_parts(m00, m01, m10, m11, sx * inv_n - cx, sy * inv_n - cy))
        return np.array(out, dtype=np.float64)


def pose_points(reference_points: ArrayLike, pose: ArrayLike) -> FloatArray:
    """The dots that a stacked affine pose puts the reference at, (k, N, 2) pixels.

    The inverse of :func:`affine_pose` for exactly affine motion: ``affine_pose(ref,
    pose_points(ref, A)) == A``. Useful to draw a reference or target over an image.

    Raises:
        AffineError: for mismatched or malformed arrays.
    """
    ref = np.asarray(reference_points, dtype=np.float64)
    a = np.asarray(pose, dtype=np.float64)
    if ref.ndim != 3 or ref.shape[2] != 2 or ref.shape[0] == 0 or a.shape != (6 * ref.shape[0],):
        raise AffineError(
            f"pose_points needs (k, N, 2) points and a 6k pose, got {ref.shape} and {a.shape}"
        )
    out = np.empty_like(ref)
    for c in range(ref.shape[0]):
        centre = ref[c].mean(axis=0)
        m = lie.exp(a[6 * c : 6 * c + 6])
        out[c] = (ref[c] - centre) @ m[:2, :2].T + m[:2, 2] + centre
    return out


class DotDistance:
    """RMS pixel distance of measured dots from the dots an affine pose puts the reference
    at: ``rms_px(points − pose_points(reference, pose))``, on plain floats.

    The servo loop's divergence watchdog reads it every tick; numpy's per-call overhead is
    most of the cost for 4 dots a camera, as in :class:`AffinePoseMeter`.

    Args:
        reference: the reference dots (k, N, 2) px.
    """

    def __init__(self, reference: ArrayLike) -> None:
        ref = np.asarray(reference, dtype=np.float64)
        if ref.ndim != 3 or ref.shape[2] != 2 or ref.shape[0] == 0:
            raise AffineError(f"expected (k, N, 2) reference points, got {ref.shape}")
        self.shape = ref.shape
        centres = ref.mean(axis=1)
        self._plain = [
            (float(c[0]), float(c[1]), (r - c).tolist()) for r, c in zip(ref, centres, strict=True)
        ]
        self._inv_n = 1.0 / (ref.shape[0] * ref.shape[1])

    def __call__(self, points: ArrayLike, pose: ArrayLike) -> float:
        """The RMS distance (px) of ``points`` (k, N, 2) from ``pose``'s (6k,) dots."""
        pts = np.asarray(points, dtype=np.float64)
        a = np.asarray(pose, dtype=np.float64)
        if pts.shape != self.shape or a.shape != (6 * self.shape[0],):
            raise AffineError(
                f"expected points {self.shape} and a {6 * self.shape[0]}-pose, got "
                f"{pts.shape} and {a.shape}"
            )
        total = 0.0
        al = a.tolist()
        for c, (cam, (cx, cy, rel)) in enumerate(zip(pts.tolist(), self._plain, strict=True)):
            a00, a01, a02, a10, a11, a12 = lie.exp_parts(*al[6 * c : 6 * c + 6])
            ox, oy = a02 + cx, a12 + cy
            for (x, y), (rx, ry) in zip(cam, rel, strict=True):
                dx = x - (a00 * rx + a01 * ry + ox)
                dy = y - (a10 * rx + a11 * ry + oy)
                total += dx * dx + dy * dy
        return math.sqrt(total * self._inv_n)


def unreachable_part(
    reference_points: ArrayLike,
    start: ArrayLike,
    goal: ArrayLike,
    jacobian: ArrayLike,
    pinv: ArrayLike,
) -> tuple[float, float]:
    """How much of an affine goal no joint motion can produce, to first order.

    The joints move the stacked pose only along the columns of J; the nearest pose they can
    reach from ``start`` is ``start + J·J⁺·(goal − start)``. Returns (RMS pixel distance
    of the goal's dots from that pose's dots, RMS pixel length of the whole move). With
    several cameras an arbitrary goal is rarely a rigid motion of the marker: the same
    image shift in two cameras, say, is not.

    Args:
        reference_points: (k, N, 2) reference dots (px).
        start, goal: stacked affine poses (6k).
        jacobian: J (6k, 6), affine modes per rad.
        pinv: the pseudo-inverse the controller uses (6, 6k).
    """
    ref = np.asarray(reference_points, dtype=np.float64)
    a0 = np.asarray(start, dtype=np.float64)
    a1 = np.asarray(goal, dtype=np.float64)
    j = np.asarray(jacobian, dtype=np.float64)
    reach = a0 + j @ (np.asarray(pinv, dtype=np.float64) @ (a1 - a0))
    goal_px = pose_points(ref, a1)
    return rms_px(goal_px - pose_points(ref, reach)), rms_px(goal_px - pose_points(ref, a0))


def rms_px(displacement: ArrayLike) -> float:
    """RMS length (px) of point displacements, (..., 2) pixels."""
    d = np.asarray(displacement, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum(np.square(d), axis=-1))))


# --- configuration -------------------------------------------------------------------------


def _finite_tuple(v: Any) -> Any:
    """Arrays and lists as plain tuples, so configs compare, hash and serialise like data."""
    if isinstance(v, np.ndarray | list):
        return tuple(np.asarray(v, dtype=np.float64).ravel().tolist())
    return v


def _six(v: tuple[float, ...]) -> tuple[float, ...]:
    if len(v) != N_JOINTS:
        raise ValueError("needs six positive, finite speeds in rad/s")
    return v


def _six_k(v: tuple[float, ...]) -> tuple[float, ...]:
    if not v or len(v) % 6:
        raise ValueError("needs 6 (per mode) or 6k (per mode per camera) entries")
    return v


# One definition of each controller setting, shared by the controller's ControlConfig and
# the config file's ``control:`` section (cell.config), which adds its own file units.
Gain = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
"""A PID gain: P (1/s), I (1/s²) or D (dimensionless); finite, ≥ 0."""
GainDiagonal = Annotated[
    tuple[Annotated[float, Field(allow_inf_nan=False)], ...],
    BeforeValidator(_finite_tuple),
    AfterValidator(_six_k),
]
"""The diagonal of G: 6 entries (repeated for every camera) or 6 per camera."""
LookaheadS = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
"""How far ahead the feed-forward reads the reference (s), 0..1."""


_M = TypeVar("_M", bound=BaseModel)

# The controller's names for the keys an operator writes in the file.
_CONTROL_KEYS: Final = {
    "control.p": "control.gains.p",
    "control.i": "control.gains.i",
    "control.d": "control.gains.d",
}


def _validated(
    handler: Callable[[Any], _M],
    data: Any,
    model: type[BaseModel],
    prefix: str,
    rename: dict[str, str] | None = None,
) -> _M:
    """Validate with pydantic; a problem becomes ``ConfigError`` naming the key (a
    ``ConfigError`` is no ``ValueError``, so pydantic lets it through unchanged)."""
    try:
        return handler(data)
    except ValidationError as exc:
        raise config_error(exc, model, prefix=prefix, rename=rename) from None


class BroydenConfig(Section):
    """Online Jacobian refinement (thesis §5.4; off by default): ``control.broyden``.

    The file may give ``broyden: true`` for ``{enabled: true}`` with the defaults.

    Attributes:
        enabled: refine J during motion.
        forgetting: λ in (0, 1]: the weight of old information per update (1 = none
            forgotten).
        min_step_rad: skip updates until the joints have moved at least this far (norm,
            rad) since the last one, so that noise does not dominate ΔA.
        max_condition_ratio: roll an update back when cond(W·J) exceeds this multiple of
            the calibrated value.
        max_covariance: cap on the largest eigenvalue of the RLS covariance (rad⁻²), which
            otherwise grows without bound along unexcited directions when λ < 1.
    """

    enabled: bool = Field(False, description="refine the Jacobian online while moving")
    forgetting: float = Field(0.98, gt=0.0, le=1.0, description="λ, weight of old data")
    min_step_rad: float = Field(
        0.01, gt=0.0, allow_inf_nan=False, description="joint motion between updates (rad)"
    )
    max_condition_ratio: float = Field(
        3.0, ge=1.0, description="roll back above this multiple of the calibrated cond(W·J)"
    )
    max_covariance: float = Field(1e4, gt=0.0, description="cap on the RLS covariance (rad⁻²)")

    @model_validator(mode="wrap")
    @classmethod
    def _checked(
        cls, data: Any, handler: ModelWrapValidatorHandler[BroydenConfig]
    ) -> BroydenConfig:
        if isinstance(data, bool):  # the short form: broyden: true
            data = {"enabled": data}
        return _validated(handler, data, cls, "control.broyden.")


class ControlConfig(Section):
    """Gains and limits of the servo (thesis §3.5, §4.2.5, §4.3), in the controller's units.

    Built from the file's ``control:`` section (:mod:`cell.config`), which shares these
    settings' definitions (:data:`Gain`, :data:`GainDiagonal`, :data:`LookaheadS`,
    :class:`BroydenConfig`). A malformed value raises ``ConfigError`` naming the key.

    Attributes:
        h: sampling period in s (the control tick).
        max_joint_speed: per-joint speed limit in rad/s; dq is scaled to respect it.
        p, i, d: PID gains (P dimensionless per s, I per s², D dimensionless).
        gain_matrix: diagonal of G, 6 entries (repeated for every camera) or 6k.
        integral_limit: bound on |Σe·h| per mode (anti-windup), a scalar or 6/6k entries,
            in mode units × s.
        lookahead_s: Δt ≥ 0, how far ahead the feed-forward reads the reference (s).
        feed_forward: add the feed-forward term.
        error: ``"vector"`` (default, thesis) or ``"group"``; see the module docstring.
        broyden: online Jacobian refinement.
    """

    h: float = Field(gt=0.0, allow_inf_nan=False)
    max_joint_speed: Annotated[
        tuple[Annotated[float, Field(gt=0.0, allow_inf_nan=False)], ...],
        BeforeValidator(_finite_tuple),
        AfterValidator(_six),
    ]
    p: Gain = 4.0
    i: Gain = 0.0
    d: Gain = 0.0
    gain_matrix: GainDiagonal = (1.0,) * 6
    integral_limit: Annotated[
        Annotated[float, Field(gt=0.0)] | tuple[Annotated[float, Field(gt=0.0)], ...],
        BeforeValidator(_finite_tuple),
    ] = math.inf
    lookahead_s: LookaheadS = 0.0
    feed_forward: bool = True
    error: ErrorMode = "vector"
    broyden: BroydenConfig = Field(default_factory=BroydenConfig)

    @field_validator("integral_limit")
    @classmethod
    def _per_mode_limit(cls, v: float | tuple[float, ...]) -> float | tuple[float, ...]:
        if isinstance(v, tuple) and (not v or len(v) % 6):
            raise ValueError("must be a scalar or 6/6k entries")
        return v

    @model_validator(mode="wrap")
    @classmethod
    def _checked(
        cls, data: Any, handler: ModelWrapValidatorHandler[ControlConfig]
    ) -> ControlConfig:
        return _validated(handler, data, cls, "control.", _CONTROL_KEYS)

    def gains_for(self, k: int) -> FloatArray:
        """G's diagonal for k cameras, (6k,)."""
        return _per_mode(np.asarray(self.gain_matrix, dtype=np.float64), k, "control.gain_matrix")


def _per_mode(v: FloatArray, k: int, key: str) -> FloatArray:
    if v.ndim == 0:
        return np.full(6 * k, float(v))
    if v.size == 6:
        return np.tile(v, k)
    if v.size == 6 * k:
        return v.astype(np.float64, copy=True)
    raise ConfigError(f"{key} has {v.size} entries; {k} cameras need 6 or {6 * k}", key=key)


# --- stability -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class StabilityReport:
    """The outcome of :func:`check_stability`.

    Attributes:
        loop_gains: h·G_i·P per stacked mode (6k,); each must lie in (0, 2).
        eigenvalues: of Φ = I − h·J⁺_W·G·P·J_est (6,), complex in general.
        spectral_radius: max |eigenvalue| of Φ; below 1 means the P loop converges.
        margin: 1 − spectral_radius.
        pid_spectral_radius: of the full PID loop (with J = J_est), or None without I and D.
    """

    loop_gains: FloatArray
    eigenvalues: NDArray[np.complex128]
    spectral_radius: float
    margin: float
    pid_spectral_radius: float | None


def check_stability(
    config: ControlConfig, estimate: JacobianEstimate, *, raise_on_failure: bool = True
) -> StabilityReport:
    """The discrete-time stability check of thesis §3.6.1, before any move.

    With a perfect Jacobian the loop is Φ = I − h·G·P (eq. 3.34), stable for
    0 < h·G_i·P < 2 (eq. 3.35). Each mode is checked against that bound, then the
    joint-space loop with the estimate itself, Φ = I − h·J⁺_W·G·P·J_est. For a diagonal G
    and an undamped J⁺_W its eigenvalues are 1 − h·P·μ with μ in [min G, max G], so they
    pass whenever the per-mode bound does; the check matters with I or D gains, where the
    full PID loop (states x_k, x_{k−1}, Σx) is also required to have spectral radius < 1.

    Raises:
        UnstableGain: naming the offending mode and values (unless ``raise_on_failure``
            is false, for experiments that must run unstable gains).
    """
    k = estimate.cameras
    g = config.gains_for(k)
    loop = config.h * g * config.p
    bad = np.flatnonzero((loop <= 0.0) | (loop >= 2.0))
    if bad.size and raise_on_failure:
        i = int(bad[0])
        raise UnstableGain(
            f"Gain refused: h·G·P = {loop[i]:.3f} for {mode_label(i)} is outside (0, 2) "
            f"(h = {config.h:g} s, G = {g[i]:g}, P = {config.p:g}); the loop would "
            "oscillate or diverge (thesis eq. 3.35). Lower P or G, or raise the control rate.",
            mode=mode_label(i),
            mode_index=i,
            h=config.h,
            g=float(g[i]),
            p=config.p,
            loop_gain=float(loop[i]),
            bound=[0.0, 2.0],
        )
    kmat = estimate.pinv @ (g[:, None] * estimate.jacobian)  # J⁺_W·G·J_est, 6×6
    phi = np.eye(N_JOINTS) - config.h * config.p * kmat
    eig = np.linalg.eigvals(phi).astype(np.complex128)
    rho = float(np.abs(eig).max())
    pid_rho: float | None = None
    if config.i > 0.0 or config.d > 0.0:
        pid_rho = _pid_spectral_radius(kmat, config)
    report = StabilityReport(
        loop_gains=loop,
        eigenvalues=eig,
        spectral_radius=rho,
        margin=1.0 - rho,
        pid_spectral_radius=pid_rho,
    )
    if raise_on_failure and rho >= 1.0:
        raise UnstableGain(
            f"Gain refused: the estimated loop I − h·J⁺_W·G·P·J has spectral radius "
            f"{rho:.3f} ≥ 1, so it would not converge.",
            spectral_radius=rho,
            eigenvalues=[[float(z.real), float(z.imag)] for z in eig],
        )
    if raise_on_failure and pid_rho is not None and pid_rho >= 1.0:
        raise UnstableGain(
            f"Gain refused: with I = {config.i:g} and D = {config.d:g} the PID loop has "
            f"spectral radius {pid_rho:.3f} ≥ 1 (h = {config.h:g} s, P = {config.p:g}); "
            "lower I or D.",
            spectral_radius=pid_rho,
            p=config.p,
            i=config.i,
            d=config.d,
            h=config.h,
        )
    return report


def _pid_spectral_radius(kmat: FloatArray, config: ControlConfig) -> float:
    """ρ of the joint-space PID loop with J = J_est and x = q* − q.

    x_{k+1} = x_k − K(hP·x_k + hI·s_k + D·(x_k − x_{k−1})), s_k = s_{k−1} + h·x_k,
    with K = J⁺_W·G·J_est; the x_{k−1} and s states are included only when D, I > 0.
    """
    h, p, i, d = config.h, config.p, config.i, config.d
    n = N_JOINTS
    eye = np.eye(n)
    blocks = [eye - (h * p + h * h * i + d) * kmat]
    sizes = 1 + (d > 0.0) + (i > 0.0)
    a = np.zeros((sizes * n, sizes * n))
    a[:n, :n] = blocks[0]
    col = n
    if d > 0.0:
        a[:n, col : col + n] = d * kmat
        a[col : col + n, :n] = eye
        col += n
    if i > 0.0:
        a[:n, col : col + n] = -h * i * kmat
        a[col : col + n, :n] = h * eye
        a[col : col + n, col : col + n] = eye
    return float(np.abs(np.linalg.eigvals(a)).max())


# --- online refinement ---------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BroydenState:
    """The refined Jacobian and its bookkeeping.

    Attributes:
        jacobian: current J (6k, 6).
        pinv: its weighted pseudo-inverse (6, 6k).
        covariance: RLS covariance P (6×6, rad⁻²).
        anchor_q, anchor_a: joint position (rad) and affine pose at the last update, or
            None before the first measurement.
        q_track: joint position integrated from the commanded dq, used when the caller
            gives no joint readings (rad, relative to the start).
        updates, skipped, rollbacks: counters.
    """

    jacobian: FloatArray
    pinv: FloatArray
    covariance: FloatArray
    anchor_q: FloatArray | None = None
    anchor_a: FloatArray | None = None
    q_track: FloatArray = field(default_factory=lambda: np.zeros(N_JOINTS))
    updates: int = 0
    skipped: int = 0
    rollbacks: int = 0


def broyden_update(
    jacobian: FloatArray,
    covariance: FloatArray,
    dq: FloatArray,
    da: FloatArray,
    forgetting: float,
    max_covariance: float = math.inf,
) -> tuple[FloatArray, FloatArray]:
    """One rank-one Broyden update with forgetting, in recursive-least-squares form.

    ``J ← J + (ΔA − J·Δq)·Δqᵀ·P / (λ + Δqᵀ·P·Δq)`` and
    ``P ← (P − P·Δq·Δqᵀ·P / (λ + Δqᵀ·P·Δq)) / λ``, then P's eigenvalues are capped at
    ``max_covariance``. With P = I/‖Δq‖²·∞ this is Broyden's "good" update; with a finite
    P it weighs the new secant against what calibration already knew. Rows of J are
    updated independently, so row weighting does not change the result.
    """
    pd = covariance @ dq
    denom = forgetting + float(dq @ pd)
    gain = pd / denom
    j_new = jacobian + np.outer(da - jacobian @ dq, gain)
    p_new = (covariance - np.outer(pd, gain)) / forgetting
    p_new = 0.5 * (p_new + p_new.T)
    top = float(np.linalg.eigvalsh(p_new)[-1])
    if top > max_covariance:
        p_new *= max_covariance / top
    return j_new, p_new


def _initial_covariance(estimate: JacobianEstimate) -> FloatArray:
    # The calibration's own least-squares covariance: (Σ dq·dqᵀ)⁻¹.
    if estimate.excitation is not None:
        try:
            return np.asarray(np.linalg.inv(estimate.excitation), dtype=np.float64)
        except np.linalg.LinAlgError:
            pass
    step = math.radians(3.0)
    return np.eye(N_JOINTS) / (2.0 * step * step)


# --- the controller ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ControlState:
    """Everything the law remembers between ticks (one move's worth).

    Attributes:
        integral: Σe·h per mode (6k,).
        prev_error: last tick's error, or None on the first tick.
        ff_ref: last tick's ``ref_next``, or None on the first tick.
        tick: ticks taken.
        broyden: refinement state when enabled, else None.
    """

    integral: FloatArray
    prev_error: FloatArray | None = None
    ff_ref: FloatArray | None = None
    tick: int = 0
    broyden: BroydenState | None = None


@dataclass(frozen=True, eq=False)
class StepInfo:
    """What one tick did, for telemetry.

    Attributes:
        error: e (6k,), in the configured error form.
        dq_feedback, dq_feedforward: the two parts of dq before the clamp (rad).
        clamp_scale: the factor the velocity clamp applied (1.0 when not saturated).
        broyden: ``"off"``, ``"anchored"``, ``"skipped"`` (step too small),
            ``"updated"`` or ``"rolled_back"``.
    """

    error: FloatArray
    dq_feedback: FloatArray
    dq_feedforward: FloatArray
    clamp_scale: float
    broyden: str = "off"

    @property
    def saturated(self) -> bool:
        return self.clamp_scale < 1.0


class Controller:
    """The affine-space PID + feed-forward law over a fixed Jacobian estimate.

    Construction checks stability (:func:`check_stability`) and raises
    :class:`UnstableGain` before any move; pass ``verify=False`` only to study unstable
    gains. The object holds no per-tick state: :meth:`step` takes and returns it.
    """

    def __init__(
        self, config: ControlConfig, estimate: JacobianEstimate, *, verify: bool = True
    ) -> None:
        self.config = config
        self.estimate = estimate
        self.k = estimate.cameras
        self.n_modes = 6 * self.k
        self.gains = config.gains_for(self.k)
        self.stability = check_stability(config, estimate, raise_on_failure=verify)
        self._pinv = estimate.pinv
        self._feedback_h = (config.h * estimate.pinv) * self.gains[None, :]  # h·J⁺_W·G
        self._vmax_h = np.asarray(config.max_joint_speed, dtype=np.float64) * config.h
        lim = np.asarray(config.integral_limit, dtype=np.float64)
        self._ilim = _per_mode(lim, self.k, "control.integral_limit")
        self._use_ilim = bool(np.isfinite(self._ilim).any())
        self._cond0 = estimate.diagnostics.condition_number

    def feed_forward_time(self, t: float, rate: float = 1.0) -> float:
        """Where to sample the reference for ``ref_next``: t + s·(h + Δt) (s), with ``t``
        the reference's own time and ``rate`` = s the speed override's fraction, at which
        that time advances (:mod:`cell.core.override`); 1: t + h + Δt."""
        return t + rate * (self.config.h + self.config.lookahead_s)

    def initial_state(self) -> ControlState:
        """A fresh state: zero integral, no history. Start one per move."""
        b = None
        if self.config.broyden.enabled:
            b = BroydenState(
                jacobian=self.estimate.jacobian.copy(),
                pinv=self._pinv.copy(),
                covariance=_initial_covariance(self.estimate),
            )
        return ControlState(integral=np.zeros(self.n_modes), broyden=b)

    def step(
        self,
        state: ControlState,
        measured: ArrayLike,
        ref_now: ArrayLike,
        ref_next: ArrayLike,
        *,
        q: ArrayLike | None = None,
        period: float | None = None,
        speed_scale: float = 1.0,
    ) -> tuple[FloatArray, ControlState, StepInfo]:
        """One control tick.

        Args:
            state: from :meth:`initial_state` or the previous step.
            measured: A (6k,), :func:`affine_pose` of the latest frames.
            ref_now: A_ref(t) (6k,).
            ref_next: A_ref(t + h + Δt) (6k,), see :meth:`feed_forward_time`.
            q: optional joint reading (rad) at the time of ``measured``; only the online
                refinement uses it (without it, the commanded dq are integrated).
            period: the time since the previous tick (s) where it is not h (a loop that
                skipped a missed period); None: h. The feedback, integral, derivative and
                speed clamp use it, up to 2·h.
            speed_scale: the speed override's fraction s (0, 1]: the velocity clamp is
                ``max_joint_speed · s``; values above 1 count as 1.

        Returns:
            dq (6,) rad to add to the joint set-point this tick, the new state, and a
            :class:`StepInfo`.

        Raises:
            ConfigError: for vectors of the wrong length or non-finite values.
        """
        n = self.n_modes
        a = _shaped(measured, n, "measured")
        r = _shaped(ref_now, n, "ref_now")
        rn = _shaped(ref_next, n, "ref_next")
        cfg = self.config
        h = cfg.h
        pinv, feedback_h, vmax_h = self._pinv, self._feedback_h, self._vmax_h
        if period is not None:
            if not (math.isfinite(period) and period > 0.0):
                raise ConfigError("the tick period must be a positive number", key="period")
            h = min(period, 2.0 * cfg.h)
            feedback_h = feedback_h * (h / cfg.h)
            vmax_h = vmax_h * (h / cfg.h)
        if speed_scale < 1.0:
            vmax_h = vmax_h * speed_scale  # the override's clamp; never above the config's

        bstate = state.broyden
        bstatus = "off"
        slow_path = cfg.broyden.enabled or cfg.error == "group"
        if slow_path:
            # These paths feed the inputs into exp/log and SVDs: check them first.
            for key, v in (("measured", a), ("ref_now", r), ("ref_next", rn)):
                _check_finite(v, key)
        if cfg.broyden.enabled:
            if bstate is None:
                bstate = self.initial_state().broyden
                assert bstate is not None
            q_now = bstate.q_track if q is None else _vec(q, N_JOINTS, "q")
            bstate, bstatus = self._refine(bstate, q_now, a)
            pinv = bstate.pinv
            feedback_h = (h * pinv) * self.gains[None, :]

        e = r - a if cfg.error == "vector" else self._group_error(a, r)
        integral = state.integral + e * h
        if self._use_ilim:
            integral = np.clip(integral, -self._ilim, self._ilim)
        u = cfg.p * e
        if cfg.i:
            u = u + cfg.i * integral
        if cfg.d and state.prev_error is not None:
            u = u + (cfg.d / h) * (e - state.prev_error)
        dq_fb = feedback_h @ u
        if cfg.feed_forward:
            prev = r if state.ff_ref is None else state.ff_ref
            dq_ff = pinv @ (rn - prev)
        else:
            dq_ff = np.zeros(N_JOINTS)
        dq = dq_fb + dq_ff
        ratio = float((np.abs(dq) / vmax_h).max())
        if not math.isfinite(ratio):
            # NaN and inf reach dq through the matrix products; name the culprit.
            for key, v in (("measured", a), ("ref_now", r), ("ref_next", rn)):
                _check_finite(v, key)
            _check_finite(state.integral, "state.integral")
            raise ConfigError("the control step produced a non-finite dq", key="state")
        scale = 1.0
        if ratio > 1.0:
            scale = 1.0 / ratio
            dq = dq * scale
            integral = state.integral  # conditional integration: no windup while clamped
        if bstate is not None:
            bstate = replace(bstate, q_track=bstate.q_track + dq)
        new_state = ControlState(
            integral=integral, prev_error=e, ff_ref=rn, tick=state.tick + 1, broyden=bstate
        )
        return dq, new_state, StepInfo(e, dq_fb, dq_ff, scale, bstatus)

    def _group_error(self, a: FloatArray, r: FloatArray) -> FloatArray:
        out = np.empty(self.n_modes)
        for c in range(0, self.n_modes, 6):
            out[c : c + 6] = lie.between(lie.exp(a[c : c + 6]), lie.exp(r[c : c + 6]))
        return out

    def _refine(
        self, b: BroydenState, q_now: FloatArray, a: FloatArray
    ) -> tuple[BroydenState, str]:
        cfg = self.config.broyden
        if b.anchor_q is None or b.anchor_a is None:
            return replace(b, anchor_q=q_now.copy(), anchor_a=a.copy()), "anchored"
        dq = q_now - b.anchor_q
        if float(np.linalg.norm(dq)) < cfg.min_step_rad:
            return replace(b, skipped=b.skipped + 1), "skipped"
        da = a - b.anchor_a
        j_new, p_new = broyden_update(
            b.jacobian, b.covariance, dq, da, cfg.forgetting, cfg.max_covariance
        )
        w = self.estimate.weights
        sv = np.linalg.svd(j_new * w[:, None], compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0.0 else math.inf
        if not math.isfinite(cond) or cond > cfg.max_condition_ratio * self._cond0:
            # Roll back: keep the last good J, restart the secant from here.
            return (
                replace(b, anchor_q=q_now.copy(), anchor_a=a.copy(), rollbacks=b.rollbacks + 1),
                "rolled_back",
            )
        pinv = weighted_pinv(j_new, w, self.estimate.damping)
        return (
            replace(
                b,
                jacobian=j_new,
                pinv=pinv,
                covariance=p_new,
                anchor_q=q_now.copy(),
                anchor_a=a.copy(),
                updates=b.updates + 1,
            ),
            "updated",
        )

    def refined_estimate(self, state: ControlState) -> JacobianEstimate:
        """The estimate with the refined J (to persist it), or the original when off."""
        if state.broyden is None:
            return self.estimate
        return self.estimate.with_jacobian(state.broyden.jacobian)


def _shaped(v: ArrayLike | Sequence[float], n: int, key: str) -> FloatArray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (n,):
        raise ConfigError(f"{key} must have {n} entries, got shape {list(a.shape)}", key=key)
    return a


def _check_finite(a: FloatArray, key: str) -> None:
    if not np.isfinite(a).all():
        raise ConfigError(f"{key} contains NaN or infinite values", key=key)


def _vec(v: ArrayLike | Sequence[float], n: int, key: str) -> FloatArray:
    a = _shaped(v, n, key)
    _check_finite(a, key)
    return a
