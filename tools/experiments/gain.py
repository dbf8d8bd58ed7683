"""The gain sweep at h = 1/20 s, up to and beyond 2/h (thesis §3.6.1 eq. 3.35, §4.2.3).

On the real runtime and simulated cell (virtual time), two cameras 45° apart at 3 m, once
with the thesis's virtual robot (``robot.motion: instant``: the joints jump to the
set-point) and once with ours (``dynamic``: speed and acceleration limits and a 30 ms lag).
Gains beyond the bound are refused by the cell (``UnstableGain``), so the sweep runs on
:class:`~tools.experiments.cellrun.UncheckedRuntime`, the harness's explicit unchecked
option, never through the API. Per gain: a 2 s ramp to a taught goal and the settle after
it, with the settle gain equal to the gain under test; the measure is the RMS tracking
error after the ramp. The prediction is :func:`cell.core.control.check_stability`'s:
the spectral radius of Φ = I − h·J⁺_W·G·P·J_est with the cell's own estimate, and beside
it the same loop with one tick of measurement delay (z² − z + h·P·μ = 0 per eigenvalue μ
of J⁺_W·G·J_est), which is what a camera frame taken at the tick and used at the next adds.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np

from cell.core.control import ControlConfig, check_stability, pose_points, rms_px
from cell.core.jacobian import JacobianEstimate
from tools.experiments import cellrun, geometry
from tools.experiments.base import Context, ExperimentResult

H = 1.0 / 20.0
GOAL_DELTA_DEG = (3.0, -2.0, 2.0, 4.0, -3.0, 5.0)  # a goal about 60 mm and 7° from home
RAMP_S = 2.0
FULL_GAINS = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 38.0, 42.0, 45.0, 50.0)
UNSTABLE_PX = 2.0  # post-ramp RMS tracking error above which a run counts as unstable


def predicted(est: JacobianEstimate, gains: np.ndarray) -> dict[str, Any]:
    """check_stability's spectral radius per gain, the gain where it reaches 1, and the
    limit with one tick of delay."""
    rho = []
    mu: np.ndarray | None = None
    for p in gains:
        cfg = ControlConfig(h=H, p=float(p), max_joint_speed=(1.0,) * 6)
        rep = check_stability(cfg, est, raise_on_failure=False)
        rho.append(rep.spectral_radius)
        if mu is None:  # eigenvalues of J⁺_W·G·J_est, from Φ = I − h·P·K
            mu = (1.0 - rep.eigenvalues) / (H * float(p))
    assert mu is not None
    limit = 2.0 / (H * float(np.max(mu.real)))
    fine = np.linspace(0.1, 80.0, 800)
    delayed = [max(abs(r) for m in mu for r in np.roots([1.0, -1.0, H * p * m])) for p in fine]
    over = [p for p, r in zip(fine, delayed, strict=True) if r >= 1.0]
    return {
        "gains": gains.tolist(),
        "spectral_radius": rho,
        "limit": limit,
        "limit_one_tick_delay": float(over[0]) if over else None,
        "mu": [[float(z.real), float(z.imag)] for z in mu],
    }


async def _sweep(
    ctx: Context, motion: str, gains: tuple[float, ...], quick: bool
) -> tuple[list[dict[str, Any]], JacobianEstimate | None, dict[str, Any]]:
    cams = [
        geometry.camera(n, 3.0, az, quick=quick) for n, az in (("left", -22.5), ("right", 22.5))
    ]
    raw = geometry.cell_config(cams, quick)
    raw["robot"] = {"motion": motion}
    raw["control"] = {**raw["control"], "settle_gain": 1.0}
    cell = await cellrun.open_cell(raw, unchecked=True)
    rt = cell.runtime
    assert isinstance(rt, cellrun.UncheckedRuntime)
    try:
        cal = await cellrun.calibrate(cell)
        if "error" in cal:
            return [], None, cal
        est = rt._active_calibration().estimate
        goal = [h + d for h, d in zip(geometry.HOME_DEG, GOAL_DELTA_DEG, strict=True)]
        pose = await cellrun.teach_at(cell, "goal", goal, geometry.HOME_DEG)
        out = []
        for p in ctx.sweep(gains, f"gain sweep ({motion} robot)"):
            rt.gain = p
            res = await cellrun.move(cell, "goal", pose, RAMP_S)
            t0 = res.ticks[0][0] if res.ticks else 0.0
            ref = rt._active_calibration().reference
            after = [
                rms_px(pose_points(ref, m) - pose_points(ref, r))
                for t, m, r, _ in res.ticks
                if t - t0 > RAMP_S
            ]
            track = float(np.sqrt(np.mean(np.square(after)))) if after else math.inf
            stable = res.code not in ("DIVERGED", "MARKER_NOT_VISIBLE", "FAULT") and (
                track < UNSTABLE_PX and res.tool_mm < 20.0
            )
            out.append(
                {
                    "gain": p,
                    "loop_gain_hp": H * p,
                    "state": res.state,
                    "code": res.code,
                    "post_ramp_tracking_px": track,
                    "tool_mm": res.tool_mm,
                    "tool_deg": res.tool_deg,
                    "stable": stable,
                }
            )
            await rt.jog(joints_deg=geometry.HOME_DEG)  # every run starts from home
        return out, est, cal
    finally:
        await cell.close()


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
        out, est, cal = asyncio.run(_sweep(ctx, motion, gains, ctx.quick))
        runs[motion] = out
        cals[motion] = {k: cal.get(k) for k in ("condition_number", "error")}
        if est is not None and not pred:
            pred = predicted(est, np.linspace(1.0, 80.0, 80))
    limit = pred.get("limit")
    delayed = pred.get("limit_one_tick_delay")
    measured = {m: _first_unstable(r) for m, r in runs.items()}
    rows = []
    for i, p in enumerate(gains):
        row: list[Any] = [p, round(H * p, 3)]
        for m in motions:
            r = runs[m][i] if i < len(runs[m]) else None
            row += (
                [None, None]
                if r is None
                else [
                    "yes" if r["stable"] else f"no ({r['code'] or 'oscillates'})",
                    round(r["post_ramp_tracking_px"], 3)
                    if math.isfinite(r["post_ramp_tracking_px"])
                    else None,
                ]
            )
        rows.append(row)
    inst = measured.get("instant")
    agrees = inst is not None and limit is not None and inst <= limit * 1.05
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for m in motions:
        xs = [r["gain"] for r in runs[m]]
        ys = [min(r["post_ramp_tracking_px"], 1e3) for r in runs[m]]
        axes[0].plot(xs, ys, "o-", label=f"{m} robot")
    for x, label, style in (
        (limit, "eq. 3.35 / check_stability", "--"),
        (delayed, "one tick of delay", ":"),
    ):
        if x is not None:
            axes[0].axvline(x, color="k", ls=style, label=f"{label}: {x:.1f}")
            axes[1].axvline(x, color="k", ls=style)
    axes[0].axhline(UNSTABLE_PX, color="tab:red", lw=0.8)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("gain P (1/s), h = 1/20 s")
    axes[0].set_ylabel("RMS tracking error after the ramp (px)")
    axes[0].legend(fontsize=7)
    if pred:
        axes[1].plot(pred["gains"], pred["spectral_radius"], label="ρ(I − h·J⁺_W·G·P·J_est)")
        axes[1].axhline(1.0, color="tab:red", lw=0.8)
        axes[1].set_xlabel("gain P (1/s)")
        axes[1].set_ylabel("spectral radius (check_stability)")
        axes[1].legend(fontsize=7)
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
            f"check_stability predicts the limit at P = {limit:.1f} (one tick of delay: "
            f"{delayed:.1f}). "
            if limit is not None and delayed is not None
            else ""
        )
        + "; ".join(f"{m} robot: first unstable gain {fmt(v)}" for m, v in measured.items())
        + ".",
        agrees=agrees,
        method=geometry.METHOD + "; two cameras 45° apart at 3 m, run on the harness's "
        "unchecked runtime (the stability check off, the watchdogs on)",
        columns=["P (1/s)", "h·P"]
        + [c for m in motions for c in (f"stable, {m} robot", f"tracking after ramp, {m} (px)")],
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
