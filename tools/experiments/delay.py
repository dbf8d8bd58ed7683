"""The delay experiment: a ramp tracked with 0–3 frames of camera delay, with and without
delay compensation (issue #16 item 2; beyond the thesis).

What runs: the controller's own pure parts, stepped on virtual time against the simulated
cell's geometry without rendering: the arm's forward kinematics and marker
(:mod:`drivers.sim.model`), the default scene's two cameras as exact pinholes with 0.1 px
dot noise, frames exposed at 30 Hz and delivered ``n`` frame periods later, the control
law at 50 Hz (:class:`cell.core.control.Controller`, the cell's default gains and joint
speed limit), and a robot that follows its set-point with the simulator's 30 ms servo lag.
The Jacobian is calibrated on that plant with the cell's own plan
(:class:`cell.core.jacobian.CalibrationPlan`). Compensation is the runtime's: the loop's
joint ring (:class:`cell.runtime.joint_history.JointHistory`) read at each tick, and
:func:`cell.core.delay.predict_pose` on each camera's newest frame.

Measured: the true tracking error, the RMS over the ramp's ticks of the noise-free marker
image's distance from the reference trajectory's image at the same instant (px), at the
default gain P = 4/s and at P = 15/s, where three frames of delay (five ticks) put the
uncompensated loop beyond its linear stability bound (hGP = 0.3 against 2·sin(π/22) ≈ 0.28
for a five-tick delay; the delay-free bound, which the cell checks, is 2): it oscillates,
bounded only by the joint speed clamp. The peak error over the ramp is reported beside the
RMS.

The full run (not ``--quick``) also runs the product end to end: the runtime and the
rendered simulated cell on virtual time (320×240 stereo cameras with ``delay_ms`` set to
n frame periods, ``control.delay_compensation`` on and off, the default gains), teaching a
pose 150 mm / 15° away by showing and servoing back along the same 3 s ramp; the error is
the simulator's exact marker image (``truth()["marker_px"]``) against the servo's reference
trajectory at every instant the event loop sees during the ramp.
"""

from __future__ import annotations

import asyncio
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cell.config import parse_config
from cell.core.control import ControlConfig, Controller, affine_pose, pose_points
from cell.core.delay import predict_pose
from cell.core.errors import NotCalibrated
from cell.core.jacobian import CalibrationPlan, JacobianEstimate, estimate_from_stops
from cell.core.trajectory import AffineTrajectory
from cell.core.types import FloatArray
from cell.runtime.coordinator import build_runtime
from cell.runtime.joint_history import JointHistory
from drivers.sim import model
from drivers.sim.config import load_scene
from drivers.sim.optics import PinholeCamera
from tools.experiments.base import Context, ExperimentResult

CAMERA_HZ = 30.0
CONTROL_HZ = 50.0
SERVO_LAG_S = 0.03  # the simulated arm's (drivers/sim/model.py parameter table)
NOISE_PX = 0.1
MAX_SPEED = math.radians(30.0)  # control.max_joint_speed_deg_s default
# The move: the runtime benchmark's taught offset (150 mm, 15° of the tool), as a ramp.
MOVE_DEG = (5.0, -3.0, 4.0, 10.0, 8.0, 8.0)
RAMP_S = 3.0
GAINS = (4.0, 15.0)  # P (1/s): the cell's default, and one a delay of 3 frames destabilises
DELAYS = (0, 1, 2, 3)  # frames of camera delivery delay
DIVERGED_PX = 200.0  # a run whose error passes this is reported as diverged


