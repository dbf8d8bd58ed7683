"""The experiments about the control law, on the synthetic plant (:mod:`.synthetic`).

Open-loop error against the distance from the calibration point (thesis §4.2.6,
Fig. 4.11), feedback only / feed-forward only / both along a ramp (Figs. 4.5, 4.12, 4.13),
the thesis's hand-weighted gain matrix against our noise-weighted pseudo-inverse (§4.2.5),
and a fixed against an online-updated Jacobian far from the calibration point (§5.4).
These are about the linearisation and the law, not the cell's hardware, so the plant is the
simulated cell's exact kinematics and projection with an ideal robot: thousands of ticks a
second, every run reproducible from its seed.

The cell: two cameras 45° apart, 3 m from the marker, 10° above it, 640×480, 30° field of
view (the thesis's Fig. 4.6 set-up), 0.1 px dot noise; h = 1/20 s as in the thesis.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cell.core.control import (
    BroydenConfig,
    ControlConfig,
    Controller,
    affine_pose,
    pose_points,
    rms_px,
)
from cell.core.jacobian import JacobianEstimate, Weighting
from cell.core.lie import MODE_NAMES
from cell.core.trajectory import AffineTrajectory
from cell.core.types import FloatArray
from drivers.sim.model import forward_kinematics
from tools.experiments.base import Context, ExperimentResult
from tools.experiments.synthetic import (
    HOME,
    Plant,
    Run,
    cameras_from,
    direction,
    servo,
    tool_angle_deg,
    tool_distance_mm,
)

H = 1.0 / 20.0  # the thesis's sampling interval (s)
VMAX = (math.radians(30.0),) * 6  # the cell's default joint speed limit (rad/s)
RAMP_S = 3.0  # ramp duration (s)
HOLD_S = 2.0  # after the ramp (s)
METHOD = (
    "core on the synthetic plant: the simulated arm's kinematics and the cameras' exact "
    "projection, ideal robot, 0.1 px dot noise, no rendering, no runtime"
)
THESIS_G = (1.0, 1.0, 0.2, 0.2, 0.2, 0.2)  # §4.2.5


def stereo_cameras(angle_deg: float = 45.0, distance_m: float = 3.0) -> list[dict[str, Any]]:
    """Scene entries of two cameras ``angle_deg`` apart about the marker's normal."""
    return [
        {
            "name": name,
            "distance": distance_m,
            "azimuth": sign * angle_deg / 2.0,
            "elevation": 10.0,
            "look_at": [0.9, 0.0, 0.8],
            "fov_deg": 30.0,
            "resolution": [640, 480],
        }
        for name, sign in (("left", -1.0), ("right", 1.0))
    ]


def _setup(seed: int, noise_px: float = 0.1) -> tuple[Plant, FloatArray, JacobianEstimate]:
    plant = Plant(cameras_from(stereo_cameras()), noise_px=noise_px, seed=seed)
    ref = plant.points(HOME)
    return plant, ref, plant.calibrate(HOME, ref)


def _config(p: float, **kw: Any) -> ControlConfig:
    return ControlConfig(h=H, p=p, max_joint_speed=VMAX, **kw)


def _ramp(
    plant: Plant, ref: FloatArray, q_goal: FloatArray
) -> tuple[AffineTrajectory, FloatArray, int]:
    start = affine_pose(ref, plant.points(HOME))
    goal = affine_pose(ref, plant.points(q_goal))
    traj = AffineTrajectory.line(start, goal, RAMP_S, profile="ramp")
    return traj, goal, round((RAMP_S + HOLD_S) / H)


def _goal(plant: Plant, seed: int, distance_deg: float) -> FloatArray | None:
    """A joint goal ``distance_deg`` from home along direction ``seed``, or None when the
    marker would leave a view on the way."""
    u = direction(seed)
    for s in np.linspace(0.0, 1.0, 11):
        if not plant.visible(HOME + math.radians(distance_deg) * s * u):
            return None
    return np.asarray(HOME + math.radians(distance_deg) * u)


def _final_px(run: Run, ref: FloatArray, goal: FloatArray, last: int = 10) -> float:
    if run.failed or not len(run.measured):
        return math.inf
    tail = run.measured[-last:]
    return float(np.mean([rms_px(pose_points(ref, a) - pose_points(ref, goal)) for a in tail]))


