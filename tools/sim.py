"""Command-line helpers for the simulated cell: ``cell sim snapshot`` and ``cell bench sim``."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cell.core.types import Image
from drivers.sim.config import SceneConfig, load_scene
from drivers.sim.rendering import compose
from drivers.sim.timing import DT
from drivers.sim.world import SimCell


def snapshot(scene: str | Path | None, out: str | Path, *, seed: int = 0) -> list[Path]:
    """Render every camera of a scene at the home pose into ``out/<camera>.png``.

    Returns the written paths. Raises ``ConfigError`` for a bad scene file.
    """
    cfg = load_scene(scene)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    with SimCell(cfg, seed=seed) as cell:
        for name in cell.camera_names:
            path = out_dir / f"{name}.png"
            if not cv2.imwrite(str(path), cell.render(name)):
                raise OSError(f"could not write {path}")
            paths.append(path)
    return paths


def _scene_at(resolution: tuple[int, int]) -> SceneConfig:
    base = SceneConfig()
    cams = [c.model_copy(update={"resolution": resolution}) for c in base.cameras]
    return base.model_copy(update={"cameras": cams})


def _renders_per_s(cell: SimCell, batches: int = 5, per_batch: int = 20) -> float:
    """Renders per second, both cameras in turn, the arm moving a little between frames."""
    rng = np.random.default_rng(0)
    names = cell.camera_names
    home = cell.home_q
    rates = []
    for _ in range(batches):
        poses = [home + rng.normal(0.0, 0.02, 6) for _ in range(per_batch)]
        t0 = time.perf_counter()
        for i in range(per_batch):
            cell.set_joints(poses[i])
            cell.render(names[i % len(names)])
        rates.append(per_batch / (time.perf_counter() - t0))
    return statistics.median(rates)


def _ms(fn: Callable[[], object], repeats: int) -> float:
    """Mean wall time of ``fn`` over ``repeats`` calls, ms."""
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1e3


def _full_frame_render(cell: SimCell, name: str) -> Image:
    """The camera's image with the moving layer drawn over the whole frame (reference)."""
    cam = cell.renderer.camera(name)
    return compose(cam, cell.renderer.draw_moving(cam, full_frame=True))


def _frame_split_ms(cell: SimCell, poses: int = 10, repeats: int = 5) -> dict[str, float]:
    """Median per-frame render times (ms) over jogged poses and both cameras: the marker
    dot patches, the whole frame (decals, moving layer, patches, composition), the moving layer
    as the difference, and the whole frame drawn the reference way (moving layer over
    the full image)."""
    rng = np.random.default_rng(1)
    lo, hi = cell.joint_limits
    times: dict[str, list[float]] = {"patch": [], "total": [], "full_frame": []}
    for _ in range(poses):
        cell.set_joints(np.clip(cell.home_q + rng.normal(0.0, 0.05, 6), lo, hi))
        for name in cell.camera_names:
            cam = cell.renderer.camera(name)
            full = partial(_full_frame_render, cell, name)
            times["patch"].append(_ms(partial(cell.renderer.dot_patches, cam), repeats))
            times["total"].append(_ms(partial(cell.renderer.render, name), repeats))
            times["full_frame"].append(_ms(full, repeats))
    out = {k: statistics.median(v) for k, v in times.items()}
    out["moving"] = out["total"] - out["patch"]
    return out


def bench_sim() -> dict[str, Any]:
    """Per-frame render time split and renders per second at 320×240 and 640×480 (default
    scene, two cameras), and physics steps per second (targets: ≥ 60 and ≥ 20 renders/s
    on the 2-core dev machine)."""
    figures: dict[str, Any] = {}
    for w, h in ((320, 240), (640, 480)):
        with SimCell(_scene_at((w, h))) as cell:
            cell.render(cell.camera_names[0])  # warm-up
            figures[f"renders_per_s_{w}x{h}"] = _renders_per_s(cell)
            for key, ms in _frame_split_ms(cell).items():
                figures[f"{key}_ms_{w}x{h}"] = ms
    with SimCell(SceneConfig()) as cell:
        n = 480
        rates = []
        for k in range(5):
            target = cell.home_q + (0.2 if k % 2 == 0 else -0.2)
            cell.command(target)
            t0 = time.perf_counter()
            for _ in range(n):
                cell.step(DT)
            rates.append(n / (time.perf_counter() - t0))
        figures["physics_steps_per_s"] = statistics.median(rates)
    r1, r2 = figures["renders_per_s_320x240"], figures["renders_per_s_640x480"]
    steps = figures["physics_steps_per_s"]
    print(f"renders/s at 320×240 : {r1:7.1f}   (target ≥ 60)")
    print(f"renders/s at 640×480 : {r2:7.1f}   (target ≥ 20)")
    print("per frame, ms (median) : moving layer   dot patches   total   full-frame reference")
    for res in ("320x240", "640x480"):
        print(
            f"  {res:20s} : {figures[f'moving_ms_{res}']:12.2f}  "
            f"{figures[f'patch_ms_{res}']:12.2f}  {figures[f'total_ms_{res}']:6.2f}"
            f"   {figures[f'full_frame_ms_{res}']:8.2f}"
        )
    print(f"physics steps/s      : {steps:7.0f}   ({steps / 240:.1f}× real time at 240 Hz)")
    return figures
