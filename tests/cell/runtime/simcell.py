"""Helpers for the runtime tests on the simulated cell, on virtual time."""

from __future__ import annotations

import asyncio
import os
import weakref
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np

from cell.config import CellConfig, parse_config
from cell.runtime.coordinator import CellRuntime, build_runtime

# The built-in cell's two cameras at 320×240 (same placement and field of view): a third of
# the rendering, for tests whose assertions do not depend on the image's resolution. A store
# calibrated with them (the ``small_db`` fixture) is used with them.
SMALL_CAMERAS: list[dict[str, Any]] = [
    {**c.model_dump(mode="json", exclude_none=True), "resolution": [320, 240]}
    for c in parse_config({}).cameras
]


def config(
    db: Path,
    cameras: list[dict[str, Any]] | None = None,
    *,
    render_workers: bool = False,
    **control: Any,
) -> CellConfig:
    """The built-in simulated cell with its store at ``db``, ``cameras`` in place of the
    built-in ones when given, ``control`` overrides, and ``robot.render_workers`` (the
    cameras drawn side by side in worker processes: worth their start-up on a long run)."""
    raw: dict[str, Any] = {"store": {"path": str(db)}}
    if render_workers:
        raw["robot"] = {"render_workers": True}
    if cameras is not None:
        raw["cameras"] = cameras
    if control:
        raw["control"] = control
    return parse_config(raw)


# Whether the long runs render their cameras side by side in worker processes
# (``robot.render_workers``): only where a core is free for them, not in a pytest-xdist
# worker (``make test``), which already shares the two cores with another. There they
# would gain nothing, and a frame waiting behind four busy processes, and whatever else
# loads the machine, comes closer to the worker's hang timeout (10 s: a calibration failed
# so once, MARKER_NOT_VISIBLE). Rendered in the test's process, the images are the same.
RENDER_WORKERS: bool = "PYTEST_XDIST_WORKER" not in os.environ

_WORLDS: weakref.WeakKeyDictionary[CellRuntime, Any] = weakref.WeakKeyDictionary()


def world(rt: CellRuntime) -> Any:
    """The simulated world beside ``rt`` (for fault injection: ``set_covered``)."""
    return _WORLDS[rt]


def truth(rt: CellRuntime) -> dict[str, Any]:
    """The simulator's ground truth beside ``rt``: ``tool_pose`` (4×4, m), ``joints`` (rad)."""
    out: dict[str, Any] = _WORLDS[rt].truth()
    return out


def run(
    coro_fn: Callable[[CellRuntime], Awaitable[Any]],
    db: Path,
    cameras: list[dict[str, Any]] | None = None,
    *,
    render_workers: bool = False,
    **control: Any,
) -> Any:
    """Start the simulated cell on ``db`` (with ``cameras`` and ``render_workers``, see
    :func:`config`), run ``coro_fn`` on it, and close it.

    The runtime never holds the simulator; :func:`truth` and :func:`world` reach it.
    """

    async def main() -> Any:
        cell = build_runtime(config(db, cameras, render_workers=render_workers, **control))
        rt = cell.runtime
        _WORLDS[rt] = cell.world
        await rt.start()
        try:
            return await coro_fn(rt)
        finally:
            await rt.close()

    return asyncio.run(main())


async def wait_ticks(rt: CellRuntime, n: int) -> None:
    """Let the running move take ``n`` control ticks."""
    while rt._job is None or rt._job.progress.get("ticks", 0) < n:
        await asyncio.sleep(0)


def target_pose(calibrated_db: Path) -> np.ndarray:
    """The tool pose (4×4, m) at which the fixture taught target 'a'."""
    raw = (calibrated_db.parent / "target_pose.npy").read_bytes()
    return np.frombuffer(raw, dtype=np.float64).reshape(4, 4)
