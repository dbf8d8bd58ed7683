"""``cell bench noisy``: servo moves on noisier scenes than the default (issue #11, item 3.2).

Every scene under ``tools/bench/scenes`` is calibrated at home, a pose about 120 mm and 13°
away is taught, and a fresh cell servos from home back to it on virtual time, as
``/work/shared/tools/try-move`` does over REST. Printed per scene: the job's state, the tool
error against the taught pose from the simulator's truth (mm, deg), the settle time, and
the orientation precision that the noise predicts (below). The 30°/3.5 m scene is also run
for several ``control.settle_s``, precision against settle time. Figures are printed, never
asserted. ``CELL_BENCH_SETTLE`` (default ``1,3,6,10``) sets the settle times of the sweep.

The prediction (cell.core.arrival): one frame of all cameras reads the joints to
``Cov(q) = (Jᵀ·diag(σ⁻²)·J)⁻¹``, with the noise σ that calibration measured; the tool's
orientation then to ``F·Cov(q)·Fᵀ`` (F the rotation rows of the arm's Jacobian, from the
simulator). Away from the calibration pose J_est is wrong, and the servo's fixed point
moves by ``M·n = (J⁺_W·J)⁻¹·J⁺_W·n`` for image noise n (J the true Jacobian there, from
the simulator's exact projection): one frame's figure is ``√tr(F·M·diag(σ²)·Mᵀ·Fᵀ)``.
N frames divide the variance by N: the taught target averages ``teach_frames`` (more on
a noisier camera, :func:`~cell.runtime.calibration.teach_frame_count`), the
settle about ``rate·settle_s`` per camera (longer where ``control.settle_sd_deg`` asks
for more frames: the budget uses the settle time the move took), so the expected RMS
error is
``σ₁·√(1/N_teach + 1/(rate·settle_s))`` with σ₁ one frame's. Each line splits it
(:func:`budget`): the teach's and the settle's share, and the part J_est's error adds over
the Cramér–Rao figure (the weighted least squares on the true J at the goal), in degrees
and millimetres. The reference image's noise cancels at the goal (goal and measured dots
are read against the same reference), and the tracker's systematic error is common to the
teach and the move at the same pose, so neither appears.
"""

from __future__ import annotations

import asyncio
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from cell.config import parse_config
from cell.core import arrival, control, jacobian
from cell.runtime.calibration import teach_frame_count
from cell.runtime.coordinator import CellRuntime, build_runtime
from tools.bench import env_numbers
from tools.bench.runtime import tool_error

SCENES = Path(__file__).with_name("scenes")
# Joint offsets (deg) from home of the taught pose: try-move's, about 120 mm and 13°.
TEACH_DELTA_DEG = (6.0, -5.0, 4.0, 8.0, -6.0, 10.0)
MOVE_S = 5.0  # try-move's move duration (s)
SWEEP_SEEDS = (1, 2, 3)  # noise seeds of the settle-time sweep


def scene_config(path: Path, db: Path, seed: int | None = None, **control: Any) -> dict[str, Any]:
    """The scene file as a config mapping, with its store at ``db``, the simulation's noise
    ``seed``, control overrides, and render workers (``robot.render_workers``) unless the
    file says otherwise."""
    raw: dict[str, Any] = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    raw["store"] = {"path": str(db)}
    # cameras render side by side in worker processes: the same images, sooner
    raw["robot"] = {"render_workers": True, **(raw.get("robot") or {})}
    if seed is not None:
        raw["robot"] = {**raw.get("robot", {}), "seed": seed}
    if control:
        raw["control"] = {**raw.get("control", {}), **control}
    return raw