@dataclass
class Plant:
    """The simulated cell's arm, marker and cameras as geometry: q (rad) -> dots (k, 4, 2) px."""

    cameras: list[PinholeCamera]
    rng: np.random.Generator

    @classmethod
    def default_cell(cls, seed: int) -> Plant:
        return cls([c.pinhole() for c in load_scene(None).cameras], np.random.default_rng(seed))

    def image(self, q: FloatArray) -> FloatArray:
        tcp = model.forward_kinematics(q)
        world = model.marker_points_tool() @ tcp[:3, :3].T + tcp[:3, 3]
        return np.stack([cam.project(world) for cam in self.cameras])

    def observe(self, q: FloatArray) -> FloatArray:
        pts = self.image(q)
        return pts + self.rng.normal(scale=NOISE_PX, size=pts.shape)


def calibrate(plant: Plant, q0: FloatArray) -> tuple[FloatArray, JacobianEstimate]:
    """The reference image (mean of still frames at q0) and J from the cell's test moves."""
    plan = CalibrationPlan()
    lo, hi = model.IRB2000.limits
    reference = np.mean([plant.observe(q0) for _ in range(plan.start_frames)], axis=0)
    stops = plan.stops(q0, lo, hi)
    samples = [
        np.stack([affine_pose(reference, plant.observe(s.q)) for _ in range(s.frames)])
        for s in stops
    ]
    return reference, estimate_from_stops(stops, samples)


def ramp_run(
    plant: Plant,
    reference: FloatArray,
    est: JacobianEstimate,
    delay_frames: int,
    compensate: bool,
    p: float,
) -> dict[str, Any]:
    """One ramp on virtual time; the tracking error per tick (px) and whether it diverged."""
    h = 1.0 / CONTROL_HZ
    frame_s = 1.0 / CAMERA_HZ
    delay_s = delay_frames * frame_s
    ctl = Controller(ControlConfig(h=h, p=p, max_joint_speed=(MAX_SPEED,) * 6), est)
    q0 = model.IRB2000.home.copy()
    goal = plant.image(q0 + np.radians(MOVE_DEG))
    traj = AffineTrajectory.line(
        affine_pose(reference, plant.image(q0)), affine_pose(reference, goal), RAMP_S, "ramp"
    )
    q, q_cmd = q0.copy(), q0.copy()
    # The camera runs before the move, the robot standing at q0: frames are in flight.
    n_frame = -(delay_frames + 1)
    t = n_frame * frame_s
    history = JointHistory(64)
    history.append(t, q)
    state = ctl.initial_state()
    in_flight: list[tuple[float, float, FloatArray]] = []  # (arrival, exposure, dots)
    newest: tuple[float, FloatArray] | None = None
    errors: list[float] = []
    for tick in range(1, round(RAMP_S * CONTROL_HZ) + 1):
        t_tick = tick * h
        # Frames exposed up to this tick: the robot moves between events (first-order lag).
        while n_frame * frame_s <= t_tick + 1e-12:
            t_e = n_frame * frame_s
            q = q_cmd + (q - q_cmd) * math.exp(-(t_e - t) / SERVO_LAG_S)
            t = t_e
            in_flight.append((t_e + delay_s, t_e, plant.observe(q)))
            n_frame += 1
        q = q_cmd + (q - q_cmd) * math.exp(-(t_tick - t) / SERVO_LAG_S)
        t = t_tick
        for arrival, t_e, dots in list(in_flight):
            if arrival <= t_tick + 1e-12:
                newest = (t_e, dots)
                in_flight.remove((arrival, t_e, dots))
        history.append(t_tick, q)
        assert newest is not None  # frames exposed before the move have arrived
        t_e, dots = newest
        a = affine_pose(reference, dots)
        if compensate:
            a = predict_pose(a, est.jacobian, q - history.at(t_e))
        tt = t_tick - h  # the move's time at this tick (it began one tick before the first)
        dq, state, _ = ctl.step(state, a, traj.sample(tt), traj.sample(ctl.feed_forward_time(tt)))
        q_cmd = q_cmd + dq
        err = plant.image(q) - pose_points(reference, traj.sample(tt))
        errors.append(float(np.sqrt(np.mean(np.sum(err * err, axis=-1)))))
        if not math.isfinite(errors[-1]) or errors[-1] > DIVERGED_PX:
            return {"errors": errors, "diverged": True}
    return {"errors": errors, "diverged": False}


