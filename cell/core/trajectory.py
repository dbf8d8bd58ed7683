"""Reference trajectories in affine space (thesis §4.2, §4.4, Fig. 4.15).

A trajectory runs from the current stacked affine pose through optional via points to a
target, each segment over its own duration. Per camera, a segment is the geodesic on GA(2)
from one pose to the next, ``X(s) = exp(s·ξ)·X₀`` with ``ξ = between(X₀, X₁)`` (the
one-parameter subgroup through both, acting in image coordinates), so a pure translation
of the marker image stays a straight line in the image and a turn stays a turn. The path
parameter s follows a time profile:

- ``"ramp"``: s = τ, constant speed (the thesis's ramp reference, Fig. 4.5);
- ``"min_jerk"``: s = 10τ³ − 15τ⁴ + 6τ⁵, zero speed and acceleration at both ends.

with τ the normalised time in the segment. Via points are passed exactly at the segment
boundaries; with ``"min_jerk"`` the reference comes to rest there, which is what "above the
dice, then straight down" wants (:meth:`AffineTrajectory.approach`).

Poses are 6k-vectors of algebra coordinates, camera by camera, in the coordinates of
:func:`cell.core.control.affine_pose`. ``sample(t)`` clamps t to [0, T], so the same call gives
A_ref(t) and the feed-forward's A_ref(t + h + Δt) past the end. Pure: no clock, no I/O.

Errors::

    CellError
     └── ConfigError   malformed poses or durations, an unknown profile, or a segment
                       with no geodesic (a half turn of the marker image between poses)
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cell.core import lie
from cell.core.errors import ConfigError
from cell.core.lie import AffineError

__all__ = ["PROFILES", "AffineTrajectory", "Profile", "profile_value", "split_duration"]

FloatArray = NDArray[np.float64]
Profile = Literal["ramp", "min_jerk"]
PROFILES: tuple[str, ...] = ("ramp", "min_jerk")


def profile_value(profile: Profile, tau: float) -> float:
    """The path parameter s in [0, 1] at normalised time τ (clamped to [0, 1])."""
    x = 0.0 if tau <= 0.0 else 1.0 if tau >= 1.0 else tau
    if profile == "ramp":
        return x
    if profile == "min_jerk":
        # min() keeps rounding from overshooting 1 near τ = 1.
        return min(1.0, x * x * x * (10.0 + x * (-15.0 + 6.0 * x)))
    raise ConfigError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}", key="profile")


def split_duration(total_s: float, shares: Sequence[float | None]) -> list[float]:
    """The segment durations (s) of a move of ``total_s`` through ``len(shares)`` via points.

    ``shares[i]`` is the fraction of ``total_s`` spent on the segment that ends at via
    point i, or None; the segments without a share (those of the None vias, and the last
    one, to the target) split what is left equally. Returns ``len(shares) + 1`` durations
    that sum to ``total_s``.

    Raises:
        ConfigError: a share outside (0, 1), or shares that leave nothing for the segments
            without one (key ``via``).
    """
    if not (math.isfinite(total_s) and total_s > 0.0):
        raise ConfigError(f"a move's duration must be > 0 s, got {total_s}", key="duration_s")
    for i, share in enumerate(shares):
        if share is not None and not (math.isfinite(share) and 0.0 < share < 1.0):
            raise ConfigError(
                f"via point {i}: its share must lie in (0, 1), got {share}", key="via", index=i
            )
    given = sum(x for x in shares if x is not None)
    free = 1 + sum(1 for x in shares if x is None)
    rest = 1.0 - given
    if rest <= 1e-9:
        raise ConfigError(
            f"the via points' shares add up to {given:g}, leaving nothing for the rest of "
            "the move; keep their sum below 1",
            key="via",
        )
    fractions = [rest / free if x is None else x for x in shares] + [rest / free]
    return [total_s * f for f in fractions]


_Six = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class _Segment:
    t0: float
    duration: float
    starts: tuple[FloatArray, ...]  # per camera, the 3×3 start matrix
    directions: tuple[FloatArray, ...]  # per camera, ξ (6,)
    # The same as plain floats for sample(): per camera (ξ, the start's top two rows).
    plain: tuple[tuple[_Six, _Six], ...]


def _six(v: list[float]) -> _Six:
    a, b, c, d, e, f = v
    return a, b, c, d, e, f


class AffineTrajectory:
    """A piecewise-geodesic reference A_ref(t) on GA(2)^k.

    Args:
        points: m + 1 ≥ 2 stacked poses (6k each): start, via points, target.
        durations: m segment durations in s, each > 0.
        profile: ``"ramp"`` or ``"min_jerk"`` (the default).

    Raises:
        ConfigError: naming the offending key (``points``, ``durations``, ``profile``).
    """

    def __init__(
        self,
        points: Sequence[ArrayLike] | ArrayLike,
        durations: Sequence[float] | ArrayLike,
        profile: Profile = "min_jerk",
    ) -> None:
        if profile not in PROFILES:
            raise ConfigError(
                f"unknown profile {profile!r}; known: {', '.join(PROFILES)}", key="profile"
            )
        try:
            pts = np.asarray(points, dtype=np.float64)
            durs = np.atleast_1d(np.asarray(durations, dtype=np.float64))
        except (TypeError, ValueError) as exc:
            raise ConfigError(
                "trajectory points and durations must be numeric", key="points"
            ) from exc
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] == 0 or pts.shape[1] % 6:
            raise ConfigError(
                "a trajectory needs at least two stacked poses of 6k coordinates each",
                key="points",
                shape=list(pts.shape),
            )
        if not np.isfinite(pts).all():
            raise ConfigError("trajectory poses contain NaN or infinite values", key="points")
        if durs.ndim != 1 or durs.size != pts.shape[0] - 1:
            raise ConfigError(
                f"{pts.shape[0] - 1} segments need {pts.shape[0] - 1} durations, got {durs.size}",
                key="durations",
            )
        if not np.isfinite(durs).all() or np.any(durs <= 0.0):
            raise ConfigError("segment durations must be finite and > 0 s", key="durations")
        self.points: FloatArray = pts
        self.durations: FloatArray = durs
        self.profile: Profile = profile
        self.k = pts.shape[1] // 6
        self._segments: list[_Segment] = []
        t = 0.0
        for j in range(durs.size):
            starts, dirs = [], []
            for c in range(self.k):
                a = lie.exp(pts[j, 6 * c : 6 * c + 6])
                b = lie.exp(pts[j + 1, 6 * c : 6 * c + 6])
                try:
                    xi = lie.between(a, b)
                except AffineError as exc:
                    raise ConfigError(
                        f"segment {j} has no geodesic in camera {c}: {exc}",
                        key="points",
                        segment=j,
                        camera=c,
                    ) from exc
                starts.append(a)
                dirs.append(xi)
            plain = tuple(
                (_six(xi.tolist()), _six(a[:2].ravel().tolist()))
                for a, xi in zip(starts, dirs, strict=True)
            )
            self._segments.append(_Segment(t, float(durs[j]), tuple(starts), tuple(dirs), plain))
            t += float(durs[j])
        self._t_starts = [s.t0 for s in self._segments]
        self.duration = t

    # --- constructors ---------------------------------------------------------------------

    @classmethod
    def line(
        cls, start: ArrayLike, target: ArrayLike, duration: float, profile: Profile = "min_jerk"
    ) -> AffineTrajectory:
        """One geodesic segment from ``start`` to ``target`` over ``duration`` s."""
        return cls([np.asarray(start, float), np.asarray(target, float)], [duration], profile)

    @classmethod
    def approach(
        cls,
        start: ArrayLike,
        target: ArrayLike,
        offset: ArrayLike,
        transfer_s: float,
        descend_s: float,
        profile: Profile = "min_jerk",
    ) -> AffineTrajectory:
        """Go to a via point next to the target, then move straight in (thesis Fig. 4.15).

        The via point is ``offset ⊕ target`` per camera, ``exp(offset_c)·exp(target_c)``:
        the target's marker image moved by ``offset`` in image coordinates. For "above the
        dice" that is typically a negative y translation (up in the image) in each camera.

        Args:
            start, target: stacked poses (6k).
            offset: 6 (applied in every camera) or 6k algebra coordinates.
            transfer_s: duration to the via point, s.
            descend_s: duration of the final straight move, s.
        """
        tgt = np.asarray(target, dtype=np.float64)
        off = np.asarray(offset, dtype=np.float64)
        if tgt.ndim != 1 or tgt.size == 0 or tgt.size % 6:
            raise ConfigError("target must be a stacked pose of 6k coordinates", key="target")
        if off.shape == (6,):
            off = np.tile(off, tgt.size // 6)
        if off.shape != tgt.shape:
            raise ConfigError(
                f"offset must have 6 or {tgt.size} coordinates, got {off.size}", key="offset"
            )
        via = np.empty_like(tgt)
        for c in range(0, tgt.size, 6):
            via[c : c + 6] = lie.log(lie.compose(lie.exp(off[c : c + 6]), lie.exp(tgt[c : c + 6])))
        return cls([np.asarray(start, float), via, tgt], [transfer_s, descend_s], profile)

    # --- sampling -------------------------------------------------------------------------

    @property
    def start(self) -> FloatArray:
        return np.array(self.points[0], dtype=np.float64)

    @property
    def end(self) -> FloatArray:
        return np.array(self.points[-1], dtype=np.float64)

    def progress(self, t: float) -> tuple[int, float]:
        """(segment index, path parameter s in [0, 1]) at time t (s), clamped to [0, T]."""
        if not math.isfinite(t):
            raise ConfigError(f"trajectory time must be finite, got {t}", key="t")
        if t <= 0.0:
            return 0, 0.0
        if t >= self.duration:
            return len(self._segments) - 1, 1.0
        j = bisect.bisect_right(self._t_starts, t) - 1
        seg = self._segments[j]
        return j, profile_value(self.profile, (t - seg.t0) / seg.duration)

    def sample(self, t: float) -> FloatArray:
        """A_ref(t), a stacked pose (6k,); t is clamped to [0, T].

        Per camera one closed-form exp, one product and one closed-form log, on plain
        floats: the control loop samples the reference twice a tick.
        """
        j, s = self.progress(t)
        if s <= 0.0:
            return np.array(self.points[j], dtype=np.float64)
        if s >= 1.0:
            return np.array(self.points[j + 1], dtype=np.float64)
        out: list[float] = []
        for (x0, x1, x2, x3, x4, x5), (b00, b01, b02, b10, b11, b12) in self._segments[j].plain:
            # exp(s·ξ)·X₀, then its log.
            a00, a01, a02, a10, a11, a12 = lie.exp_parts(
                s * x0, s * x1, s * x2, s * x3, s * x4, s * x5
            )
            out.extend(
                lie.log_parts(
                    a00 * b00 + a01 * b10,
                    a00 * b01 + a01 * b11,
                    a10 * b00 + a11 * b10,
                    a10 * b01 + a11 * b11,
                    a00 * b02 + a01 * b12 + a02,
                    a10 * b02 + a11 * b12 + a12,
                )
            )
        return np.array(out, dtype=np.float64)

    def times(self, h: float) -> FloatArray:
        """The control ticks 0, h, 2h, … up to the first tick at or past the end (s)."""
        if not (math.isfinite(h) and h > 0.0):
            raise ConfigError("the sampling period h must be > 0 s", key="h")
        n = math.ceil(self.duration / h - 1e-9)
        return np.arange(n + 1, dtype=np.float64) * h

    def samples(self, h: float) -> FloatArray:
        """The reference at every control tick, (n, 6k); see :meth:`times`."""
        return np.stack([self.sample(float(t)) for t in self.times(h)])
