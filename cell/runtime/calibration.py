"""Calibration: the test movements that estimate the image Jacobian, and the still frames.

The robot visits the plan's stops (:class:`~cell.core.jacobian.CalibrationPlan`), standing
still at each while every camera delivers a few frames; the first stop's mean image is the
reference image, and each stop's affine pose against it gives one column's finite
difference. The estimate (J, the per-mode noise σ, diagnostics) is stored with the
reference image and becomes the active calibration.

:class:`Stills` collects frames from a robot standing still; teaching and the servo's first
image use it too.
"""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cell.config import CalibrationConfig
from cell.core import arrival, control, jacobian
from cell.core.errors import JacobianIllConditioned, MarkerNotVisible, NotCalibrated
from cell.core.keepout import check_keep_out_path
from cell.core.safety import SafetyLimits
from cell.core.types import FloatArray, Image, MarkerDetection
from cell.runtime.clock import Clock
from cell.runtime.pipeline import MeasurementStore
from cell.runtime.store import Store
from cell.vision.dice import DiceConfig, find_dice
from cell.vision.elevation import elevation_warnings

#: The cameras' latest images, each with the marker detection in it (or None): what the
#: cell sees as it stands (camera name -> (BGR image, detection)).
Views = Mapping[str, tuple[Image, MarkerDetection | None]]

SETTLE_S = 0.25  # after a point-to-point move, before frames count as still (s)
# A noisier camera teaches longer, up to this many seconds of its frames: /teach answers
# when the frames are in, and clients wait for it (try-move: 30 s).
TEACH_S_MAX = 10.0
TEACH_MIN_FRAMES = 10  # what a teach takes at the least, where frames come slower than that
# The wrist (J4–J6, indices): its test steps grow with the noise (calibration_steps_deg).
WRIST_JOINTS = (3, 4, 5)
WRIST_STEP_SCALE_MAX = 3.0


class Stills:
    """Frames of a marker standing still, from the measurement store.

    Args:
        measurements: the pipeline's measurements.
        rates_hz: camera name -> frame rate (Hz), to bound the wait.
        clock: the cell clock.
        joints: reads the robot's joint position (rad); with it, a settle right after
            another (the joints read exactly as they did at its end) is not waited again.
    """

    def __init__(
        self,
        measurements: MeasurementStore,
        rates_hz: dict[str, float],
        clock: Clock,
        joints: Callable[[], Awaitable[FloatArray]] | None = None,
    ):
        self.measurements = measurements
        self.rates_hz = rates_hz
        self.clock = clock
        self._joints = joints
        self._settled_q: FloatArray | None = None  # the joints at the end of the last settle

    async def settle(self) -> None:
        """Let a point-to-point move's last vibration die out, and the pipeline take the
        frames after it (on virtual time a driver's move shows none: the tracker's filter
        restarts after the jump): :data:`SETTLE_S`. Not again when the joints read exactly
        what they read at the end of the last settle: nothing has moved since (a jog's
        settle, then a collect at once); a real arm's encoders, which flicker, settle
        each time."""
        if (
            self._joints is not None
            and self._settled_q is not None
            and np.array_equal(await self._joints(), self._settled_q)
        ):
            return
        await self.clock.sleep(SETTLE_S)
        if self._joints is not None:
            self._settled_q = np.array(await self._joints(), dtype=float)

    async def collect(
        self,
        n: int,
        cameras: list[str],
        *,
        at_least: int | None = None,
        within_s: float | None = None,
    ) -> dict[str, list[FloatArray]]:
        """Wait for ``n`` new raw marker detections (4, 2) px from each camera.

        With ``within_s``, no longer than that once every camera has ``at_least`` frames:
        then as many as the slowest camera has delivered (cameras slower than their rate,
        a loaded renderer, would otherwise keep a teach past a client's timeout).

        Raises:
            MarkerNotVisible: a camera did not deliver ``n`` (or ``at_least``) within three
                frame periods each, plus a second.
        """
        await self.settle()
        last = {c: self.measurements.newest_seq(c) for c in cameras}
        # Exposed after the settle, not only delivered after it: a camera with a delivery
        # delay still has frames of the motion in flight.
        still_from = self.clock.now()
        rate = min(self.rates_hz[c] for c in cameras)
        # at_least counts only with within_s: without it every camera owes n frames
        least = n if within_s is None or at_least is None else min(n, at_least)
        limit = self.clock.now() + 3.0 * least / rate + 1.0
        enough_at = None if within_s is None else self.clock.now() + within_s
        if enough_at is not None:
            limit = max(limit, enough_at)
        got: dict[str, list[FloatArray]] = {c: [] for c in cameras}
        while True:
            # Gathered as they come, each frame (seq) once: the store keeps only a short
            # history, fewer frames than calibration.teach_frames may ask for.
            for c in cameras:
                for m in self.measurements.since(c, last[c]):
                    last[c] = max(last[c], m.seq)
                    if m.raw is not None and m.t_capture >= still_from:
                        got[c].append(m.raw)
            if all(len(v) >= n for v in got.values()):
                return {c: v[:n] for c, v in got.items()}
            have = min(len(v) for v in got.values())
            if enough_at is not None and have >= least and self.clock.now() >= enough_at:
                return {c: v[:have] for c, v in got.items()}
            if self.clock.now() > limit:
                missing = [c for c, v in got.items() if len(v) < least]
                raise MarkerNotVisible(
                    f"the marker is not visible in camera(s) {', '.join(missing)}",
                    cameras=missing,
                )
            await self.clock.sleep(0.5 / rate)

    async def fresh_points(self, cameras: list[str]) -> FloatArray:
        """The newest filtered marker points per camera (k, 4, 2) px, waiting for one
        where there is none."""
        pts = []
        for c in cameras:
            m = self.measurements.latest(c)
            if m is None or m.points is None:
                await self.collect(1, [c])
                m = self.measurements.latest(c)
            if m is None or m.points is None:
                raise MarkerNotVisible(f"the marker is not visible in camera {c}", cameras=[c])
            pts.append(m.points)
        return np.stack(pts)


