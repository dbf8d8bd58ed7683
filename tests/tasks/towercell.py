"""The simulated cell for the tower tests: scenes, the operator's two teach poses (from the
stand-in's ``grasp_joints_deg``, as an operator with a pendant would reach them), and the
truth checks of a tower. The tests play the operator and read truth; the job never does."""

from __future__ import annotations

import asyncio
import shutil
import weakref
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np

from cell.config import parse_config
from cell.runtime.coordinator import CellRuntime, build_runtime
from drivers.sim import model
from tests.cell.runtime.simcell import RENDER_WORKERS

# Moves settle on 1 s of still frames (the default is 3 s): the tower has ~20 moves.
CONTROL: dict[str, Any] = {"settle_s": 1.0, "timeout_s": 20.0}
# Where a scene gives no cameras: the built-in ones at 15 Hz (30 Hz built in). The same
# images, half as many per second of the tower's ~20 moves (rendering is most of these
# tests' time); the checks are on the truth and on px residuals, not on the frame rate.
# `make demo` builds the tower at 30 Hz.
DEFAULT_CAMERAS_15HZ: list[dict[str, Any]] = [
    {**c.model_dump(mode="json", exclude_none=True), "rate_hz": 15.0}
    for c in parse_config({}).cameras
]

_WORLDS: weakref.WeakKeyDictionary[CellRuntime, Any] = weakref.WeakKeyDictionary()


def copy_store(src: Path, dst: Path) -> Path:
    """Copy a closed SQLite store (and any WAL files beside it)."""
    shutil.copy(src, dst)
    for suffix in ("-wal", "-shm"):
        side = Path(str(src) + suffix)
        if side.exists():
            shutil.copy(side, Path(str(dst) + suffix))
    return dst


def world(rt: CellRuntime) -> Any:
    """The simulated world beside ``rt``."""
    return _WORLDS[rt]


def run(
    coro_fn: Callable[[CellRuntime], Awaitable[Any]], db: Path, scene: dict[str, Any] | None
) -> Any:
    """Start the simulated cell of ``scene`` (cameras/world overrides; without cameras,
    ``DEFAULT_CAMERAS_15HZ``) on ``db``, run ``coro_fn`` on it, close it."""

    async def main() -> Any:
        raw: dict[str, Any] = {"store": {"path": str(db)}, "control": dict(CONTROL)}
        raw.update(scene or {})
        raw.setdefault("cameras", DEFAULT_CAMERAS_15HZ)
        # the cameras render side by side in worker processes: the same images, sooner
        # (where a core is free for them: simcell.RENDER_WORKERS)
        raw.setdefault("robot", {"render_workers": RENDER_WORKERS})
        cell = build_runtime(parse_config(raw))
        rt = cell.runtime
        _WORLDS[rt] = cell.world
        await rt.start()
        try:
            return await coro_fn(rt)
        finally:
            await rt.close()

    return asyncio.run(main())


async def home(rt: CellRuntime) -> None:
    """Jog home (the operator's usual start)."""
    await rt.jog(joints_deg=list(model.IRB2000.home_deg))


async def teach_two_poses(rt: CellRuntime, die: str) -> None:
    """The operator's two teach poses: ``grasp`` at ``die`` (object dice), then ``place``
    at the scene's first place; lifting straight up from the die first, so the open
    fingers do not drag it."""
    truth = world(rt).truth()
    await home(rt)
    q = truth["dice"][die]["grasp_joints_deg"]
    assert q is not None, f"the stand-in cannot reach {die}"
    await rt.jog(joints_deg=q)
    await rt.teach("grasp", "dice")
    up = model.forward_kinematics(np.radians(q))
    up[2, 3] += 0.1
    await rt.jog(joints_deg=list(np.degrees(model.inverse_kinematics(up, np.radians(q)))))
    await home(rt)
    place = next(iter(truth["places"].values()))["grasp_joints_deg"]
    await rt.jog(joints_deg=place)
    await rt.teach("place")
    await home(rt)


def tower(truth: dict[str, Any]) -> list[tuple[str, np.ndarray]]:
    """The dice standing on the first place, bottom up: (name, centre m), each resting on
    the one below (or the pad) within half the die's size across and 5 mm in height."""
    pad = next(iter(truth["places"].values()))["pose"][:3, 3]
    out: list[tuple[str, np.ndarray]] = []
    below, top = pad[:2], float(pad[2])
    dice = {n: d["pose"][:3, 3] for n, d in truth["dice"].items()}
    while True:
        on = [
            (n, c)
            for n, c in dice.items()
            if n not in dict(out)
            and np.linalg.norm(c[:2] - below) < 0.5 * _size(truth, n)
            and abs(c[2] - _size(truth, n) / 2 - top) < 0.005
        ]
        if not on:
            return out
        name, centre = on[0]
        out.append((name, centre))
        below, top = centre[:2], float(centre[2] + _size(truth, name) / 2)


def _size(truth: dict[str, Any], name: str) -> float:
    return float(truth["dice"][name]["size_m"])


def report(truth: dict[str, Any]) -> str:
    """Where every die is (for assertion messages)."""
    return ", ".join(
        f"{n} at {np.round(d['pose'][:3, 3], 4).tolist()}" for n, d in truth["dice"].items()
    )