def _ramp_tracking_px(run: Run, ref: FloatArray) -> float:
    """RMS tracking error (px) while the reference moves."""
    if run.failed:
        return math.inf
    on = run.t <= RAMP_S + 1e-9
    return float(np.sqrt(np.mean(np.square(run.tracking_px(ref)[on]))))


def _mode_grid(
    ctx: Context, name: str, title: str, t: FloatArray, ref: FloatArray, lines: dict[str, Any]
) -> str:
    """Per affine mode, the reference and each run's measured pose against time (the
    layout of the thesis's Figs. 4.5, 4.11, 4.12: left camera above, right below)."""
    import matplotlib.pyplot as plt

    k = ref.shape[1] // 6
    fig, axes = plt.subplots(k, 6, figsize=(16, 2.6 * k), squeeze=False)
    for c in range(k):
        for m in range(6):
            ax = axes[c][m]
            ax.plot(t, ref[:, 6 * c + m], "k--", lw=1.2, label="reference")
            for label, (tt, a) in lines.items():
                ax.plot(tt, a[:, 6 * c + m], lw=1.0, label=label)
            ax.set_title(f"cam {c} {MODE_NAMES[m]}", fontsize=8)
            ax.tick_params(labelsize=7)
            if c == k - 1:
                ax.set_xlabel("t (s)", fontsize=7)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title)
    return ctx.save_figure(fig, name)


# --- open loop ---------------------------------------------------------------------------


def open_loop(ctx: Context) -> ExperimentResult:
    """Feed-forward only (P = 0): the steady-state error against the distance from the
    calibration point (thesis §4.2.6, Fig. 4.11)."""
    import matplotlib.pyplot as plt

    distances = (3.0, 12.0) if ctx.quick else (2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0)
    seeds = (1,) if ctx.quick else (1, 2, 3, 4)
    plant, ref, est = _setup(ctx.seed)
    ctl = Controller(_config(0.0), est, verify=False)  # P = 0 is refused by the check
    points: list[dict[str, Any]] = []
    far: tuple[Run, AffineTrajectory] | None = None
    for d in ctx.sweep(distances, "open loop: distance"):
        for s in seeds:
            q_goal = _goal(plant, s, d)
            if q_goal is None:
                continue
            traj, goal, ticks = _ramp(plant, ref, q_goal)
            run = servo(plant, ctl, HOME, ref, traj.sample, ticks)
            points.append(
                {
                    "joint_distance_deg": d,
                    "seed": s,
                    "marker_distance_mm": tool_distance_mm(HOME, q_goal),
                    "steady_error_px": _final_px(run, ref, goal),
                    "tool_error_mm": tool_distance_mm(run.q[-1], q_goal) if len(run.q) else None,
                }
            )
            far = (run, traj)
    rows: list[list[Any]] = []
    medians: list[float] = []
    for d in distances:
        sel = [p for p in points if p["joint_distance_deg"] == d]
        if not sel:
            continue
        med = float(np.median([p["steady_error_px"] for p in sel]))
        medians.append(med)
        rows.append(
            [
                d,
                round(float(np.median([p["marker_distance_mm"] for p in sel])), 1),
                round(med, 3),
                round(float(np.median([p["tool_error_mm"] for p in sel])), 2),
                len(sel),
            ]
        )
    agrees = len(medians) >= 2 and medians[-1] > 3.0 * medians[0]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.scatter([p["marker_distance_mm"] for p in points], [p["steady_error_px"] for p in points])
    ax.set_xlabel("marker distance from the calibration point (mm)")
    ax.set_ylabel("steady-state error, feed-forward only (px RMS)")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    figures = [ctx.save_figure(fig, "open_loop_error.png")]
    if far is not None:
        run, traj = far
        t = run.t
        figures.append(
            _mode_grid(
                ctx,
                "open_loop_ramp.png",
                "Ramp response, feed-forward only (cf. thesis Fig. 4.11)",
                t,
                np.stack([traj.sample(x) for x in t]),
                {"feed-forward only": (t, run.measured)},
            )
        )
    first, last = (rows[0], rows[-1]) if rows else ([None] * 5, [None] * 5)
    return ExperimentResult(
        key="open_loop",
        title="Open-loop (feed-forward only) error against the distance from calibration",
        thesis_ref="§4.2.6, Fig. 4.11",
        thesis_claim="With the feedback disabled the steady-state error grows with the "
        "distance from the point where J was calibrated (the kinematics are non-linear).",
        measured_summary=f"Median steady-state error {first[2]} px at {first[1]} mm from the "
        f"calibration point, {last[2]} px at {last[1]} mm ({len(points)} moves).",
        agrees=agrees,
        method=METHOD,
        columns=[
            "joint distance (deg)",
            "marker distance (mm)",
            "steady error (px, median)",
            "tool error (mm, median)",
            "moves",
        ],
        rows=rows,
        figures=figures,
        data={"points": points},
    )


