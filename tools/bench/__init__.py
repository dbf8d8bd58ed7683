"""Benchmarks behind ``cell bench NAME``: each prints its figures, none asserts on time.

A benchmark is registered as ``"name": "module:function"`` so that importing this module
stays cheap; the function takes no arguments, prints a human-readable report and returns
a dict of its figures.
"""

from __future__ import annotations

import importlib
import math
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

BENCHMARKS: dict[str, str] = {
    "lie": "tools.bench:bench_lie",
    "sim": "tools.sim:bench_sim",
    "control": "tools.bench:bench_control",
    "runtime": "tools.bench.runtime:bench_runtime",
    "noisy": "tools.bench.noisy:bench_noisy",
    "tracker": "tools.bench.tracker:bench_tracker",
    "api": "tools.bench.api:bench_api",
    "recording": "tools.bench.recording:bench_recording",
    "telemetry": "tools.bench.telemetry:bench_telemetry",
    "abb-sm": "tools.bench.abb_sm:bench_abb_sm",
    "abb": "tools.bench.abb:bench_abb",
    "dice-elevation": "tools.bench.elevation:bench_elevation",
    "tasks": "tools.bench.tasks:bench_tasks",
    "soak": "tools.bench.soak:bench_soak",
}
#: Run only by name, not by ``all``: the soak lasts 30 minutes by default.
LONG: frozenset[str] = frozenset({"soak"})


def run(name: str) -> int:
    """Run one benchmark, or every one for ``all``; returns a process exit code."""
    names = [n for n in BENCHMARKS if n not in LONG] if name == "all" else [name]
    for n in names:
        if n not in BENCHMARKS:
            known = ", ".join(sorted(BENCHMARKS))
            print(f"unknown benchmark {n!r}; known: {known}, all")
            return 2
        module, func = BENCHMARKS[n].split(":")
        fn: Callable[[], dict[str, Any]] = getattr(importlib.import_module(module), func)
        print(f"== bench {n}")
        fn()
    return 0


def time_calls(fn: Callable[[], object], repeats: int = 7, min_time_s: float = 0.2) -> float:
    """Median seconds per call of ``fn``, over ``repeats`` batches of at least ``min_time_s``."""
    fn()
    number = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        dt = time.perf_counter() - t0
        if dt >= min_time_s / repeats:
            break
        number *= 2
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        samples.append((time.perf_counter() - t0) / number)
    return statistics.median(samples)


def bench_lie() -> dict[str, Any]:
    """µs per call of ``fit`` + ``log`` on 4 marker points (target ≤ 30 µs)."""
    from cell.core import lie

    src = np.array([[-60.0, -30.0], [60.0, -30.0], [40.0, 30.0], [-40.0, 30.0]])
    a = lie.exp([12.0, -7.0, math.radians(15.0), 0.1, 0.03, -0.02])
    dst = src @ a[:2, :2].T + a[:2, 2]
    fit_log = time_calls(lambda: lie.log(lie.fit(src, dst).matrix))
    fit_only = time_calls(lambda: lie.fit(src, dst))
    exp_only = time_calls(lambda: lie.exp([1.0, 2.0, 0.1, 0.05, 0.02, 0.01]))
    figures = {
        "fit_log_us": fit_log * 1e6,
        "fit_us": fit_only * 1e6,
        "exp_us": exp_only * 1e6,
    }
    print(f"fit + log, 4 points : {figures['fit_log_us']:7.2f} µs/call   (target ≤ 30 µs)")
    print(f"fit only            : {figures['fit_us']:7.2f} µs/call")
    print(f"exp                 : {figures['exp_us']:7.2f} µs/call")
    return figures


