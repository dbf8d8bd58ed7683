"""The camera-geometry experiments, on the real runtime and simulated cell (virtual time).

Single camera at 11°, 22.5°, 45°, 67.5° and 90° from the marker's normal (thesis §4.2.2),
and two cameras 15° to 90° apart at 3 m and 4 m with goals across the field of view
(§4.2.3-4.2.4, Fig. 4.9). Each set-up is a fresh cell: it calibrates at home, then for each
goal jogs there, teaches it, jogs home and servos back to it (ramp, h = 1/20 s, P = 3 as in
the thesis's Fig. 4.3), with the tool's error against the taught pose read from the
simulator's truth.

The cameras are the thesis's virtual ones (its Fig. 2.5): 320×240 at 30 Hz, here with a
20° vertical field of view so that the 12 cm marker spans a usable 15-20 px at 3-4 m, and
0.1 px dot noise. Goals sit at fractions of the field of view, the same fractions at both
distances (so farther cameras put the outer goals farther from the calibration point, the
thesis's point), each reached by the arm holding the tool's orientation.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cell.core.lie import MODE_NAMES
from drivers.sim.model import IRB2000, forward_kinematics, inverse_kinematics
from tools.experiments import cellrun
from tools.experiments.base import Context, ExperimentResult

HOME_DEG = [math.degrees(x) for x in IRB2000.home]
LOOK_AT = [0.9, 0.0, 0.79]  # the marker's centre at home
RESOLUTION = [320, 240]
FOV_DEG = 20.0
METHOD = (
    "runtime (CellRuntime) + simulated cell on virtual time: rendering at 320×240 and "
    "30 Hz (--quick: 160×120, 10 Hz), the marker tracker, calibration by test movements, "
    "teach-by-showing, servo"
)
# Goals as fractions (horizontal, vertical) of the half field of view, image right / up.
GOALS: dict[str, tuple[float, float]] = {
    "centre": (0.1, 0.1),
    "left": (-0.6, 0.0),
    "right": (0.6, 0.0),
    "up": (0.0, 0.6),
}


def camera(
    name: str, distance: float, azimuth: float, elevation: float = 0.0, quick: bool = False
) -> dict[str, Any]:
    """One simulated camera entry aimed at the marker's home centre. ``quick``: 160×120 at
    10 Hz with half the field of view (the marker as large in the image, a quarter of the
    pixels to render, a third of the frames), for the suite's smoke run."""
    if quick:
        return {
            **camera(name, distance, azimuth, elevation),
            "fov_deg": FOV_DEG / 2.0,
            "resolution": [RESOLUTION[0] // 2, RESOLUTION[1] // 2],
            "rate_hz": 10.0,
        }
    return {
        "name": name,
        "source": "sim",
        "distance": distance,
        "azimuth": azimuth,
        "elevation": elevation,
        "look_at": LOOK_AT,
        "fov_deg": FOV_DEG,
        "resolution": RESOLUTION,
        "rate_hz": 30.0,
        "noise_px": 0.1,
    }


def cell_config(cameras: list[dict[str, Any]], quick: bool, p: float = 3.0) -> dict[str, Any]:
    """The experiment cell: h = 1/20 s, gain ``p``; fewer frames and shorter timeouts when
    ``quick``."""
    raw: dict[str, Any] = {
        "cameras": cameras,
        "control": {"rate_hz": 20.0, "gains": {"p": p}},
        "calibration": {"frames": 3},
    }
    if quick:
        raw["calibration"] = {"frames": 1, "mode": "forward"}
        raw["control"] |= {"settle_s": 0.5, "timeout_s": 1.5}
    return raw


def goal_joints_deg(distance: float, fx: float, fy: float, azimuth: float = 0.0) -> list[float]:
    """Joints (deg) that put the marker at fraction (fx, fy) of the half field of view of
    a camera ``distance`` m away at ``azimuth`` (deg), holding the tool's orientation."""
    half_v = math.radians(FOV_DEG) / 2.0
    half_h = math.atan(RESOLUTION[0] / RESOLUTION[1] * math.tan(half_v))
    az = math.radians(azimuth)
    right = np.array([math.sin(az), -math.cos(az), 0.0])  # the image's right, in the world
    offset = fx * distance * math.tan(half_h) * right
    offset[2] += fy * distance * math.tan(half_v)
    t = forward_kinematics(IRB2000.home)
    t[:3, 3] += offset
    return [math.degrees(x) for x in inverse_kinematics(t)]


@dataclass
class GoalRun:
    name: str
    fraction: tuple[float, float]
    distance_mm: float  # of the goal's marker from the calibration point
    outcome: cellrun.MoveOutcome


async def _setup_runs(
    cams: list[dict[str, Any]],
    goals: list[tuple[str, tuple[float, float], list[float]]],
    quick: bool,
    duration_s: float,
) -> tuple[dict[str, Any], list[GoalRun]]:
    cell = await cellrun.open_cell(cell_config(cams, quick))
    try:
        cal = await cellrun.calibrate(cell)
        if "error" in cal:
            return cal, []
        home_pose = cell.truth()["tool_pose"]
        runs = []
        for name, frac, q in goals:
            try:
                pose = await cellrun.teach_at(cell, name, q, HOME_DEG)
            except Exception as exc:  # the goal cannot be taught (marker not seen there)
                code = getattr(exc, "code", type(exc).__name__)
                runs.append(GoalRun(name, frac, math.nan, _not_taught(code)))
                continue
            dist = 1e3 * float(np.linalg.norm(np.asarray(pose)[:3, 3] - home_pose[:3, 3]))
            out = await cellrun.move(cell, name, pose, duration_s)
            runs.append(GoalRun(name, frac, dist, out))
        return cal, runs
    finally:
        await cell.close()


def _translation_error(mode_mean: list[float]) -> float:
    """Mean of the two cameras' tx and ty errors (px)."""
    return float(np.mean([mode_mean[i] for i in (0, 1, 6, 7)]))


def _not_taught(code: str) -> cellrun.MoveOutcome:
    return cellrun.MoveOutcome("not taught", code, math.nan, math.nan, [], False)


def _warnings(cal: dict[str, Any]) -> str:
    return ", ".join(w["code"] for w in cal.get("warnings", [])) or "-"


def _num(x: float, digits: int = 2) -> float | None:
    return round(x, digits) if math.isfinite(x) else None


# --- single camera -------------------------------------------------------------------------


def single_camera_angle(ctx: Context) -> ExperimentResult:
    """One camera at each angle from the marker's normal; stable? and final error."""
    import matplotlib.pyplot as plt

    angles = (22.5,) if ctx.quick else (11.0, 22.5, 45.0, 67.5, 90.0)
    distance = 3.0
    deltas = [(6.0, -5.0, 4.0, 8.0, -6.0, 10.0)]  # about 120 mm and 13° (cell bench noisy)
    if not ctx.quick:
        deltas.append((-6.0, 4.0, -3.0, -8.0, 5.0, -10.0))
    goals = [
        (f"g{i}", (0.0, 0.0), [h + d for h, d in zip(HOME_DEG, delta, strict=True)])
        for i, delta in enumerate(deltas)
    ]
    duration = 1.5 if ctx.quick else 3.0
    rows: list[list[Any]] = []
    data: list[dict[str, Any]] = []
    for angle in ctx.sweep(angles, "single camera: angle"):
        cal, runs = asyncio.run(
            _setup_runs(
                [camera("cam", distance, angle, quick=ctx.quick)], goals, ctx.quick, duration
            )
        )
        stable = bool(runs) and all(r.outcome.stable for r in runs)
        mm = [r.outcome.tool_mm for r in runs]
        deg = [r.outcome.tool_deg for r in runs]
        codes = sorted({r.outcome.code or r.outcome.state for r in runs})
        entry = {
            "angle_deg": angle,
            "calibration_error": (cal.get("error") or {}).get("code"),
            "calibration_message": (cal.get("error") or {}).get("message"),
            "condition_number": cal.get("condition_number"),
            "warnings": [w["code"] for w in cal.get("warnings", [])],
            "stable": stable,
            "tool_mm": mm,
            "tool_deg": deg,
            "outcomes": codes,
        }
        data.append(entry)
        rows.append(
            [
                angle,
                entry["calibration_error"] or "ok",
                _warnings(cal),
                "yes" if stable else "no",
                _num(max(mm)) if mm else None,
                _num(max(deg)) if deg else None,
                ", ".join(codes) or "-",
            ]
        )
    by = {e["angle_deg"]: e for e in data}
    agrees = bool(by.get(22.5, {}).get("stable")) and not by.get(11.0, {}).get("stable", True)
    fig, ax = plt.subplots(figsize=(6, 4))
    for e in data:
        mm = [x for x in e["tool_mm"] if math.isfinite(x)]
        ax.scatter([e["angle_deg"]] * len(mm), mm, c="tab:green" if e["stable"] else "tab:red")
    ax.set_yscale("log")
    ax.set_xlabel("angle between the camera axis and the tool normal (deg)")
    ax.set_ylabel("final tool position error (mm)")
    ax.set_title("Single camera (green: stable, red: not)")
    ax.grid(True, alpha=0.3)
    summary = "; ".join(
        f"{e['angle_deg']:g}°: {'stable' if e['stable'] else 'not stable'}"
        + (f" ({max(e['tool_mm']):.3g} mm)" if e["tool_mm"] else f" ({e['calibration_error']})")
        for e in data
    )
    return ExperimentResult(
        key="single_camera_angle",
        title="Single camera: angle between the camera axis and the tool normal",
        thesis_ref="§4.2.2, Figs. 4.3-4.4",
        thesis_claim="One camera 22.5° off the end-effector normal servos well; 11° is "
        "highly unstable (the camera plane nearly parallel to the marker: extrinsic "
        "degeneracy).",
        measured_summary=summary + ".",
        agrees=agrees,
        method=METHOD + f"; one camera {distance:g} m away, level with the marker",
        columns=[
            "angle (deg)",
            "calibration",
            "calibration warnings",
            "stable",
            "worst tool error (mm)",
            "worst tool error (deg)",
            "outcome",
        ],
        rows=rows,
        figures=[ctx.save_figure(fig, "single_camera_angle.png")],
        data={"distance_m": distance, "goals_deg": [g[2] for g in goals], "angles": data},
    )


# --- stereo ------------------------------------------------------------------------------


def stereo_angle(ctx: Context) -> ExperimentResult:
    """Two cameras ``angle`` apart at 3 m and 4 m; goals across the field of view."""
    import matplotlib.pyplot as plt

    angles = (45.0,) if ctx.quick else (15.0, 30.0, 45.0, 60.0, 90.0)
    distances = (3.0,) if ctx.quick else (3.0, 4.0)
    names = ("centre",) if ctx.quick else tuple(GOALS)
    duration = 1.5 if ctx.quick else 3.0
    points = [(d, a) for d in distances for a in angles]
    rows: list[list[Any]] = []
    data: list[dict[str, Any]] = []
    for d, a in ctx.sweep(points, "stereo: distance × angle"):
        cams = [
            camera("left", d, -a / 2.0, quick=ctx.quick),
            camera("right", d, a / 2.0, quick=ctx.quick),
        ]
        goals = [(n, GOALS[n], goal_joints_deg(d, *GOALS[n])) for n in names]
        cal, runs = asyncio.run(_setup_runs(cams, goals, ctx.quick, duration))
        per_goal = [
            {
                "goal": r.name,
                "fraction": list(r.fraction),
                "goal_distance_mm": r.distance_mm,
                "stable": r.outcome.stable,
                "state": r.outcome.state,
                "code": r.outcome.code,
                "tool_mm": r.outcome.tool_mm,
                "tool_deg": r.outcome.tool_deg,
                "mode_error": r.outcome.mode_errors().tolist(),
            }
            for r in runs
        ]
        errs = [np.asarray(g["mode_error"]) for g in per_goal if len(g["mode_error"]) == 12]
        mode_mean = np.mean(errs, axis=0).tolist() if errs else []
        entry = {
            "distance_m": d,
            "angle_deg": a,
            "calibration_error": (cal.get("error") or {}).get("code"),
            "calibration_message": (cal.get("error") or {}).get("message"),
            "condition_number": cal.get("condition_number"),
            "warnings": [w["code"] for w in cal.get("warnings", [])],
            "goals": per_goal,
            "mode_mean_error": mode_mean,
        }
        data.append(entry)
        unstable = [g["goal"] for g in per_goal if not g["stable"]]
        centre = [g for g in per_goal if g["goal"] == "centre"]
        outer = [g["tool_mm"] for g in per_goal if g["goal"] != "centre"]
        rows.append(
            [
                d,
                a,
                entry["calibration_error"] or "ok",
                f"{len(per_goal) - len(unstable)}/{len(per_goal)}",
                ", ".join(unstable) or "-",
                _num(centre[0]["tool_mm"]) if centre else None,
                _num(max(outer)) if outer and all(map(math.isfinite, outer)) else None,
                _num(_translation_error(mode_mean), 3) if mode_mean else None,
            ]
        )

    def all_stable(d: float) -> bool:
        es = [e for e in data if e["distance_m"] == d]
        return (
            bool(es)
            and all(g["stable"] for e in es for g in e["goals"])
            and all(e["calibration_error"] is None for e in es)
        )

    def outer_unstable(d: float) -> bool:
        return any(
            not g["stable"]
            for e in data
            if e["distance_m"] == d
            for g in e["goals"]
            if g["goal"] != "centre"
        )

    agrees: bool | None = all_stable(3.0) and outer_unstable(4.0) if 4.0 in distances else None
    figures = [_fig_mode_errors(ctx, plt, data, distances), _fig_stability(ctx, plt, data)]
    parts = []
    for d in distances:
        moves = [(e["angle_deg"], g) for e in data if e["distance_m"] == d for g in e["goals"]]
        bad = [f"{a:g}°/{g['goal']}" for a, g in moves if not g["stable"]]
        parts.append(
            f"at {d:g} m {len(moves) - len(bad)}/{len(moves)} moves stable"
            + (f" (not: {', '.join(bad)})" if bad else "")
        )
    for d in distances:
        trans = [
            (e["angle_deg"], _translation_error(e["mode_mean_error"]))
            for e in data
            if e["distance_m"] == d and len(e["mode_mean_error"]) == 12
        ]
        if len(trans) >= 2:
            (a0, e0), (a1, e1) = trans[0], trans[-1]
            parts.append(
                f"mean translation-mode error at {d:g} m {e0:.3g} px at {a0:g}°, "
                f"{e1:.3g} px at {a1:g}°"
            )
    summary = "; ".join(parts)
    return ExperimentResult(
        key="stereo_angle",
        title="Stereo: angle between the cameras, at 3 m and 4 m, goals across the view",
        thesis_ref="§4.2.3-4.2.4, Fig. 4.9",
        thesis_claim="Stable over the whole field of view at 3 m for angles of 15°-90° "
        "between the cameras; at 4 m unstable in the outer field of view (J calibrated at "
        "its centre). The mean error per mode falls as the angle grows.",
        measured_summary=summary + ".",
        agrees=agrees,
        method=METHOD + "; goals at ±60% of the half field of view left and right, 60% up, "
        "and near the centre",
        columns=[
            "distance (m)",
            "angle (deg)",
            "calibration",
            "stable goals",
            "unstable goals",
            "centre error (mm)",
            "worst outer error (mm)",
            "mean translation-mode error (px)",
        ],
        rows=rows,
        figures=figures,
        data={"goals": {n: list(GOALS[n]) for n in names}, "setups": data},
    )


def _fig_mode_errors(ctx: Context, plt: Any, data: list[dict[str, Any]], distances: Any) -> str:
    """Mean |A_ref − A| per affine mode (both cameras averaged) against the angle (Fig. 4.9)."""
    fig, axes = plt.subplots(len(distances), 2, figsize=(11, 3.4 * len(distances)), squeeze=False)
    for row, d in enumerate(distances):
        es = [e for e in data if e["distance_m"] == d and len(e["mode_mean_error"]) == 12]
        ang = [e["angle_deg"] for e in es]
        for m in range(6):
            vals = [0.5 * (e["mode_mean_error"][m] + e["mode_mean_error"][6 + m]) for e in es]
            ax = axes[row][0 if m < 2 else 1]
            ax.plot(ang, vals if m < 2 else [1e3 * v for v in vals], "o-", label=MODE_NAMES[m])
        axes[row][0].set_ylabel(f"{d:g} m: mean error (px)")
        axes[row][1].set_ylabel(f"{d:g} m: mean error (×10⁻³)")
        for ax in axes[row]:
            ax.set_xlabel("angle between the cameras (deg)")
            ax.legend(fontsize=7)
            ax.grid(True, alpha=0.3)
    fig.suptitle("Mean tracking error per affine mode against the stereo angle (cf. Fig. 4.9)")
    return str(ctx.save_figure(fig, "stereo_mode_error.png"))


def _fig_stability(ctx: Context, plt: Any, data: list[dict[str, Any]]) -> str:
    """Final tool error per goal, per set-up; red crosses are unstable moves."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for e in data:
        x = e["angle_deg"] + (0.8 if e["distance_m"] == 4.0 else -0.8)
        for g in e["goals"]:
            y = g["tool_mm"] if math.isfinite(g["tool_mm"]) else 1e3
            style = ("o" if e["distance_m"] == 3.0 else "s") if g["stable"] else "x"
            colour = "tab:blue" if e["distance_m"] == 3.0 else "tab:orange"
            ax.scatter([x], [y], marker=style, c="tab:red" if not g["stable"] else colour)
    ax.set_yscale("log")
    ax.set_xlabel("angle between the cameras (deg)  (blue o: 3 m, orange s: 4 m, red x: unstable)")
    ax.set_ylabel("final tool position error (mm)")
    ax.grid(True, alpha=0.3)
    return str(ctx.save_figure(fig, "stereo_stability.png"))
