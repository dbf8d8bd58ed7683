"""``cell demo``: the method at work on the simulated cell, driven over the REST API.

``cell demo`` (and ``make demo``) builds the three-dice tower (:func:`run_tower_demo`):

1. Start the API server on the default simulated cell (a throwaway store and token), with
   telemetry to ``runs/demo-<time>.rrd`` (``--viewer``: to a spawned Rerun viewer as well).
2. Over HTTP: calibrate; teach ``grasp`` at a die and ``place`` on the pad by jogging to
   the simulator's stand-in joints (:mod:`tools.tower`), as an operator would with a
   pendant; then build the tower with one ``POST /jobs {"task": "dice_tower"}``, a
   progress line naming the step.
3. Print the calibration's condition number, each move's final residual (px, from the
   job) and error (mm, deg, from the simulator's truth), the grasps, the tower's height
   against the expected one and the wall time. Exit 0 only when the tower stands, by the
   truth. ``--keep-serving`` keeps the API up afterwards.

``cell demo servo`` is the servo demo (:func:`run_servo_demo`):

1. Start the API server on the simulated cell (a throwaway store and token).
2. Over HTTP: calibrate (test movements → the image Jacobian).
3. Jog to a pose about 150 mm and 15° from the calibration pose, and teach it.
4. Jog home, then servo back to the taught pose from the marker images alone.

The jog target is chosen with the simulator's arm model (inverse kinematics), the way an
operator would pick a teach pose with a pendant; the servo itself never sees a kinematic
model. The figures printed at the end come from the API (residual, condition number) and
from the simulator's ground truth (tool error); the exit code is 0 only when the #6
precision targets are met.
"""

from __future__ import annotations

import contextlib
import math
import secrets
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from api.app import create_app
from api.auth import ApiToken
from api.server import ServerThread
from cell.config import (
    ApiConfig,
    CellConfig,
    RerunConfig,
    StoreConfig,
    TelemetryConfig,
    load_config,
)
from cell.core.errors import CellError
from cell.core.types import FloatArray
from drivers.sim.config import RobotConfig as SimRobotConfig

TARGET_RESIDUAL_PX = 0.2
TARGET_POSITION_MM = 1.0
TARGET_ORIENTATION_DEG = 0.2

# The teach pose relative to the calibration pose: a translation in the world (m) and a
# rotation about an axis in the tool frame (mostly about the marker's normal, partly about
# the approach axis), 150 mm and 15° as in issue #6's precision target.
TEACH_OFFSET_M = np.array([0.0, 0.12, 0.09])
TEACH_AXIS_TOOL = np.array([0.8, 0.0, 0.6])
TEACH_ANGLE_DEG = 15.0


def pose_error(a: FloatArray, b: FloatArray) -> tuple[float, float]:
    """(position error in mm, orientation error in degrees) between two 4×4 poses (m)."""
    dp = float(np.linalg.norm(a[:3, 3] - b[:3, 3])) * 1e3
    r = a[:3, :3].T @ b[:3, :3]
    c = max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0))
    return dp, math.degrees(math.acos(c))


def _axis_angle(axis: FloatArray, angle: float) -> FloatArray:
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    rot: FloatArray = np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)
    return rot


def teach_joints(home_deg: list[float]) -> tuple[list[float], float, float]:
    """Joint angles (deg) of the teach pose, and its planned distance (mm) and angle (deg)
    from the pose at ``home_deg``, from the simulator's arm model."""
    from drivers.sim.model import forward_kinematics, inverse_kinematics

    q_home = np.radians(home_deg)
    t_home = forward_kinematics(q_home)
    target = t_home.copy()
    target[:3, 3] += TEACH_OFFSET_M
    target[:3, :3] = t_home[:3, :3] @ _axis_angle(TEACH_AXIS_TOOL, math.radians(TEACH_ANGLE_DEG))
    q = inverse_kinematics(target, q0=q_home)
    mm, deg = pose_error(t_home, forward_kinematics(q))
    return [math.degrees(x) for x in q], mm, deg


class _Client:
    def __init__(self, url: str, token: str) -> None:
        self.http = httpx.Client(
            base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=600.0
        )

    def call(self, method: str, path: str, json: Any = None) -> Any:
        resp = self.http.request(method, path, json=json)
        if resp.status_code >= 400:
            err = resp.json().get("error", {})
            raise CellError(f"{method} {path}: {err.get('code')}: {err.get('message')}")
        return resp.json()

    def job(
        self, method: str, path: str, json: Any = None, *, check: bool = True
    ) -> dict[str, Any]:
        """Start a job and wait for it to end; raises when it fails, unless not ``check``."""
        href = self.call(method, path, json)["href"]
        while True:
            job: dict[str, Any] = self.call("GET", href)
            ended = job["state"] in ("succeeded", "failed", "cancelled")
            if ended and (job["state"] == "succeeded" or not check):
                return job
            if ended:
                err = job.get("error") or {}
                raise CellError(
                    f"{path} job {job['state']}: {err.get('code')}: {err.get('message')}"
                )
            time.sleep(0.05)

    def tool(self) -> FloatArray:
        return np.asarray(self.call("GET", "/sim/truth")["tool_pose"], dtype=float)


