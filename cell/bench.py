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
    "lie": "cell.bench:bench_lie",
    "sim": "drivers.sim.tools:bench_sim",
}


def run(name: str) -> int:
    """Run one benchmark, or every one for ``all``; returns a process exit code."""
    names = list(BENCHMARKS) if name == "all" else [name]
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
    from cell import lie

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
