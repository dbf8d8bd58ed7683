"""The simulated cell for the experiments: the real runtime on virtual time, instrumented.

:func:`open_cell` builds a :class:`~cell.runtime.coordinator.CellRuntime` over the
simulated cell from a config mapping, as ``cell serve`` would, with two additions that
belong to the experiment harness and never to the API:

- a :class:`Recorder` in place of the Rerun telemetry, which keeps every servo tick's
  measured and reference affine pose (the per-mode errors of thesis Fig. 4.9);
- ``unchecked=True``: a runtime whose controller skips the stability check of eq. 3.35
  (:func:`cell.core.control.check_stability`), so that the gain sweep can run gains the
  cell refuses. The cell's own watchdogs (divergence, marker lost) stay on, and are what
  ends an unstable run.

The experiments' cell trades precision for speed where it does not change the outcome:
15 teach frames instead of 150, a 1 s settle and a 4 s timeout after each move, and no
dice on the table.
"""

from __future__ import annotations

import contextlib
import math
import tempfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cell.config import parse_config
from cell.core import control
from cell.core.errors import CellError
from cell.core.jacobian import JacobianEstimate
from cell.runtime.coordinator import CellRuntime
from cell.runtime.store import Store
from cell.runtime.telemetry import Telemetry, TelemetryScene, TelemetrySettings

# The experiments' overrides of the built-in cell (see the module docstring).
FAST: dict[str, Any] = {
    "calibration": {"teach_frames": 15},
    "control": {"settle_s": 1.0, "timeout_s": 4.0},
    "world": {"objects": []},
}


class Recorder(Telemetry):
    """A telemetry sink that keeps the servo ticks in memory and drops everything else.

    ``ticks`` holds (t s, measured 6k, reference 6k, commanded q rad) per tick.
    """

    def __init__(self) -> None:
        super().__init__(TelemetrySettings())
        self.enabled = True
        self.ticks: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []

    def start(self, cameras: Any = (), limits: Any = None) -> None:
        """Nothing to open."""

    def close(self) -> None:
        """Nothing to close."""

    def _put(self, kind: str, *args: Any) -> None:
        if kind == "tick":
            _, t, _, _, measured, reference, q = args[:7]
            self.ticks.append((float(t), measured, reference, q))

    def take(self) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
        """The ticks recorded since the last call."""
        out, self.ticks = self.ticks, []
        return out


class UncheckedRuntime(CellRuntime):
    """The runtime with its controller's stability check off (gain sweep only).

    ``gain``, when set, replaces ``control.gains.p`` for the next moves (the sweep runs
    every gain on one calibrated cell).
    """

    gain: float | None = None

    def _controller(
        self,
        est: JacobianEstimate,
        k: int,
        rows: list[int] | None = None,
        p_scale: float = 1.0,
    ) -> control.Controller:
        # Let the cell build its controller at a gain it accepts, then rebuild the same
        # configuration at the requested gain without the check.
        checked = super()._controller(est, k, rows, p_scale * 1e-3)
        p = (self.config.control.gains.p if self.gain is None else self.gain) * p_scale
        cfg = checked.config.model_copy(update={"p": p})
        return control.Controller(cfg, est, verify=False)


@dataclass
class Cell:
    """A started cell: the runtime, the simulated world and the tick recorder."""

    runtime: CellRuntime
    world: Any
    recorder: Recorder
    tmp: tempfile.TemporaryDirectory[str] = field(repr=False)

    def truth(self) -> dict[str, Any]:
        truth: dict[str, Any] = self.world.truth()
        return truth

    async def close(self) -> None:
        await self.runtime.close()
        self.tmp.cleanup()