@dataclass(frozen=True)
class ActiveCalibration:
    """The calibration the controller uses.

    Attributes:
        id: the stored calibration's id.
        cameras: its cameras, in the order of J's row blocks.
        reference: the reference marker image (k, 4, 2) px.
        estimate: the Jacobian estimate.
    """

    id: str
    cameras: list[str]
    reference: FloatArray
    estimate: jacobian.JacobianEstimate


def active_calibration(store: Store, present: list[str]) -> ActiveCalibration:
    """The active calibration, checked against the cameras ``present`` on this cell.

    Raises:
        NotCalibrated: there is none, or it uses a camera this cell does not have.
    """
    rec = store.active_calibration()
    if rec is None:
        raise NotCalibrated("the cell is not calibrated yet; run a calibration first")
    missing = [c for c in rec.cameras if c not in present]
    if missing:
        raise NotCalibrated(
            f"the active calibration uses cameras {missing} that this cell does not have; "
            "calibrate again"
        )
    return ActiveCalibration(
        id=rec.id,
        cameras=list(rec.cameras),
        reference=np.asarray(rec.estimate["reference_points"], dtype=float),
        estimate=jacobian.JacobianEstimate.from_dict(rec.estimate["estimate"]),
    )


@dataclass(frozen=True)
class CalibrationResult:
    """What a calibration job reports.

    Attributes:
        calibration_id: the stored calibration, now active.
        condition_number: of the weighted Jacobian W·J.
        singular_values: of W·J.
        warnings: the diagnostics' findings (code, message, details).
    """

    calibration_id: str
    condition_number: float
    singular_values: list[float]
    warnings: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True)
class CalibrationInfo:
    """The active calibration, for ``GET /calibration``.

    Attributes:
        id, created_at: the stored calibration (Unix time, s).
        cameras: in the order their rows are stacked in J.
        joints_deg: the joint pose of the test movements (deg).
        jacobian: J, 6k rows × 6 joints (per rad).
        sigma: the noise σ of each of the 6k affine modes.
        singular_values, condition_number, rank, weak_modes, warnings: of W·J.
        diagnostics: every diagnostic figure (:meth:`JacobianDiagnostics.to_dict`).
    """

    id: str
    created_at: float
    cameras: list[str]
    joints_deg: list[float]
    jacobian: list[list[float]]
    sigma: list[float]
    singular_values: list[float]
    condition_number: float | None
    rank: int
    weak_modes: list[str]
    warnings: list[dict[str, Any]]
    diagnostics: dict[str, Any]