# The runtime's end-to-end ramp: the benchmark's taught offset, 320x240 cameras for speed.
RUNTIME_RESOLUTION = (320, 240)


def _runtime_cameras(delay_ms: float) -> list[dict[str, Any]]:
    out = []
    for cam in load_scene(None).cameras:
        raw = cam.model_dump(exclude_none=True)
        raw.update(resolution=list(RUNTIME_RESOLUTION), delay_ms=delay_ms)
        out.append(raw)
    return out


async def runtime_ramp(db: Path, delay_frames: int, compensate: bool) -> dict[str, Any]:
    """The ramp on the runtime + rendered simulated cell (virtual time); calibrates into
    ``db`` first when it holds no calibration. Returns the true tracking errors (px)."""
    raw = {
        "store": {"path": str(db)},
        "cameras": _runtime_cameras(delay_frames * 1e3 / CAMERA_HZ),
        "calibration": {"teach_frames": 30},
        "control": {"stale_ms": 300.0, "delay_compensation": compensate, "settle_s": 0.5},
    }
    cell = build_runtime(parse_config(raw))
    rt, world = cell.runtime, cell.world
    assert world is not None  # the simulated cell
    await rt.start()
    try:
        try:
            rt.calibration_info()
        except NotCalibrated:
            rec = await rt.wait_job(rt.start_calibration().id)
            if rec.state != "succeeded":
                return {"errors": [], "diverged": True, "error": rec.error}
        await rt.jog(delta_deg=list(MOVE_DEG))
        await rt.teach("delay-experiment")
        await rt.jog(delta_deg=[-x for x in MOVE_DEG])
        job = rt.start_move(target="delay-experiment", duration_s=RAMP_S, profile="ramp")
        errors: list[float] = []
        last: float | None = None
        while True:
            servo = rt._servo  # the running move's loop: its reference trajectory
            if servo is not None and servo.traj is not None and servo.ticks > 0:
                t = world.time - servo.t0
                if t > servo.traj.duration:
                    break
                if t != last:
                    last = t
                    truth = world.truth()
                    ref = pose_points(servo.req.reference, servo.traj.sample(t))
                    px = np.stack([truth["marker_px"][c] for c in servo.req.cameras])
                    errors.append(float(np.sqrt(np.mean(np.sum((px - ref) ** 2, axis=-1)))))
            if rt._job is None or rt._job.task.done():
                rec = await rt.wait_job(job.id)
                return {"errors": errors, "diverged": True, "error": rec.error}
            await asyncio.sleep(0)
        await rt.cancel_job(job.id)  # the ramp is what is measured, not the settle
        return {"errors": errors, "diverged": False}
    finally:
        await rt.close()


def _rms(errors: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(errors))))


