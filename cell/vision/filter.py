"""The per-camera filter after the marker tracker (thesis §3.7.7), and the bound on its α.

:class:`MarkerFilter` takes each camera's detections in turn and rejects outliers (a dot
jumping more than ``max_jump_px`` between frames), rejects detections that are not an affine
image of the reference points (the marker's dot layout, or a reference image) by more than
``max_affine_px``, and averages the rest exponentially with the factor α.

α has the thesis's lower bound (eq. 3.39) ``1 ≥ α ≥ f_controller / f_camera``
(:func:`alpha_lower_bound`, :meth:`FilterConfig.check_rates`): the averager must settle
within about one controller period, or the controller acts on lagging points.

:class:`FilterConfig` is the config file's ``tracker.filter`` section; a setting out of
range raises :class:`~cell.core.errors.ConfigError` naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field

from cell.core import lie
from cell.core.errors import ConfigError
from cell.core.types import FloatArray, MarkerDetection
from cell.vision.settings import Settings

__all__ = ["FilterConfig", "FilterStatus", "MarkerFilter", "alpha_lower_bound"]


def alpha_lower_bound(controller_rate_hz: float, camera_rate_hz: float) -> float:
    """The thesis's lower bound for the averaging factor α (eq. 3.39), clipped to 1.

    ``1 ≥ α ≥ f_controller / f_camera`` (both in Hz): the averager must settle within about
    one controller period, or the controller sees stale, lagging points. A controller as
    fast as the camera or faster (the default cell: 50 Hz against 30 Hz) leaves only α = 1.

    Raises:
        ConfigError: for a rate that is not positive (key ``control.rate_hz`` or
            ``camera.rate_hz``).
    """
    for key, rate in (("control.rate_hz", controller_rate_hz), ("camera.rate_hz", camera_rate_hz)):
        if not rate > 0:
            raise ConfigError(f"{key}: must be positive (got {rate!r})", key=key, value=rate)
    return min(1.0, controller_rate_hz / camera_rate_hz)


class FilterConfig(Settings):
    """Settings of :class:`MarkerFilter` (config key ``tracker.filter``).

    Attributes:
        alpha: exponential-averaging factor in (0, 1]; 1 passes detections through. The
            thesis's bound (eq. 3.39) is ``α ≥ f_controller / f_camera``; see
            :func:`alpha_lower_bound` and :meth:`check_rates`.
        max_jump_px: a detection with any dot farther than this (px) from its predecessor is
            an outlier; the filter holds the last value and counts it.
        max_affine_px: largest RMS residual (px) of the affine fit of the reference points to
            a detection; beyond it the frame is rejected. Ignored while no reference is set.
        reacquire_after: after this many consecutive rejected or missing frames the next
            detection restarts the filter instead of being compared with stale values.
    """

    section = "tracker.filter"

    alpha: float = Field(
        1.0,
        gt=0.0,
        le=1.0,
        description="exponential averaging F ← F + α(F_new − F); at least "
        "control.rate_hz / camera rate (thesis eq. 3.39)",
    )
    max_jump_px: float = Field(
        25.0, gt=0.0, description="a dot moving further between frames is an outlier, px"
    )
    max_affine_px: float = Field(
        3.0,
        gt=0.0,
        description="largest RMS residual of the affine fit of the marker's dot layout to a "
        "detection, px; beyond it the frame is rejected",
    )
    reacquire_after: int = Field(
        5, ge=1, description="after this many bad frames the next detection restarts the filter"
    )

    def check_rates(
        self, controller_rate_hz: float, camera_rate_hz: float, *, camera: str | None = None
    ) -> None:
        """Refuse an α below the eq. 3.39 bound for these rates (Hz).

        Raises:
            ConfigError: key ``tracker.filter.alpha``, naming the bound and both rates.
        """
        bound = alpha_lower_bound(controller_rate_hz, camera_rate_hz)
        if self.alpha >= bound - 1e-12:
            return
        which = f"camera {camera!r}" if camera else "the camera"
        key = "tracker.filter.alpha"
        raise ConfigError(
            f"{key} (or the flat tracker.alpha) = {self.alpha:g} is below the lower bound of "
            f"thesis eq. 3.39, α ≥ f_controller / f_camera = {controller_rate_hz:g} Hz / "
            f"{camera_rate_hz:g} Hz ({which}) = {bound:.3g}: the averager would lag the "
            f"control loop; set alpha to at least {bound:.3g} or lower control.rate_hz",
            key=key,
            value=self.alpha,
            bound=bound,
            controller_rate_hz=controller_rate_hz,
            camera_rate_hz=camera_rate_hz,
        )


FilterStatus = Literal["accepted", "restarted", "outlier", "inconsistent", "missing", "empty"]


@dataclass
class MarkerFilter:
    """Per-camera outlier rejection, affine-consistency check and exponential averaging.

    ``update`` takes each new tracker result (or ``None``) and returns the value to hand to
    the controller: the filtered detection, the held last value after a rejection, or
    ``None`` while nothing valid has been seen. ``status`` says which case the last call was.

    Attributes:
        config: the settings.
        reference: the 4×2 reference points of the affine-consistency check, or ``None``
            (no check): the marker's dot layout (mm, what the runtime gives it) or a
            reference image's dots (px). Any unit: the residual of the affine fit from them
            to a detection is in the detection's pixels.
        rejected_jumps: frames rejected because a dot jumped more than ``max_jump_px``.
        rejected_affine: frames rejected by the affine-consistency check.
        missing: frames with no detection.
        status: what the last :meth:`update` did.
    """

    config: FilterConfig = field(default_factory=FilterConfig)
    reference: FloatArray | None = None
    rejected_jumps: int = 0
    rejected_affine: int = 0
    missing: int = 0
    status: FilterStatus = "empty"
    _state: FloatArray | None = field(default=None, init=False, repr=False)
    _last_raw: FloatArray | None = field(default=None, init=False, repr=False)
    _held: MarkerDetection | None = field(default=None, init=False, repr=False)
    _bad_run: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.reference is not None:
            self.set_reference(self.reference)

    @property
    def rejections(self) -> int:
        """All rejected frames (jumps plus affine inconsistencies)."""
        return self.rejected_jumps + self.rejected_affine

    def set_reference(self, points: object) -> None:
        """Set the reference points (4×2, any unit) of the affine-consistency check.

        Raises:
            ConfigError: unless ``points`` are 4×2 finite values.
        """
        ref = np.asarray(points, dtype=np.float64)
        if ref.shape != (4, 2) or not bool(np.all(np.isfinite(ref))):
            raise ConfigError(
                f"filter.reference: must be 4×2 finite points (got {points!r})",
                key="filter.reference",
            )
        self.reference = ref

    def reset(self) -> None:
        """Forget the filter state (counters stay)."""
        self._state = None
        self._last_raw = None
        self._held = None
        self._bad_run = 0
        self.status = "empty"

    def update(self, detection: MarkerDetection | None) -> MarkerDetection | None:
        """Feed one tracker result; returns the filtered, or held, detection (or ``None``)."""
        cfg = self.config
        if detection is None:
            self.missing += 1
            self._bad_run += 1
            self.status = "missing"
            return self._held
        pts = np.asarray(detection.points, dtype=np.float64)
        rms = float("nan")
        if self.reference is not None:
            try:
                rms = lie.fit(self.reference, pts).rms_px
            except lie.AffineError:
                rms = float("inf")
            if not rms <= cfg.max_affine_px:
                self.rejected_affine += 1
                self._bad_run += 1
                self.status = "inconsistent"
                return self._held
        restart = self._state is None or self._bad_run >= cfg.reacquire_after
        if not restart:
            assert self._last_raw is not None
            jump = float(np.max(np.linalg.norm(pts - self._last_raw, axis=1)))
            if jump > cfg.max_jump_px:
                self.rejected_jumps += 1
                self._bad_run += 1
                self.status = "outlier"
                return self._held
        if restart or self._state is None:
            state = pts.copy()
            self.status = "accepted" if self._state is None else "restarted"
        else:
            state = self._state + cfg.alpha * (pts - self._state)
            self.status = "accepted"
        self._state = state
        self._last_raw = pts
        self._bad_run = 0
        self._held = MarkerDetection(
            points=state.copy(),
            blob_areas=np.asarray(detection.blob_areas, dtype=np.float64),
            polygon_fit_px=detection.polygon_fit_px,
            affine_rms_px=rms if self.reference is not None else detection.affine_rms_px,
        )
        return self._held