def calibration_info(store: Store) -> CalibrationInfo:
    """The active calibration's Jacobian and diagnostics; raises ``NotCalibrated``."""
    rec = store.active_calibration()
    if rec is None:
        raise NotCalibrated("the cell is not calibrated yet; run a calibration first")
    est = jacobian.JacobianEstimate.from_dict(rec.estimate["estimate"])
    d = est.diagnostics.to_dict()
    return CalibrationInfo(
        id=rec.id,
        created_at=rec.created_at,
        cameras=list(rec.cameras),
        joints_deg=[math.degrees(x) for x in rec.joints],
        jacobian=est.jacobian.tolist(),
        sigma=est.sigma.tolist(),
        singular_values=d["singular_values"],
        condition_number=d["condition_number"],
        rank=d["rank"],
        weak_modes=d["weak_modes"],
        warnings=d["warnings"],
        diagnostics=d,
    )


async def calibrate(
    cfg: CalibrationConfig,
    *,
    cameras: list[str],
    limits: SafetyLimits,
    joints: Callable[[], Awaitable[FloatArray]],
    move_joints: Callable[[FloatArray], Awaitable[None]],
    stills: Stills,
    store: Store,
    progress: dict[str, Any],
    views: Callable[[], Views] | None = None,
) -> tuple[CalibrationResult, jacobian.JacobianEstimate]:
    """Make the test movements from where the robot stands and store the estimate.

    Args:
        cfg: the ``calibration`` config section.
        cameras: the cameras to calibrate, in the order of J's row blocks.
        limits: the plan stays within the limits less the margin.
        joints: reads the robot's joint position (rad).
        move_joints: a point-to-point joint move (rad) that returns on arrival.
        stills: still-frame collection.
        store: where the calibration is saved (and made active).
        progress: updated with the stop count for ``/status``.
        views: the cameras' latest images; read at the start pose, where the dice finder
            looks at the dice to check each camera's elevation (:func:`camera_findings`).

    Raises:
        JacobianIllConditioned: the weighted J is rank-deficient or worse than
            ``cfg.max_condition``; nothing is stored.
        MarkerNotVisible: a camera lost the marker at a stop.
        KeepOut: a test movement would end in, or cross, a keep-out box (before any motion).
    """
    q0 = (await joints()).copy()
    steps = cfg.step_deg if isinstance(cfg.step_deg, list) else [cfg.step_deg] * 6
    start_frames = max(cfg.frames, 10)
    progress.update(stop=1, of=1 + 6 * (2 if cfg.mode == "central" else 1))
    # The start pose first: its mean image is the reference image, and its frames' noise
    # sizes the wrist's test steps (calibration_steps_deg).
    pts = await stills.collect(start_frames, cameras)
    start = [np.stack([pts[n][f] for n in cameras]) for f in range(start_frames)]
    meter = control.AffinePoseMeter(np.mean(start, axis=0))
    findings = camera_findings(views()) if views is not None else []
    start_modes = np.stack([meter(f) for f in start])
    noise = float(np.max(arrival.dot_noise_px(np.maximum(start_modes.std(axis=0), 1e-9))))
    plan = jacobian.CalibrationPlan(
        steps_deg=calibration_steps_deg(
            cfg, steps, noise, q0, limits.safe_lower, limits.safe_upper
        ),
        central=cfg.mode == "central",
        frames=cfg.frames,
        start_frames=start_frames,
    )
    stops = plan.stops(q0, limits.safe_lower, limits.safe_upper)
    # every test movement against the keep-out boxes before the first one is made
    for i, stop in enumerate(stops[1:], start=1):
        check_keep_out_path(limits.keep_out, stops[i - 1].q, stop.q, f"calibration stop {i}")
    samples: list[FloatArray] = [start_modes]
    reached: list[FloatArray] = [(await joints()).copy()]
    for i, stop in enumerate(stops[1:], start=1):
        progress.update(stop=i + 1, of=len(stops))
        await move_joints(stop.q)
        pts = await stills.collect(stop.frames, cameras)
        frames = [np.stack([pts[n][f] for n in cameras]) for f in range(stop.frames)]
        samples.append(np.stack([meter(f) for f in frames]))
        reached.append((await joints()).copy())
    estimate = jacobian.estimate_from_stops(
        stops, samples, reached, sigma_floor=sigma_floor(meter.reference, cfg.accuracy_px)
    )
    diag = estimate.diagnostics
    cond = float(diag.condition_number)
    if not math.isfinite(cond) or cond > cfg.max_condition or diag.rank < 6:
        raise JacobianIllConditioned(
            f"the Jacobian is ill-conditioned (condition number {cond:.3g}, rank "
            f"{diag.rank}); place the cameras so they see the marker from more "
            "different directions",
            condition_number=cond if math.isfinite(cond) else None,
            rank=diag.rank,
            warnings=[w.to_dict() for w in diag.warnings],
        )
    record = {"estimate": estimate.to_dict(), "reference_points": meter.reference.tolist()}
    rec = await store.write(store.save_calibration, cameras, q0.tolist(), record)
    result = CalibrationResult(
        calibration_id=rec.id,
        condition_number=cond,
        singular_values=diag.singular_values.tolist(),
        warnings=[w.to_dict() for w in diag.warnings] + findings,
    )
    return result, estimate