def merged(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra``'s sections merged one level deep."""
    out = dict(base)
    for k, v in extra.items():
        out[k] = {**out[k], **v} if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


async def open_cell(raw: dict[str, Any], *, unchecked: bool = False) -> Cell:
    """Build and start the runtime for config mapping ``raw`` (merged over :data:`FAST`),
    with its store in a temporary directory."""
    from cell.runtime.build import build_cell

    tmp = tempfile.TemporaryDirectory(prefix="cell-exp-")
    config = parse_config(merged(merged(FAST, raw), {"store": {"path": f"{tmp.name}/cell.db"}}))
    parts = build_cell(config)
    cls = UncheckedRuntime if unchecked else CellRuntime
    world = parts.sim
    rt = cls(
        config,
        robot=parts.robot,
        cameras=parts.cameras,
        clock=parts.clock,
        store=Store(config.store.path),
        detectors=parts.detectors,
        release=None if world is None else world.close,
        telemetry_scene=TelemetryScene(),
    )
    recorder = Recorder()
    rt.telemetry = recorder
    await rt.start()
    return Cell(rt, world, recorder, tmp)


def tool_error(a: Any, b: Any) -> tuple[float, float]:
    """Position (mm) and orientation (deg) difference of two 4×4 tool poses."""
    ta, tb = np.asarray(a, float), np.asarray(b, float)
    dp = 1000.0 * float(np.linalg.norm(ta[:3, 3] - tb[:3, 3]))
    r = ta[:3, :3].T @ tb[:3, :3]
    c = max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0))
    return dp, math.degrees(math.acos(c))


async def calibrate(cell: Cell) -> dict[str, Any]:
    """Calibrate at the current pose; the job's result (condition number, warnings) or
    its error under ``error``."""
    rec = await cell.runtime.wait_job(cell.runtime.start_calibration().id)
    if rec.state != "succeeded":
        return {"error": rec.error}
    return dict(rec.result or {})


async def teach_at(cell: Cell, name: str, q_deg: list[float], home_deg: list[float]) -> Any:
    """Jog to joints ``q_deg``, teach target ``name`` there, jog back to ``home_deg``;
    returns the tool pose (4×4) at the target, from the simulator's truth."""
    rt = cell.runtime
    await rt.jog(joints_deg=q_deg)
    pose = cell.truth()["tool_pose"]
    await rt.teach(name)
    await rt.jog(joints_deg=home_deg)
    return pose


@dataclass
class MoveOutcome:
    """One servo move on the cell.

    Attributes:
        state: the job's final state; code: its error code, or None.
        tool_mm, tool_deg: the tool's distance from the taught pose at the end (truth).
        ticks: the servo ticks (t, measured, reference, q).
        stable: ended without a divergence or a lost marker, within 20 mm and 5° of the
            goal (a move that only failed to settle statistically counts as stable).
    """

    state: str
    code: str | None
    tool_mm: float
    tool_deg: float
    ticks: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]
    stable: bool

    def mode_errors(self) -> np.ndarray:
        """Mean |A_ref − A| per stacked mode over the move (6k), or empty."""
        if not self.ticks:
            return np.zeros(0)
        return np.asarray(np.mean([np.abs(r - m) for _, m, r, _ in self.ticks], axis=0))


async def move(cell: Cell, target: str, taught_pose: Any, duration_s: float) -> MoveOutcome:
    """Servo to taught ``target`` over ``duration_s`` (ramp profile); a fault is reset so
    that the next move can run."""
    rt = cell.runtime
    cell.recorder.take()
    try:
        job = rt.start_move(target=target, duration_s=duration_s, profile="ramp")
        rec = await rt.wait_job(job.id)
        state, code = rec.state, (rec.error or {}).get("code")
    except CellError as exc:  # refused before any motion
        state, code = "refused", exc.code
    ticks = cell.recorder.take()
    dp, da = tool_error(cell.truth()["tool_pose"], taught_pose)
    stable = code not in ("DIVERGED", "MARKER_NOT_VISIBLE", "FAULT", "OVERRUN", "refused")
    stable = stable and state != "refused" and dp < 20.0 and da < 5.0
    if state != "succeeded":
        with contextlib.suppress(CellError):
            await rt.reset()
    return MoveOutcome(state, code, dp, da, ticks, stable)