def demo_config(
    path: str | None, workdir: Path, telemetry: RerunConfig | None = None
) -> CellConfig:
    """The cell of ``path`` (default: the built-in one), with a throwaway store and token,
    and ``telemetry`` when given. A simulated robot on virtual time renders its cameras
    side by side in worker processes (``robot.render_workers``): the same images, sooner."""
    cfg = load_config(path)
    api = cfg.api.model_copy(update={"token_file": str(workdir / "api-token")})
    update: dict[str, Any] = {
        "store": StoreConfig(path=str(workdir / "cell.db")),
        "api": ApiConfig.model_validate(api.model_dump()),
    }
    if isinstance(cfg.robot, SimRobotConfig) and cfg.time_mode == "virtual":
        update["robot"] = cfg.robot.model_copy(update={"render_workers": True})
    if telemetry is not None:
        update["telemetry"] = TelemetryConfig(rerun=telemetry)
    return cfg.model_copy(update=update)


def run_servo_demo(config_path: str | None = None) -> int:
    """Run the servo demo; returns 0 when the precision targets are met, 1 otherwise."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cell-demo-") as tmp:
        try:
            config = demo_config(config_path, Path(tmp))
            token = secrets.token_urlsafe(32)
            app = create_app(config, token=ApiToken(token, "generated"))
            with ServerThread(app) as server:
                print(f"cell demo: the simulated cell, served at {server.url}")
                figures = _run(_Client(server.url, token))
        except (CellError, RuntimeError, ValueError) as exc:
            print(f"cell demo: FAILED: {exc}", file=sys.stderr)
            return 1
    wall = time.perf_counter() - t0
    ok = (
        figures["residual_px"] < TARGET_RESIDUAL_PX
        and figures["position_mm"] < TARGET_POSITION_MM
        and figures["orientation_deg"] < TARGET_ORIENTATION_DEG
    )
    print("result:")
    print(f"  condition number        {figures['condition_number']:8.1f}")
    print(
        f"  final marker residual   {figures['residual_px']:8.3f} px   "
        f"(target < {TARGET_RESIDUAL_PX} px)"
    )
    print(
        f"  tool position error     {figures['position_mm']:8.3f} mm   "
        f"(target < {TARGET_POSITION_MM} mm, simulator truth)"
    )
    print(
        f"  tool orientation error  {figures['orientation_deg']:8.3f} °    "
        f"(target < {TARGET_ORIENTATION_DEG}°, simulator truth)"
    )
    print(f"  wall time               {wall:8.1f} s")
    print("PASS: the precision targets are met" if ok else "FAIL: a precision target is missed")
    return 0 if ok else 1


def _run(api: _Client) -> dict[str, float]:
    status = api.call("GET", "/status")
    home = status["joints_deg"]
    t = time.perf_counter()
    cal = api.job("POST", "/calibrate")["result"]
    print(
        f"1. calibrated: condition number {cal['condition_number']:.1f} "
        f"({time.perf_counter() - t:.1f} s)"
    )

    joints, plan_mm, plan_deg = teach_joints(home)
    t_home = api.tool()
    api.call("POST", "/jog", {"joints_deg": joints})
    taught = api.tool()
    away_mm, away_deg = pose_error(t_home, taught)
    delta = ", ".join(f"{j - h:+.1f}" for j, h in zip(joints, home, strict=True))
    print(
        f"2. jogged to the teach pose: {away_mm:.1f} mm and {away_deg:.1f}° from the "
        f"calibration pose (planned {plan_mm:.1f} mm, {plan_deg:.1f}°; Δjoints [{delta}]°)"
    )
    api.call("POST", "/teach", {"name": "demo_pose"})
    print('   taught it as "demo_pose"')

    api.call("POST", "/jog", {"joints_deg": home})
    start_mm, start_deg = pose_error(api.tool(), taught)
    t = time.perf_counter()
    job = api.job("POST", "/move", {"target": "demo_pose", "duration_s": 3.0}, check=False)
    arrived = api.tool()
    mm, deg = pose_error(arrived, taught)
    print(f"3. jogged home ({start_mm:.1f} mm, {start_deg:.1f}° away), then servoed back to")
    if job["state"] == "succeeded":
        move = job["result"]
        residual = float(move["residual_px"])
        print(
            f'   "demo_pose": {move["ticks"]} ticks, {move["duration_s"]:.2f} s cell time, '
            f"{time.perf_counter() - t:.1f} s wall"
        )
    else:
        err = job.get("error") or {}
        residual = float((err.get("details") or {}).get("residual_px", math.nan))
        print(f'   "demo_pose": the move {job["state"]}: {err.get("code")}: {err.get("message")}')
    return {
        "condition_number": float(cal["condition_number"]),
        "residual_px": residual,
        "position_mm": mm,
        "orientation_deg": deg,
    }


# --- the tower demo ---------------------------------------------------------------------


def _progress_line() -> Callable[[str, dict[str, Any]], None]:
    """Prints the job's current step: one line rewritten on a terminal, else a line each."""
    tty = sys.stdout.isatty()
    t0: float | None = None

    def show(step: str, details: dict[str, Any]) -> None:
        nonlocal t0
        t0 = time.perf_counter() if t0 is None else t0
        die = details.get("die")
        text = f"   [{time.perf_counter() - t0:6.1f} s] {step}" + (f" ({die})" if die else "")
        if tty:
            print(f"\r{text:<78}", end="", flush=True)
        else:
            print(text, flush=True)

    return show