def run(ctx: Context) -> ExperimentResult:
    """Tracking error along a ramp against the camera delay, compensated and not."""
    delays = (0, 3) if ctx.quick else DELAYS
    gains = GAINS[:1] if ctx.quick else GAINS
    plant = Plant.default_cell(ctx.seed)
    reference, est = calibrate(plant, model.IRB2000.home.copy())
    points = [(p, d, c) for p in gains for d in delays for c in (False, True)]
    runs: dict[tuple[float, int, bool], dict[str, Any]] = {}
    for p, d, comp in ctx.sweep(points, "delay: ramps per gain, delay and compensation"):
        # the same noise for every run of a sweep point
        plant.rng = np.random.default_rng(ctx.seed + 17 * d)
        runs[(p, d, comp)] = ramp_run(plant, reference, est, d, comp, p)

    def cell(p: float, d: int, comp: bool) -> float | None:
        r = runs[(p, d, comp)]
        return None if r["diverged"] else _rms(r["errors"])

    def peak(p: float, d: int, comp: bool) -> float | None:
        r = runs[(p, d, comp)]
        return None if r["diverged"] else float(max(r["errors"]))

    columns = [
        "plant",
        "P (1/s)",
        "delay (frames)",
        "delay (ms)",
        "RMS error, uncompensated (px)",
        "RMS error, compensated (px)",
        "uncompensated / compensated",
        "peak, uncompensated (px)",
        "peak, compensated (px)",
    ]
    rows: list[list[Any]] = []
    for p in gains:
        for d in delays:
            plain, fixed = cell(p, d, False), cell(p, d, True)
            ratio = None if plain is None or fixed is None else round(plain / fixed, 2)
            rows.append(
                [
                    "geometry",
                    p,
                    d,
                    round(d * 1e3 / CAMERA_HZ, 1),
                    _round(plain),
                    _round(fixed),
                    ratio,
                    _round(peak(p, d, False)),
                    _round(peak(p, d, True)),
                ]
            )
    runtime: dict[tuple[int, bool], dict[str, Any]] = {}
    if not ctx.quick:
        points_rt = [(d, c) for d in delays for c in (False, True)]
        with tempfile.TemporaryDirectory() as tmp:
            db = Path(tmp) / "delay.db"
            for d, comp in ctx.sweep(points_rt, "delay: runtime + rendered sim ramps"):
                runtime[(d, comp)] = asyncio.run(runtime_ramp(db, d, comp))
        for d in delays:
            r0, r1 = runtime[(d, False)], runtime[(d, True)]
            plain = None if r0["diverged"] else _rms(r0["errors"])
            fixed = None if r1["diverged"] else _rms(r1["errors"])
            rows.append(
                [
                    "runtime",
                    GAINS[0],
                    d,
                    round(d * 1e3 / CAMERA_HZ, 1),
                    _round(plain),
                    _round(fixed),
                    None if plain is None or fixed is None else round(plain / fixed, 2),
                    _round(None if r0["diverged"] else max(r0["errors"])),
                    _round(None if r1["diverged"] else max(r1["errors"])),
                ]
            )
    figures = _plots(ctx, runs, gains, delays)
    p0, dmax = gains[0], delays[-1]
    summary = (
        f"At P = {p0:g}/s with {dmax} frames ({dmax * 1e3 / CAMERA_HZ:.0f} ms) of delay the "
        f"ramp is tracked to {_fmt(cell(p0, dmax, True))} px RMS compensated against "
        f"{_fmt(cell(p0, dmax, False))} px "
        f"uncompensated (delay-free: {_fmt(cell(p0, 0, False))} px uncompensated, "
        f"{_fmt(cell(p0, 0, True))} px compensated)."
    )
    if len(gains) > 1:
        p1 = gains[1]
        summary += (
            f" At P = {p1:g}/s, beyond the delayed loop's stability bound, {dmax} frames "
            f"of delay leave {_fmt(cell(p1, dmax, False))} px RMS (peak "
            f"{_fmt(peak(p1, dmax, False))} px) uncompensated and "
            f"{_fmt(cell(p1, dmax, True))} px (peak {_fmt(peak(p1, dmax, True))} px) "
            "compensated."
        )
    if runtime:
        r0, r1 = runtime[(dmax, False)], runtime[(dmax, True)]
        summary += (
            f" End to end (runtime + rendered sim, {dmax} frames of delay_ms): "
            f"{_fmt(None if r1['diverged'] else _rms(r1['errors']))} px compensated against "
            f"{_fmt(None if r0['diverged'] else _rms(r0['errors']))} px uncompensated."
        )
    return ExperimentResult(
        key="delay",
        title="Camera delay and its compensation",
        thesis_ref="§3.5, Fig. 3.3 (latency blocks); beyond the thesis",
        thesis_claim=(
            "The thesis draws the latencies of network transfer and image processing into "
            "its control scheme (Fig. 3.3) but neglects them in the analysis (eq. 3.21–3.35) "
            "and does not compensate them."
        ),
        measured_summary=summary,
        agrees=None,
        method=(
            "pure core on the simulated cell's geometry, virtual time: cell.core.control "
            "(default gains, 50 Hz), cell.core.delay + the runtime's JointHistory for the "
            "compensation, the default scene's stereo pinholes at 30 Hz with 0.1 px noise, "
            "frames delivered 0–3 frame periods after exposure, a robot with the sim's 30 ms "
            f"servo lag; J calibrated on that plant; a {RAMP_S:g} s ramp of the tool by "
            "150 mm and 15°. Error: noise-free marker image against the reference image at "
            "the same instant, RMS over the ramp's ticks. Rows 'runtime' (full run only): "
            "the runtime and the rendered simulated cell on virtual time, 320×240 cameras "
            "with delay_ms, control.delay_compensation on/off, error from the simulator's "
            "truth against the servo's reference"
        ),
        columns=columns,
        rows=rows,
        figures=figures,
        data={
            "camera_hz": CAMERA_HZ,
            "control_hz": CONTROL_HZ,
            "servo_lag_s": SERVO_LAG_S,
            "runs": [
                {
                    "p": p,
                    "delay_frames": d,
                    "compensated": comp,
                    "diverged": r["diverged"],
                    "rms_px": None if r["diverged"] else _rms(r["errors"]),
                    "errors_px": r["errors"],
                }
                for (p, d, comp), r in runs.items()
            ],
            "runtime_runs": [
                {
                    "delay_frames": d,
                    "compensated": comp,
                    "diverged": r["diverged"],
                    "error": r.get("error"),
                    "rms_px": None if r["diverged"] else _rms(r["errors"]),
                    "errors_px": r["errors"],
                }
                for (d, comp), r in runtime.items()
            ],
        },
        notes=(
            "Uncompensated, the feedback reads the marker one delay behind and drives it "
            "ahead of the reference by the ramp's speed times the delay; compensated, each "
            "camera's pose is moved by J·Δq, the measured joint motion since its frame's "
            "exposure (control.delay_compensation, on by default)."
        ),
    )