# --- feedback / feed-forward ---------------------------------------------------------------


def feedforward(ctx: Context) -> ExperimentResult:
    """Feedback only, feed-forward only and both along one ramp (thesis Figs. 4.5, 4.12,
    4.13), G·P = 5 as in the thesis."""
    import matplotlib.pyplot as plt

    distance = 10.0
    seeds = (1,) if ctx.quick else (1, 2, 3, 4, 5)
    modes = {
        "feedback only": (_config(5.0, feed_forward=False), True),
        "feed-forward only": (_config(0.0), False),
        "both": (_config(5.0), True),
    }
    plant, ref, est = _setup(ctx.seed)
    results: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
    shown: dict[str, tuple[FloatArray, FloatArray]] = {}
    cart: dict[str, FloatArray] = {}
    shown_traj: AffineTrajectory | None = None
    for s in ctx.sweep(seeds, "feedback / feed-forward: goals"):
        q_goal = _goal(plant, s, distance)
        if q_goal is None:
            continue
        traj, goal, ticks = _ramp(plant, ref, q_goal)
        for mode, (cfg, verify) in modes.items():
            run = servo(plant, Controller(cfg, est, verify=verify), HOME, ref, traj.sample, ticks)
            results[mode].append(
                {
                    "seed": s,
                    "ramp_tracking_px": _ramp_tracking_px(run, ref),
                    "final_px": _final_px(run, ref, goal),
                }
            )
            if shown_traj is None or shown_traj is traj:
                shown[mode] = (run.t, run.measured)
                cart[mode] = np.array([1e3 * forward_kinematics(q)[:3, 3] for q in run.q])
        if shown_traj is None:
            shown_traj = traj
    rows: list[list[Any]] = []
    summary: dict[str, dict[str, float]] = {}
    for mode, rs in results.items():
        tr = float(np.median([r["ramp_tracking_px"] for r in rs])) if rs else math.nan
        fin = float(np.median([r["final_px"] for r in rs])) if rs else math.nan
        summary[mode] = {"ramp_tracking_px": tr, "final_px": fin}
        rows.append([mode, round(tr, 3), round(fin, 3), len(rs)])
    fb, ff, both = (summary[m] for m in ("feedback only", "feed-forward only", "both"))
    agrees = (
        both["ramp_tracking_px"] < fb["ramp_tracking_px"]
        and ff["final_px"] > both["final_px"]
        and ff["final_px"] > fb["final_px"]
    )
    figures: list[str] = []
    if shown_traj is not None:
        t = next(iter(shown.values()))[0]
        figures.append(
            _mode_grid(
                ctx,
                "feedforward_ramp.png",
                "Ramp response, G·P = 5 (cf. thesis Figs. 4.5, 4.11, 4.12)",
                t,
                np.stack([shown_traj.sample(x) for x in t]),
                shown,
            )
        )
        fig = plt.figure(figsize=(6, 5))
        ax = fig.add_subplot(projection="3d")
        for mode, xyz in cart.items():
            ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], label=mode)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.legend(fontsize=7)
        ax.set_title("TCP trajectory (cf. thesis Figs. 4.7, 4.13)")
        figures.append(ctx.save_figure(fig, "feedforward_cartesian.png"))
    return ExperimentResult(
        key="feedforward",
        title="Feedback only, feed-forward only, and both, along a ramp",
        thesis_ref="§3.5 eqs. 3.24-3.26, §4.2.6-4.2.7, Figs. 4.5, 4.11-4.13",
        thesis_claim="Feed-forward with feedback follows the ramp (eq. 3.26); feedback "
        "only lags behind it (eq. 3.24) but reaches the end smoothly; feed-forward only "
        "leaves a steady-state error.",
        measured_summary=(
            f"Ramp tracking error (median px): both {both['ramp_tracking_px']:.3g}, feedback "
            f"only {fb['ramp_tracking_px']:.3g}, feed-forward only "
            f"{ff['ramp_tracking_px']:.3g}; final error: both {both['final_px']:.3g}, feedback "
            f"only {fb['final_px']:.3g}, feed-forward only {ff['final_px']:.3g} px."
        ),
        agrees=agrees,
        method=METHOD,
        columns=["controller", "ramp tracking (px RMS, median)", "final error (px)", "moves"],
        rows=rows,
        figures=figures,
        data={"distance_deg": distance, "runs": results, "summary": summary},
    )