def camera_findings(views: Views, dice: DiceConfig | None = None) -> list[dict[str, Any]]:
    """Warnings about cameras too low or too high for the dice finder, from the dice each
    camera sees now (:func:`cell.vision.elevation.elevation_warnings`); the marker's
    own blue plate is excluded with its detection."""
    seen = {
        cam: find_dice(image, dice, exclude=[det] if det is not None else [])
        for cam, (image, det) in views.items()
    }
    return elevation_warnings(seen)


def sigma_floor(reference: FloatArray, accuracy_px: float) -> FloatArray:
    """Per-mode noise floor (6k) from the tracker's accuracy and each marker image's size.

    Still frames show only the temporal noise; a tracker's systematic sub-pixel errors do
    not flicker. Flooring σ at the accuracy keeps one noise-free camera from taking all the
    weight in J⁺_W (:func:`cell.core.arrival.systematic_floor`).
    """
    return arrival.systematic_floor(reference, accuracy_px)


def calibration_steps_deg(
    cfg: CalibrationConfig,
    steps_deg: list[float],
    noise_px: float,
    q0: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
) -> tuple[float, ...]:
    """The test step per joint (deg): ``steps_deg``, the wrist's larger on noisier cameras.

    The wrist joints (:data:`WRIST_JOINTS`) turn the marker about itself and move its small
    image least, so their Jacobian columns read the noise worst: on cameras 30° apart at
    3.5 m with 0.3 px, 3° steps leave those columns 7, 11 and 22 % wrong (the arm's joints
    under 1 %), and that error more than doubled the noise a frame adds to the tool at a
    goal 13° away (11.4 mm against 5.6 mm with the true J). A column's error falls as
    σ/step, so a wrist step grows with the dot noise ``noise_px`` over
    ``cfg.teach_noise_px`` (what the settings are sized for), at most
    :data:`WRIST_STEP_SCALE_MAX` times, and only as far as the limits ``lower``/``upper``
    (rad) leave room around ``q0``; never smaller than configured. With
    ``teach_noise_px`` None, the configured steps.
    """
    out = [float(s) for s in steps_deg]
    if cfg.teach_noise_px is None or not math.isfinite(noise_px):
        return tuple(out)
    scale = min(WRIST_STEP_SCALE_MAX, max(1.0, noise_px / cfg.teach_noise_px))
    for j in WRIST_JOINTS:
        room = math.degrees(min(q0[j] - lower[j], upper[j] - q0[j]))
        want = abs(out[j]) * scale
        out[j] = math.copysign(max(abs(out[j]), min(want, room)), out[j])
    return tuple(out)


def teach_frame_count(cfg: CalibrationConfig, sigma: FloatArray, rate_hz: float) -> int:
    """How many still frames a teach averages, for the calibrated mode noise ``sigma`` (6k)
    and the slowest camera's frame rate ``rate_hz``.

    ``cfg.teach_frames`` is sized for dots of ``cfg.teach_noise_px``; the noisiest camera's
    dot noise σ (:func:`cell.core.arrival.dot_noise_px`) asks for ``teach_frames·(σ/
    teach_noise_px)²`` frames, so that the taught dots' standard error, σ/√frames, stays
    what it is at that noise; never fewer than ``teach_frames``, and no more than
    :data:`TEACH_S_MAX` of frames beyond it. Why: the taught target's error adds to the
    settle's at the goal (variance σ₁²·(1/N_teach + 1/N_settle)) and, unlike the settle's,
    no waiting removes it later. ``teach_noise_px`` None: always ``teach_frames``.
    """
    n = cfg.teach_frames
    if cfg.teach_noise_px is None:
        return n
    noise = float(np.max(arrival.dot_noise_px(sigma)))
    want = math.ceil(n * max(1.0, (noise / cfg.teach_noise_px) ** 2) - 1e-9)
    return int(max(n, min(want, math.floor(TEACH_S_MAX * rate_hz))))