def _round(x: float | None) -> float | str:
    return "diverged" if x is None else round(x, 3)


def _fmt(x: float | None) -> str:
    return "diverged" if x is None else f"{x:.3f}"


def _plots(
    ctx: Context,
    runs: dict[tuple[float, int, bool], dict[str, Any]],
    gains: tuple[float, ...],
    delays: tuple[int, ...],
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for p in gains:
        for comp, style in ((False, "o--"), (True, "s-")):
            ys = [
                math.nan if runs[(p, d, comp)]["diverged"] else _rms(runs[(p, d, comp)]["errors"])
                for d in delays
            ]
            label = f"P = {p:g}/s, " + ("compensated" if comp else "uncompensated")
            ax.plot(list(delays), ys, style, label=label)
    ax.set_xlabel("camera delay (frames at 30 Hz)")
    ax.set_ylabel("RMS tracking error along the ramp (px)")
    ax.set_xticks(list(delays))
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Ramp tracking against camera delay (missing points: diverged)")
    names = [ctx.save_figure(fig, "delay_rms.png")]

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    p, d = gains[0], delays[-1]
    h = 1.0 / CONTROL_HZ
    for comp in (False, True):
        errs = runs[(p, d, comp)]["errors"]
        label = ("compensated" if comp else "uncompensated") + f", {d} frames of delay"
        ax.plot([h * (i + 1) for i in range(len(errs))], errs, label=label)
    errs0 = runs[(p, 0, False)]["errors"]
    ax.plot([h * (i + 1) for i in range(len(errs0))], errs0, ":", label="no delay, uncompensated")
    ax.set_xlabel("time along the ramp (s)")
    ax.set_ylabel("tracking error (px)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Tracking error along the ramp, P = {p:g}/s")
    names.append(ctx.save_figure(fig, "delay_tracking.png"))
    return names