def print_tower_report(report: Any, wall_s: float) -> None:
    """The demo's summary: condition number, moves, grasps, tower height, wall time."""
    v = report.verdict
    print("result:")
    print(f"  calibration condition number  {report.condition_number:.1f}")
    print("  moves: final residual (px, job) and error from the truth (horizontal mm,")
    print("         vertical mm, yaw ° modulo 90), from the truth at each move's end")
    for row in report.moves:
        move, err = row["move"], row["error"]
        label = f"{move.get('step', '?')}" + (f" {move['die']}" if move.get("die") else "")
        figures = (
            f"{err.xy_mm:6.1f} mm {err.z_mm:+7.1f} mm {err.yaw_deg:5.1f}°  {err.against}"
            if err is not None
            else "(no truth at its end)"
        )
        print(f"    {label:<24} {float(move.get('residual_px', math.nan)):7.3f} px  {figures}")
    for g in report.grasps:
        held = g.get("holding") or "nothing"
        print(f"  grasp {g.get('die')}: closed {g.get('closed')}, holding {held}")
    for p in v.placements:
        print(
            f"  level {p.level}: {p.die}, {p.offset_mm:.1f} mm and {p.yaw_deg:.1f}° off the "
            f"{'pad' if p.level == 0 else 'die below'}"
        )
    print(
        f"  tower height   {v.height_m * 1e3:6.1f} mm (expected {v.expected_m * 1e3:.1f} mm, "
        f"{len(v.stack)} dice: {', '.join(v.stack) or 'none'})"
    )
    job = report.run.job
    err = job.get("error") or {}
    ended = f"{job['state']}" + (f" ({err.get('code')}: {err.get('message')})" if err else "")
    print(
        f"  job            {report.run.cell_s:6.1f} s cell time, {report.run.wall_s:.1f} s wall, "
        f"{ended}"
    )
    print(f"  wall time      {wall_s:6.1f} s")
    print("PASS: the tower stands" if v.stands else "FAIL: the tower does not stand")


def run_tower_demo(
    config_path: str | None = None,
    *,
    viewer: bool = False,
    keep_serving: bool = False,
    runs_dir: str | Path = "runs",
    count: int = 3,
) -> int:
    """Run the tower demo (see the module docstring); 0 when the tower stands, else 1."""
    from tools.tower import RestClient, build_tower

    t0 = time.perf_counter()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    rrd = Path(runs_dir) / f"demo-{stamp}.rrd"
    # the recording always; --viewer adds a spawned viewer beside it
    telemetry = RerunConfig(spawn=viewer, save=str(rrd))
    with tempfile.TemporaryDirectory(prefix="cell-demo-") as tmp:
        try:
            config = demo_config(config_path, Path(tmp), telemetry)
            token = secrets.token_urlsafe(32)
            app = create_app(config, token=ApiToken(token, "generated"))
            with ServerThread(app) as server:
                print(f"cell demo: the simulated cell, served at {server.url}")
                print(f"  telemetry: {rrd}" + (" and a Rerun viewer" if viewer else ""))
                api = RestClient(server.url, token)
                report = build_tower(api, count, on_step=_progress_line())
                if sys.stdout.isatty():
                    print()
                print_tower_report(report, time.perf_counter() - t0)
                if keep_serving:
                    _serve_on(server.url, token)
                api.close()
        except (CellError, RuntimeError, ValueError, httpx.HTTPError) as exc:
            print(f"\ncell demo: FAILED: {exc}", file=sys.stderr)
            return 1
    return 0 if report.verdict.stands else 1


def _serve_on(url: str, token: str) -> None:
    """--keep-serving: the API stays up until Ctrl-C."""
    print(f"serving on {url} (token {token}); Ctrl-C to stop")
    with contextlib.suppress(KeyboardInterrupt):
        while True:
            time.sleep(1.0)