def bench_control() -> dict[str, Any]:
    """µs per control tick for k = 2 cameras: affine_pose (fit + log) + step (target ≤ 100 µs).

    The tick is measured twice: with :func:`cell.core.control.affine_pose` (lie.fit + lie.log
    per camera) and with :class:`cell.core.control.AffinePoseMeter` (same numbers, the fixed
    reference's half of the fit precomputed). The Jacobian is a fixed, well-conditioned
    12×6 matrix: the tick's cost does not depend on its values. Trajectory sampling and the
    Broyden-refined step are timed separately; the runtime samples the reference twice a tick.
    """
    from cell.core.control import (
        AffinePoseMeter,
        BroydenConfig,
        ControlConfig,
        Controller,
        affine_pose,
    )
    from cell.core.jacobian import JacobianEstimate
    from cell.core.trajectory import AffineTrajectory

    rng = np.random.default_rng(0)
    square = np.array([[-60.0, -30.0], [60.0, -30.0], [40.0, 30.0], [-40.0, 30.0]])
    ref = np.stack([square + np.array([300.0, 220.0]), square * 0.9 + np.array([340.0, 240.0])])
    pts = ref + rng.normal(scale=0.5, size=ref.shape) + np.array([3.0, -2.0])
    jac = rng.normal(size=(12, 6)) * np.tile([300.0, 300.0, 0.5, 0.5, 0.3, 0.3], 2)[:, None]
    sigma = np.tile([0.05, 0.05, 0.002, 0.002, 0.002, 0.002], 2)
    est = JacobianEstimate(jacobian=jac, sigma=sigma)
    vmax = (1.0,) * 6
    ctl = Controller(ControlConfig(h=0.02, p=4.0, i=0.5, max_joint_speed=vmax), est)
    meter = AffinePoseMeter(ref)
    a_now = affine_pose(ref, pts)
    traj = AffineTrajectory.line(np.zeros(12), a_now + 1.0, 5.0)
    r0, r1 = traj.sample(1.0), traj.sample(1.02)
    state = ctl.step(ctl.initial_state(), a_now, r0, r1)[1]
    group_ctl = Controller(ControlConfig(h=0.02, p=4.0, max_joint_speed=vmax, error="group"), est)
    broyden = BroydenConfig(enabled=True, min_step_rad=1e-9)
    b_ctl = Controller(ControlConfig(h=0.02, p=4.0, max_joint_speed=vmax, broyden=broyden), est)
    b_state = b_ctl.step(b_ctl.initial_state(), a_now, r0, r1, q=np.zeros(6))[1]
    q_moved = np.full(6, 1e-3)

    figures = {
        "tick_us": time_calls(lambda: ctl.step(state, affine_pose(ref, pts), r0, r1)) * 1e6,
        "tick_meter_us": time_calls(lambda: ctl.step(state, meter(pts), r0, r1)) * 1e6,
        "affine_pose_us": time_calls(lambda: affine_pose(ref, pts)) * 1e6,
        "meter_us": time_calls(lambda: meter(pts)) * 1e6,
        "step_us": time_calls(lambda: ctl.step(state, a_now, r0, r1)) * 1e6,
        "step_group_error_us": time_calls(lambda: group_ctl.step(state, a_now, r0, r1)) * 1e6,
        "step_broyden_update_us": time_calls(lambda: b_ctl.step(b_state, a_now, r0, r1, q=q_moved))
        * 1e6,
        "trajectory_sample_us": time_calls(lambda: traj.sample(1.234)) * 1e6,
    }
    print(f"tick, k=2, affine_pose + step    : {figures['tick_us']:7.2f} µs   (target ≤ 100 µs)")
    print(f"tick, k=2, AffinePoseMeter + step: {figures['tick_meter_us']:7.2f} µs")
    print(f"  affine_pose, k=2               : {figures['affine_pose_us']:7.2f} µs")
    print(f"  AffinePoseMeter, k=2           : {figures['meter_us']:7.2f} µs")
    print(f"  step (vector error, PI)        : {figures['step_us']:7.2f} µs")
    print(f"  step (group error)             : {figures['step_group_error_us']:7.2f} µs")
    print(f"  step with a Broyden update     : {figures['step_broyden_update_us']:7.2f} µs")
    print(f"trajectory sample, k=2           : {figures['trajectory_sample_us']:7.2f} µs")
    return figures
