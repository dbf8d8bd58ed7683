"""Joint-space keep-out boxes on the simulated cell (virtual time, the shared 320×240
calibration): a jog into or across a box and a calibration whose test movement enters one
are refused before any motion; a servo move whose path crosses one halts at the box's
edge with KEEP_OUT, a fault until reset."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.config import parse_config
from cell.core.errors import KeepOut
from cell.core.states import State
from cell.runtime.coordinator import CellRuntime, build_runtime
from tests.cell.runtime.simcell import SMALL_CAMERAS

FREE: list[float | None] = [None] * 6


def _box(name: str, joint: int, lo: float, hi: float) -> dict[str, Any]:
    """A box bounding one joint (0-based) to [lo, hi] deg, the others free."""
    lower, upper = list(FREE), list(FREE)
    lower[joint], upper[joint] = lo, hi
    return {"name": name, "lower_deg": lower, "upper_deg": upper}


def _run(body: Callable[[CellRuntime], Awaitable[Any]], db: Path, *boxes: dict[str, Any]) -> Any:
    raw = {"store": {"path": str(db)}, "cameras": SMALL_CAMERAS}
    raw["safety"] = {"keep_out": list(boxes)}

    async def main() -> Any:
        rt = build_runtime(parse_config(raw)).runtime
        await rt.start()
        try:
            return await body(rt)
        finally:
            await rt.close()

    return asyncio.run(main())


def _deg(q: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.degrees(q)
    return out


def test_jogs_into_or_across_a_box_are_refused_before_motion(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        q0 = await rt._joints()
        with pytest.raises(KeepOut, match="inside the keep-out box 'fixture'") as err:
            await rt.jog(delta_deg=[0, 0, 0, 5.0, 0, 0])
        assert err.value.code == "KEEP_OUT"
        with pytest.raises(KeepOut, match="passes through the keep-out box 'fixture'"):
            await rt.jog(delta_deg=[0, 0, 0, 10.0, 0, 0])
        assert np.allclose(await rt._joints(), q0, atol=1e-9)
        assert rt.state is State.IDLE  # a refused request, not a fault
        await rt.jog(delta_deg=[0, 0, 0, -5.0, 0, 0])  # the other way is free
        assert _deg(await rt._joints())[3] == pytest.approx(_deg(q0)[3] - 5.0, abs=0.05)

    _run(scenario, small_db, _box("fixture", 3, 4.0, 6.0))


def test_a_calibration_entering_a_box_is_refused_before_its_first_movement(
    small_db: Path,
) -> None:
    async def scenario(rt: CellRuntime) -> None:
        q0 = await rt._joints()
        rec = await rt.wait_job(rt.start_calibration().id)
        assert rec.state == "failed" and rec.error is not None
        assert rec.error["code"] == "KEEP_OUT", rec.error
        assert "calibration stop" in rec.error["message"]
        assert np.allclose(await rt._joints(), q0, atol=1e-9)

    # J4's test movements go ±3° (or more on a noisy camera) from home's 0°
    _run(scenario, small_db, _box("wrist", 3, 2.0, 10.0))


def test_a_servo_move_through_a_box_halts_at_its_edge(small_db: Path) -> None:
    async def scenario(rt: CellRuntime) -> None:
        # target 'a' is taught 10° away on J4: the move must pass J4 = 4..6°
        rec = await rt.wait_job(rt.start_move(target="a", duration_s=1.0).id)
        assert rec.state == "failed" and rec.error is not None
        assert rec.error["code"] == "KEEP_OUT", rec.error
        assert "the controller's next set-point" in rec.error["message"]
        assert rt.state is State.FAULT
        j4 = _deg(await rt._joints())[3]
        assert j4 < 4.0 and math.isfinite(j4)  # held short of the box

    _run(scenario, small_db, _box("fixture", 3, 4.0, 6.0))