def _tool_rows(world: Any, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d(tool rotation vector deg, tool position mm)/dq (6×6) at joints ``q``, by central
    differences; rows 0–2 the rotation, 3–5 the position (base frame)."""
    out = np.zeros((6, 6))
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        a = world.forward_kinematics(q + dq)
        b = world.forward_kinematics(q - dq)
        out[:3, i] = np.degrees(Rotation.from_matrix(b[:3, :3].T @ a[:3, :3]).as_rotvec())
        out[3:, i] = 1e3 * (a[:3, 3] - b[:3, 3])
    return out / (2 * eps)


def one_frame(
    rt: CellRuntime,
    sim: Any,
    est: jacobian.JacobianEstimate,
    ref: np.ndarray,
    q: np.ndarray,
    tool_points: np.ndarray,
) -> dict[str, float]:
    """RMS tool error that one frame of every camera leaves at ``q``: orientation (deg) and
    position (mm).

    Returns ``deg``/``mm``, the figures at ``q``, and ``est_deg``/``est_mm``, the
    estimate's own (with J_est): the servo's fixed point moves by ``(J⁺_W·J)⁻¹·J⁺_W·n``
    for image noise n, with J the true Jacobian at q (from the simulator's exact projection
    of the marker's ``tool_points``, 4×3 m in the tool frame) and J⁺_W that of the
    calibration: where J_est is wrong, noise is amplified. ``best_deg``/``best_mm``: the
    Cramér–Rao bound, the weighted least squares on the true J (the least any estimator
    reads from one frame with this noise).
    """
    cams = list(rt.cameras)
    f = _tool_rows(sim, q)
    sigma2 = np.diag(est.sigma**2)

    def pose(qq: np.ndarray) -> np.ndarray:
        t = sim.forward_kinematics(qq)
        world = tool_points @ t[:3, :3].T + t[:3, 3]
        pts = np.stack([sim.camera_model(c).project(world) for c in cams])
        return control.affine_pose(ref, pts)

    eps = 1e-4
    j_true = np.stack([(pose(q + d) - pose(q - d)) / (2 * eps) for d in np.eye(6) * eps], 1)
    pinv = est.pinv
    m = np.linalg.solve(pinv @ j_true, pinv)
    covs = {
        "": m @ sigma2 @ m.T,
        "est_": arrival.pose_covariance(est.jacobian, est.sigma),
        "best_": arrival.pose_covariance(j_true, est.sigma),
    }
    lam = np.linalg.eigvals(pinv @ j_true)
    out: dict[str, float] = {"slowest": float(lam.real.min()), "fastest": float(lam.real.max())}
    for name, cov in covs.items():
        c = f @ cov @ f.T
        out[f"{name}deg"] = math.sqrt(float(np.trace(c[:3, :3])))
        out[f"{name}mm"] = math.sqrt(float(np.trace(c[3:, 3:])))
    return out


async def prepare(scene: Path, db: Path) -> dict[str, Any]:
    """Calibrate at home and teach the pose ``TEACH_DELTA_DEG`` away into ``db``."""
    cell = build_runtime(parse_config(scene_config(scene, db)))
    rt, sim = cell.runtime, cell.world
    assert sim is not None, "the noisy scenes are simulated cells"
    await rt.start()
    try:
        cal = await rt.wait_job(rt.start_calibration().id)
        if cal.state != "succeeded":
            return {"error": cal.error}
        await rt.jog(delta_deg=list(TEACH_DELTA_DEG))
        await rt.clock.sleep(0.3)
        truth = sim.truth()
        await rt.teach("bench-noisy")
        active = rt.active_calibration()
        ref, est = active.reference, active.estimate
        rate = min(cam.rate_hz for cam in rt.cameras.values())
        tool = np.asarray(truth["tool_pose"], float)
        dots = np.asarray(truth["marker_world"], float)
        in_tool = (dots - tool[:3, 3]) @ tool[:3, :3]
        one = one_frame(rt, sim, est, ref, np.asarray(truth["joints"], float), in_tool)
        return {
            "taught": truth["tool_pose"],
            "one_frame_deg": one["deg"],
            "one_frame_est_deg": one["est_deg"],
            "one_frame": one,
            "rate_hz": rate,
            "teach_frames": teach_frame_count(rt.config.calibration, est.sigma, rate),
            "condition_number": (cal.result or {}).get("condition_number"),
        }
    finally:
        await rt.close()


async def move(
    scene: Path, db: Path, taught: np.ndarray, seed: int | None = None, **control: Any
) -> dict[str, Any]:
    """A fresh cell at home servos to the taught target; state, tool error, settle time."""
    cell = build_runtime(parse_config(scene_config(scene, db, seed, **control)))
    rt, sim = cell.runtime, cell.world
    assert sim is not None, "the noisy scenes are simulated cells"
    await rt.start()
    try:
        job = await rt.wait_job(rt.start_move(target="bench-noisy", duration_s=MOVE_S).id)
        dp, da = tool_error(sim.truth()["tool_pose"], taught)
        res = job.result or {}
        return {
            "state": job.state,
            "code": (job.error or {}).get("code"),
            "tool_mm": dp,
            "tool_deg": da,
            "settle_s": None if "duration_s" not in res else res["duration_s"] - MOVE_S,
            "residual_px": res.get("residual_px"),
            "settle_setting_s": rt.config.control.settle_s,
        }
    finally:
        await rt.close()


def predicted_deg(prep: dict[str, Any], settle_s: float) -> float:
    """Expected RMS orientation error (deg): teach and settle averages of one frame's."""
    return budget(prep, settle_s)["deg"]


def budget(prep: dict[str, Any], settle_s: float) -> dict[str, float]:
    """Where the expected RMS tool error goes after ``settle_s`` (deg and mm).

    ``teach_deg``/``settle_deg``: the taught target's average (``teach_frames``) and the
    settle's (``rate·settle_s`` frames), each one frame's figure over √N; ``deg`` both
    together; ``jacobian_deg``: the part the calibration's J adds, where it is wrong at the
    goal, over the Cramér–Rao figure with the true J (``best_deg``); the same in mm. The
    reference image adds nothing at the goal (the goal's dots and the measured dots are
    read against the same reference, so its noise cancels at A = A*), and the tracker's
    systematic error is common to the teach and the move at the same pose.
    """
    one = prep["one_frame"]
    n_teach = float(prep["teach_frames"])
    n_settle = max(1.0, prep["rate_hz"] * settle_s)
    spread = math.sqrt(1.0 / n_teach + 1.0 / n_settle)
    out: dict[str, float] = {}
    for unit in ("deg", "mm"):
        out[f"teach_{unit}"] = one[unit] / math.sqrt(n_teach)
        out[f"settle_{unit}"] = one[unit] / math.sqrt(n_settle)
        out[unit] = one[unit] * spread
        out[f"best_{unit}"] = one[f"best_{unit}"] * spread
        out[f"jacobian_{unit}"] = math.sqrt(max(0.0, out[unit] ** 2 - out[f"best_{unit}"] ** 2))
    return out


def _budget_text(prep: dict[str, Any], settle_s: float) -> str:
    b = budget(prep, settle_s)
    one = prep["one_frame"]
    return (
        f"one frame reads {one['deg']:.2f}° / {one['mm']:.1f} mm (Cramér–Rao "
        f"{one['best_deg']:.2f}° / {one['best_mm']:.1f} mm with the true J); predicted RMS "
        f"{b['deg']:.3f}° / {b['mm']:.2f} mm = teach {b['teach_deg']:.3f}° ⊕ settle "
        f"{b['settle_deg']:.3f}°, of which J_est's error {b['jacobian_deg']:.3f}°"
    )


def _line(name: str, prep: dict[str, Any], res: dict[str, Any]) -> str:
    settle = res["settle_s"]
    return (
        f"  {name}: job {res['state']}"
        + (f" ({res['code']})" if res["code"] else "")
        + f", tool {res['tool_mm']:.2f} mm / {res['tool_deg']:.3f}° (< 1 mm, < 0.2°), settled "
        + ("n/a" if settle is None else f"{settle:.2f} s")
        + "; "
        + _budget_text(prep, res["settle_s"] or res["settle_setting_s"])
    )


def _sweep_line(settle: float, prep: dict[str, Any], runs: list[dict[str, Any]]) -> str:
    deg = [r["tool_deg"] for r in runs]
    mm = [r["tool_mm"] for r in runs]
    ok = sum(r["state"] == "succeeded" for r in runs)
    took = [r["settle_s"] for r in runs if r["settle_s"] is not None]
    b = budget(prep, settle)
    return (
        f"    settle_s {settle:g} s: {ok}/{len(runs)} succeeded, orientation RMS "
        f"{math.sqrt(float(np.mean(np.square(deg)))):.3f}° (each "
        + ", ".join(f"{d:.2f}" for d in deg)
        + f"), position RMS {math.sqrt(float(np.mean(np.square(mm)))):.2f} mm, settled in "
        + (f"{max(took):.1f} s at most" if took else "n/a")
        + f"; predicted RMS {b['deg']:.3f}° / {b['mm']:.2f} mm (floor with the true J "
        f"{b['best_deg']:.3f}°, teach alone {b['teach_deg']:.3f}°)"
    )


def bench_noisy(quick: bool = False) -> dict[str, Any]:
    """Print each noisy scene's move, and precision against settle time on the 30° scene.

    ``quick``: the 30° scene only, without the settle sweep (unless ``CELL_BENCH_SETTLE``
    names settle times).
    """
    figures: dict[str, Any] = {}
    default_sweep = "" if quick else "1,3,6,10"
    sweep = env_numbers("CELL_BENCH_SETTLE", default_sweep)
    print(
        "servo on noisy scenes, virtual time: calibrate, teach ~120 mm/13° away, servo back "
        f"({MOVE_S:g} s trajectory)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        picked = sorted(SCENES.glob("*.yaml"))
        if quick:
            picked = [s for s in picked if s.stem.startswith("noisy_30deg")][:1] or picked[:1]
        for scene in picked:
            db = Path(tmp) / f"{scene.stem}.db"
            prep = asyncio.run(prepare(scene, db))
            if "error" in prep:
                print(f"  {scene.stem}: calibration failed: {prep['error']}")
                continue
            copy = Path(tmp) / f"{scene.stem}-move.db"
            shutil.copy(db, copy)
            res = asyncio.run(move(scene, copy, prep["taught"]))
            figures[scene.stem] = {**res, "one_frame": prep["one_frame"]}
            print(_line(scene.stem, prep, res))
            if sweep and scene.stem.startswith("noisy_30deg"):
                print(
                    f"  {scene.stem}, precision against control.settle_s "
                    f"(noise seeds {', '.join(map(str, SWEEP_SEEDS))}; RMS over them):"
                )
                for settle in sweep:
                    runs = []
                    for seed in SWEEP_SEEDS:
                        shutil.copy(db, copy)
                        runs.append(
                            asyncio.run(
                                move(
                                    scene,
                                    copy,
                                    prep["taught"],
                                    seed,
                                    settle_s=settle,
                                    settle_sd_deg=None,  # settle_s alone sets the time
                                )
                            )
                        )
                    figures[f"{scene.stem}_settle_{settle:g}"] = runs
                    print(_sweep_line(settle, prep, runs))
    return figures
