"""The gain sweep at h = 1/20 s, up to and beyond 2/h (thesis §3.6.1 eq. 3.35, §4.2.3).

On the real runtime and simulated cell (virtual time), two cameras 45° apart at 3 m, once
with the thesis's virtual robot (``robot.motion: instant``: the joints jump to the
set-point; the safety layer's acceleration limit lifted too) and once with ours
(``dynamic``: speed and acceleration limits and a 30 ms lag).
Gains beyond the bound are refused by the cell (``UnstableGain``), so the sweep runs on
:class:`~tools.experiments.cellrun.UncheckedRuntime`, the harness's explicit unchecked
option, never through the API. Per gain: a 4 s ramp to a taught goal and the settle after
it; the measure is the RMS tracking error over the ramp's second half (after the ramp the
settle law lowers its gain as k/(1 + k·t), which would stabilise any gain).

The predictions: :func:`cell.core.control.check_stability`'s, the spectral radius of
Φ = I − h·J⁺_W·G·P·J_est with the cell's own estimate; the loop the cell really closes at
home, with the true J (the simulator's exact projection); and the estimated loop with one
tick of measurement delay (z² − z + h·P·μ = 0 per eigenvalue μ of J⁺_W·G·J_est), which is
what a camera frame taken at one tick and used at the next adds.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np

from cell.core.control import ControlConfig, check_stability, pose_points, rms_px
from cell.core.jacobian import JacobianEstimate
from drivers.sim.model import forward_kinematics
from tools.experiments import cellrun, geometry
from tools.experiments.base import Context, ExperimentResult
from tools.experiments.synthetic import HOME, Plant, cameras_from

H = 1.0 / 20.0
GOAL_DELTA_DEG = (3.0, -2.0, 2.0, 4.0, -3.0, 5.0)  # a goal about 60 mm and 7° from home
RAMP_S = 4.0  # long enough for a loop factor of 1.1 per tick to grow 2000-fold
FULL_GAINS = (5.0, 10.0, 20.0, 30.0, 35.0, 40.0, 45.0, 60.0, 80.0)
SHAKE_FACTOR = 10.0  # commanded-tool shaking, against the lowest gain's, above which: unstable
UNSTABLE_PX = 2.0  # RMS tracking error (2nd half of the ramp) above which: unstable


def _limit(mu: np.ndarray) -> float:
    """The largest P with |1 − h·P·μ| < 1 for every eigenvalue μ (1/s)."""
    return float(min(2.0 * z.real / (H * abs(z) ** 2) for z in mu if z.real > 0))


def predicted(
    est: JacobianEstimate, gains: np.ndarray, j_true: np.ndarray | None = None
) -> dict[str, Any]:
    """check_stability's spectral radius per gain and the gain where it reaches 1; the
    limit with one tick of delay; and, given the true Jacobian at home (the simulator's
    exact projection), the limit of the loop the cell really closes, I − h·P·J⁺_W·J."""
    rho = []
    mu: np.ndarray | None = None
    for p in gains:
        cfg = ControlConfig(h=H, p=float(p), max_joint_speed=(1.0,) * 6)
        rep = check_stability(cfg, est, raise_on_failure=False)
        rho.append(rep.spectral_radius)
        if mu is None:  # eigenvalues of J⁺_W·G·J_est, from Φ = I − h·P·K
            mu = (1.0 - rep.eigenvalues) / (H * float(p))
    assert mu is not None
    fine = np.linspace(0.1, 100.0, 1000)
    delayed = [max(abs(r) for m in mu for r in np.roots([1.0, -1.0, H * p * m])) for p in fine]
    over = [p for p, r in zip(fine, delayed, strict=True) if r >= 1.0]
    out: dict[str, Any] = {
        "gains": gains.tolist(),
        "spectral_radius": rho,
        "limit": _limit(mu),
        "limit_one_tick_delay": float(over[0]) if over else None,
        "mu": [[float(z.real), float(z.imag)] for z in mu],
        "limit_true_jacobian": None,
    }
    if j_true is not None:
        mu_true = np.linalg.eigvals(est.pinv @ j_true)
        out["limit_true_jacobian"] = _limit(mu_true)
        out["mu_true"] = [[float(z.real), float(z.imag)] for z in mu_true]
    return out


def _true_jacobian(cams: list[dict[str, Any]], reference: np.ndarray) -> np.ndarray:
    plant = Plant(cameras_from(cams), noise_px=0.0)
    return plant.true_jacobian(HOME, reference)


async def _sweep(
    ctx: Context, motion: str, gains: tuple[float, ...], quick: bool
) -> tuple[list[dict[str, Any]], JacobianEstimate | None, np.ndarray | None, dict[str, Any]]:
    cams = [
        geometry.camera(n, 3.0, az, quick=quick) for n, az in (("left", -22.5), ("right", 22.5))
    ]
    raw = geometry.cell_config(cams, quick)
    raw["robot"] = {"motion": motion}
    if motion == "instant":
        # The thesis's virtual robot had no dynamics at all: lift the cell's acceleration
        # limit too, which would otherwise hold an unstable loop to a small limit cycle.
        raw["safety"] = {"max_accel_deg_s2": 1e5}
    cell = await cellrun.open_cell(raw, unchecked=True)
    rt = cell.runtime
    assert isinstance(rt, cellrun.UncheckedRuntime)
    try:
        cal = await cellrun.calibrate(cell)
        if "error" in cal:
            return [], None, None, cal
        active = rt.active_calibration()
        est, j_true = active.estimate, _true_jacobian(cams, active.reference)
        goal = [h + d for h, d in zip(geometry.HOME_DEG, GOAL_DELTA_DEG, strict=True)]
        pose = await cellrun.teach_at(cell, "goal", goal, geometry.HOME_DEG)
        out: list[dict[str, Any]] = []
        ramp_s = 1.5 if quick else RAMP_S
        for p in ctx.sweep(gains, f"gain sweep ({motion} robot)"):
            rt.gain = p
            res = await cellrun.move(cell, "goal", pose, ramp_s)
            t0 = res.ticks[0][0] if res.ticks else 0.0
            ref = rt.active_calibration().reference
            after = [
                rms_px(pose_points(ref, m) - pose_points(ref, r))
                for t, m, r, _ in res.ticks
                if ramp_s / 2.0 < t - t0 <= ramp_s
            ]
            track = float(np.sqrt(np.mean(np.square(after)))) if after else math.inf
            tcp = np.array(
                [
                    1e3 * forward_kinematics(q)[:3, 3]
                    for t, _, _, q in res.ticks
                    if ramp_s / 2.0 < t - t0 <= ramp_s
                ]
            )
            shake = (
                float(np.sqrt(np.mean(np.sum(np.diff(tcp, 2, axis=0) ** 2, axis=1))))
                if len(tcp) > 2
                else math.inf
            )
            out.append(
                {
                    "gain": p,
                    "loop_gain_hp": H * p,
                    "state": res.state,
                    "code": res.code,
                    "ramp_tracking_px": track,
                    "tool_mm": res.tool_mm,
                    "tool_deg": res.tool_deg,
                    "shake_mm": shake,
                }
            )
            await rt.jog(joints_deg=geometry.HOME_DEG)  # every run starts from home
        # Unstable: a fault, the image error off the ramp, or the commanded tool shaking
        # (its tick-to-tick second difference) ten times the lowest gain's. The shaking is
        # the telling sign: a loop past its limit oscillates along the line of sight, which
        # the images see least (thesis Fig. 4.8 shows it in Cartesian space).
        base = float(out[0]["shake_mm"]) if out else math.inf
        for r in out:
            r["shake_ratio"] = r["shake_mm"] / base if base > 0 else math.inf
            r["stable"] = (
                r["code"] not in ("DIVERGED", "MARKER_NOT_VISIBLE", "FAULT")
                and r["ramp_tracking_px"] < UNSTABLE_PX
                and r["shake_ratio"] < SHAKE_FACTOR
            )
        return out, est, j_true, cal
    finally:
        await cell.close()


def _round(x: float, digits: int) -> float | None:
    return round(x, digits) if math.isfinite(x) else None


def _first_unstable(runs: list[dict[str, Any]]) -> float | None:
    bad = [r["gain"] for r in runs if not r["stable"]]
    return min(bad) if bad else None


def gain_sweep(ctx: Context) -> ExperimentResult:
    """Measured stability limit against check_stability's prediction, both robot models."""
    import matplotlib.pyplot as plt

    gains = (10.0, 45.0) if ctx.quick else FULL_GAINS
    motions = ("instant",) if ctx.quick else ("instant", "dynamic")
    runs: dict[str, list[dict[str, Any]]] = {}
    pred: dict[str, Any] = {}
    cals: dict[str, Any] = {}
    for motion in motions:
        out, est, j_true, cal = asyncio.run(_sweep(ctx, motion, gains, ctx.quick))
        runs[motion] = out
        cals[motion] = {k: cal.get(k) for k in ("condition_number", "error")}
        if est is not None and not pred:
            pred = predicted(est, np.linspace(1.0, 100.0, 100), j_true)
    limit = pred.get("limit")
    delayed = pred.get("limit_one_tick_delay")
    true_limit = pred.get("limit_true_jacobian")
    measured = {m: _first_unstable(r) for m, r in runs.items()}
    rows = []
    for i, p in enumerate(gains):
        row: list[Any] = [p, round(H * p, 3)]
        for m in motions:
            r = runs[m][i] if i < len(runs[m]) else None
            if r is None:
                row += [None, None, None]
                continue
            row += [
                "yes" if r["stable"] else f"no ({r['code'] or 'oscillates'})",
                _round(r["ramp_tracking_px"], 3),
                _round(r["shake_ratio"], 1),
            ]
        rows.append(row)
    inst = measured.get("instant")
    agrees = inst is not None and limit is not None and inst <= limit * 1.05
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for m in motions:
        xs = [r["gain"] for r in runs[m]]
        axes[0].plot(xs, [min(r["shake_ratio"], 1e4) for r in runs[m]], "o-", label=f"{m} robot")
        axes[1].plot(xs, [min(r["ramp_tracking_px"], 1e3) for r in runs[m]], "o-", label=m)
    lines = (
        (limit, "eq. 3.35 / check_stability", "--"),
        (true_limit, "with the true J at home", "-."),
        (delayed, "one tick of delay", ":"),
    )
    for x, label, style in lines:
        if x is not None:
            for ax in axes:
                ax.axvline(x, color="k", ls=style, label=f"{label}: {x:.1f}")
    axes[0].axhline(SHAKE_FACTOR, color="tab:red", lw=0.8)
    axes[0].set_ylabel("tool shaking on the ramp / the lowest gain's")
    axes[1].axhline(UNSTABLE_PX, color="tab:red", lw=0.8)
    axes[1].set_ylabel("RMS tracking error, 2nd half of the ramp (px)")
    for ax in axes[:2]:
        ax.set_yscale("log")
        ax.set_xlabel("gain P (1/s), h = 1/20 s")
    axes[0].legend(fontsize=7)
    if pred:
        axes[2].plot(pred["gains"], pred["spectral_radius"], label="ρ(I − h·J⁺_W·G·P·J_est)")
        axes[2].axhline(1.0, color="tab:red", lw=0.8)
        axes[2].set_xlabel("gain P (1/s)")
        axes[2].set_ylabel("spectral radius (check_stability)")
        axes[2].legend(fontsize=7)
    for ax in axes:
        ax.grid(True, alpha=0.3)

    def fmt(x: float | None) -> str:
        return f"none up to {max(gains):g}" if x is None else f"{x:g}"

    return ExperimentResult(
        key="gain",
        title="Gain sweep at h = 1/20 s, up to and beyond 2/h",
        thesis_ref="§3.6.1 eq. 3.35, §4.2.3, Fig. 4.8",
        thesis_claim="The discrete loop is stable for 0 ≤ G·P ≤ 2/h = 40 (eq. 3.35); on the "
        "virtual robot a gain of 35, near the limit, went unstable.",
        measured_summary=(
            f"check_stability predicts the limit at P = {limit:.1f} (with the true J at home "
            f"{true_limit:.1f}; with one tick of delay {delayed:.1f}). "
            if limit is not None and delayed is not None and true_limit is not None
            else ""
        )
        + "; ".join(f"{m} robot: first unstable gain {fmt(v)}" for m, v in measured.items())
        + ".",
        agrees=agrees,
        method=geometry.METHOD + "; two cameras 45° apart at 3 m, run on the harness's "
        "unchecked runtime (the stability check off, the watchdogs on)",
        columns=["P (1/s)", "h·P"]
        + [
            c
            for m in motions
            for c in (f"stable, {m} robot", f"tracking, {m} (px)", f"shaking, {m} (×)")
        ],
        rows=rows,
        figures=[ctx.save_figure(fig, "gain_sweep.png")],
        data={
            "h": H,
            "runs": runs,
            "prediction": pred,
            "measured_limit": measured,
            "calibration": cals,
        },
    )