# --- weighting -------------------------------------------------------------------------------


def weighting(ctx: Context) -> ExperimentResult:
    """The thesis's hand-weighted gain matrix (§4.2.5) against our noise-weighted
    pseudo-inverse: the tool's jitter standing at the goal, and the errors, at a high gain
    with noisier dots (0.3 px)."""
    import matplotlib.pyplot as plt

    seeds = (1,) if ctx.quick else (1, 2, 3, 4, 5)
    p = 10.0  # Fig. 4.10: translations weighted 10, the other modes 2
    variants: dict[str, tuple[Weighting, tuple[float, ...]]] = {
        "plain J⁺, G = I": ("none", (1.0,) * 6),
        "plain J⁺, thesis G": ("none", THESIS_G),
        "noise-weighted J⁺_W, G = I": ("noise", (1.0,) * 6),
    }
    out: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
    keys = ("jitter_mm", "jitter_deg", "position_error_mm", "orientation_error_deg")
    for s in ctx.sweep(seeds, "weighting: seeds"):
        plant, ref, est0 = _setup(ctx.seed + s, noise_px=0.3)
        q_goal = _goal(plant, s, 8.0)
        if q_goal is None:
            continue
        traj, _, ticks = _ramp(plant, ref, q_goal)
        t_goal = forward_kinematics(q_goal)
        for name, (w, g) in variants.items():
            est = est0.with_options(weighting=w)
            run = servo(
                plant,
                Controller(_config(p, gain_matrix=g), est),
                HOME,
                ref,
                traj.sample,
                ticks,
            )
            hold = run.q[run.t > RAMP_S + 1.0]
            if run.failed or len(hold) < 2:
                # the marker left a view: count it as the worst case
                out[name].append({"seed": s, "failed": True, **dict.fromkeys(keys, math.inf)})
                continue
            pos = np.array([1e3 * forward_kinematics(q)[:3, 3] for q in hold])
            ang = np.array([tool_angle_deg(q, q_goal) for q in hold])
            out[name].append(
                {
                    "seed": s,
                    "jitter_mm": float(np.sqrt(np.mean(np.sum((pos - pos.mean(0)) ** 2, 1)))),
                    "jitter_deg": float(np.std(ang)),
                    "position_error_mm": float(np.linalg.norm(pos.mean(0) - 1e3 * t_goal[:3, 3])),
                    "orientation_error_deg": float(np.mean(ang)),
                    "ramp_tracking_px": _ramp_tracking_px(run, ref),
                    "failed": False,
                }
            )
    med = {
        v: {k: float(np.median([r[k] for r in rs])) if rs else math.nan for k in keys}
        for v, rs in out.items()
    }
    rows = [
        [
            v,
            *(round(med[v][k], 3) for k in keys),
            sum(bool(r["failed"]) for r in out[v]),
            len(out[v]),
        ]
        for v in variants
    ]
    plain, hand, ours = (med[v] for v in variants)
    agrees = hand["jitter_mm"] < plain["jitter_mm"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    names = list(variants)
    axes[0].bar(names, [med[v]["jitter_mm"] for v in names])
    axes[0].set_ylabel("tool jitter at the goal (mm RMS)")
    axes[1].bar(names, [med[v]["jitter_deg"] for v in names])
    axes[1].set_ylabel("tool jitter at the goal (deg)")
    for ax in axes:
        ax.tick_params(axis="x", labelsize=7, rotation=15)
    fig.suptitle(f"Weighting at G·P = {p:g}, h = 1/20 s, 0.3 px dot noise")
    return ExperimentResult(
        key="weighting",
        title="Hand-weighted gain matrix against the noise-weighted pseudo-inverse",
        thesis_ref="§4.2.5, Fig. 4.10",
        thesis_claim="At high gain the motion is shaky; weighting G = diag(1, 1, .2, .2, .2, "
        ".2) emphasises the translations, which lowers their noise and the shaking, at the "
        "cost of slower rotation, scale and shear modes.",
        measured_summary=(
            f"Tool jitter standing at the goal: plain J⁺ {plain['jitter_mm']:.3g} mm / "
            f"{plain['jitter_deg']:.3g}°, thesis G {hand['jitter_mm']:.3g} mm / "
            f"{hand['jitter_deg']:.3g}°, noise-weighted J⁺_W {ours['jitter_mm']:.3g} mm / "
            f"{ours['jitter_deg']:.3g}°; orientation error {plain['orientation_error_deg']:.3g}°"
            f", {hand['orientation_error_deg']:.3g}°, {ours['orientation_error_deg']:.3g}°."
        ),
        agrees=agrees,
        method=METHOD.replace("0.1 px", "0.3 px"),
        columns=[
            "pseudo-inverse, gain matrix",
            "jitter (mm)",
            "jitter (deg)",
            "position error (mm)",
            "orientation error (deg)",
            "marker lost",
            "moves",
        ],
        rows=rows,
        figures=[ctx.save_figure(fig, "weighting.png")],
        data={"p": p, "runs": out, "median": med},
    )


# --- Jacobian update -------------------------------------------------------------------------


def jacobian_update(ctx: Context) -> ExperimentResult:
    """A fixed Jacobian against one refined online (Broyden, ``control.broyden``) on moves
    ever farther from the calibration point (thesis §5.4, future work)."""
    import matplotlib.pyplot as plt

    distances = (20.0,) if ctx.quick else (5.0, 10.0, 15.0, 20.0, 25.0, 30.0)
    seeds = (1,) if ctx.quick else (1, 2, 3, 4)
    plant, ref, est = _setup(ctx.seed)
    fixed = Controller(_config(5.0), est)
    online = Controller(_config(5.0, broyden=BroydenConfig(enabled=True)), est)
    points: list[dict[str, Any]] = []
    for d in ctx.sweep(distances, "Jacobian update: distance"):
        for s in seeds:
            q_goal = _goal(plant, s, d)
            if q_goal is None:
                continue
            traj, goal, ticks = _ramp(plant, ref, q_goal)
            row: dict[str, Any] = {
                "joint_distance_deg": d,
                "seed": s,
                "marker_distance_mm": tool_distance_mm(HOME, q_goal),
            }
            for name, ctl in (("fixed", fixed), ("online", online)):
                run = servo(plant, ctl, HOME, ref, traj.sample, ticks, q_feedback=True)
                row[f"{name}_tracking_px"] = _ramp_tracking_px(run, ref)
                row[f"{name}_final_px"] = _final_px(run, ref, goal)
                row[f"{name}_failed"] = run.failed
            points.append(row)
    rows: list[list[Any]] = []
    for d in distances:
        sel = [p for p in points if p["joint_distance_deg"] == d]
        if not sel:
            continue

        def med(key: str, sel: list[dict[str, Any]] = sel) -> float:
            return round(float(np.median([p[key] for p in sel])), 3)

        rows.append(
            [
                d,
                med("marker_distance_mm"),
                med("fixed_tracking_px"),
                med("online_tracking_px"),
                med("fixed_final_px"),
                med("online_final_px"),
                len(sel),
            ]
        )
    far = [r for r in rows if r[0] >= 15.0] or rows[-1:]
    agrees = bool(far) and all(r[3] < r[2] for r in far)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r[1] for r in rows], [r[2] for r in rows], "o-", label="fixed J")
    ax.plot([r[1] for r in rows], [r[3] for r in rows], "s-", label="online (Broyden) J")
    ax.set_xlabel("marker distance from the calibration point (mm)")
    ax.set_ylabel("ramp tracking error (px RMS, median)")
    ax.legend()
    ax.grid(True, alpha=0.3)
    last = rows[-1] if rows else [None] * 7
    return ExperimentResult(
        key="jacobian_update",
        title="Fixed against online-updated Jacobian, far from the calibration point",
        thesis_ref="§5.4 (future work)",
        thesis_claim="With a fixed Jacobian only a neighbourhood of the calibration point is "
        "accurate; a Jacobian that changes with the location in task space should do better.",
        measured_summary=(
            f"At {last[1]} mm from the calibration point the ramp tracking error is {last[2]} "
            f"px with the fixed J and {last[3]} px with the online update (final error "
            f"{last[4]} against {last[5]} px)."
        ),
        agrees=agrees,
        method=METHOD,
        columns=[
            "joint distance (deg)",
            "marker distance (mm)",
            "tracking, fixed (px)",
            "tracking, online (px)",
            "final, fixed (px)",
            "final, online (px)",
            "moves",
        ],
        rows=rows,
        figures=[ctx.save_figure(fig, "jacobian_update.png")],
        data={"points": points},
    )
