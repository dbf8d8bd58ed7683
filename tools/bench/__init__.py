"""Benchmarks behind ``cell bench [NAME]``: each prints its figures, none asserts on time.

A benchmark is registered as ``"name": "module:function"`` so that importing this module
stays cheap; the function prints a human-readable report and returns a dict of its
figures. One that takes a ``quick`` keyword has a quick mode (fewer poses, scenes or
seconds), which ``cell bench`` with no name uses for every benchmark.

``cell bench --json FILE`` writes one JSON document: the machine (:func:`machine`), and
per benchmark its figures, its wall time and any error that stopped it.
"""

from __future__ import annotations

import datetime
import importlib
import importlib.metadata
import inspect
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

BENCHMARKS: dict[str, str] = {
    "lie": "tools.bench:bench_lie",
    "sim": "tools.sim:bench_sim",
    "control": "tools.bench.control:bench_control",
    "runtime": "tools.bench.runtime:bench_runtime",
    "noisy": "tools.bench.noisy:bench_noisy",
    "tracker": "tools.bench.tracker:bench_tracker",
    "api": "tools.bench.api:bench_api",
    "recording": "tools.bench.recording:bench_recording",
    "telemetry": "tools.bench.telemetry:bench_telemetry",
    "abb-sm": "tools.bench.abb_sm:bench_abb_sm",
    "abb": "tools.bench.abb:bench_abb",
    "abb-faults": "tools.bench.abb_faults:bench_abb_faults",
    "dice-elevation": "tools.bench.elevation:bench_elevation",
    "dice-scenes": "tools.bench.dice_scenes:bench_dice_scenes",
    "tasks": "tools.bench.tasks:bench_tasks",
    "soak": "tools.bench.soak:bench_soak",
    "safety": "tools.bench.safety:bench_safety",
}
#: Left out of ``all`` (the soak lasts 30 minutes by default); run by name, or in its
#: quick mode (one minute) by ``cell bench`` with no name.
LONG: frozenset[str] = frozenset({"soak"})

# The libraries whose versions the figures depend on (distribution names).
LIBRARIES: tuple[str, ...] = (
    "numpy",
    "scipy",
    "opencv-python-headless",
    "opencv-python",
    "pybullet",
    "fastapi",
    "uvicorn",
    "httpx",
    "pydantic",
    "rerun-sdk",
    "abb-robot-client",
    "protobuf",
)


class BenchSettingError(ValueError):
    """An environment knob of a benchmark (``CELL_BENCH_*``) that does not parse."""


def _number(name: str, raw: str, part: str, hint: str) -> float:
    try:
        x = float(part)
    except ValueError:
        x = math.nan
    if not math.isfinite(x):
        raise BenchSettingError(f"{name}={raw!r}: {part!r} is not a number ({hint})")
    return x


def env_numbers(name: str, default: str) -> list[float]:
    """The comma-separated numbers of environment variable ``name`` (``default`` when unset;
    none when empty).

    Raises :class:`BenchSettingError` naming the variable and the value for anything that
    is not a finite number.
    """
    raw = os.environ.get(name, default)
    hint = "give numbers separated by commas"
    return [_number(name, raw, p.strip(), hint) for p in raw.split(",") if p.strip()]


def env_number(name: str, default: float) -> float:
    """The number in environment variable ``name`` (``default`` when unset or empty);
    raises :class:`BenchSettingError` naming it for anything else."""
    raw = os.environ.get(name, "").strip()
    return _number(name, raw, raw, "give one number") if raw else default


def benchmark(name: str) -> Callable[..., dict[str, Any]]:
    """The function registered under ``name`` (imported on demand)."""
    module, func = BENCHMARKS[name].split(":")
    fn: Callable[..., dict[str, Any]] = getattr(importlib.import_module(module), func)
    return fn


def has_quick_mode(fn: Callable[..., object]) -> bool:
    """Whether a benchmark function takes the ``quick`` keyword."""
    return "quick" in inspect.signature(fn).parameters


def machine() -> dict[str, Any]:
    """What the figures were measured on: CPU, cores, memory, OS, Python, library versions,
    the git commit of the code, and the date (UTC)."""
    libs: dict[str, str | None] = {}
    for lib in LIBRARIES:
        try:
            libs[lib] = importlib.metadata.version(lib)
        except importlib.metadata.PackageNotFoundError:
            continue
    try:
        import cv2

        libs["opencv (cv2)"] = cv2.__version__
    except ImportError:  # pragma: no cover - a dependency of the package
        pass
    return {
        "cpu_model": _cpu_model(),
        "cpu_cores_logical": os.cpu_count(),
        "cpu_cores_usable": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else None,
        "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "memory_gib": _memory_gib(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "libraries": libs,
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": None if (st := _git("status", "--porcelain")) is None else bool(st),
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _git(*args: str) -> str | None:
    """``git ARGS`` in the source tree, stripped; None without git or outside a checkout."""
    try:
        out = subprocess.run(
            ["git", *args],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def _jsonable(x: Any) -> Any:
    """Figures as plain JSON: numpy scalars and arrays to numbers and lists, NaN and
    infinity to None (JSON has neither), tuples to lists, other objects to their text."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, bool) or x is None or isinstance(x, str | int):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return str(x)


def run_all(names: Sequence[str], *, quick: bool, json_path: Path | None = None) -> dict[str, Any]:
    """Run ``names`` in order, each in its quick mode when ``quick``; the report.

    A benchmark that raises is recorded with its error and the others still run. With
    ``json_path`` the report is written there as one JSON document (NaN as null).
    """
    report: dict[str, Any] = {
        "machine": machine(),
        "quick": quick,
        "benchmarks": {},
    }
    t_all = time.perf_counter()
    for name in names:
        fn = benchmark(name)
        mode = quick and has_quick_mode(fn)
        print(f"== bench {name}" + (" (quick)" if mode else ""), flush=True)
        t0 = time.perf_counter()
        entry: dict[str, Any] = {"quick": mode}
        try:
            entry["figures"] = fn(quick=True) if mode else fn()
        except Exception as exc:  # one benchmark's failure is a figure, not the end
            entry["error"] = f"{type(exc).__name__}: {exc}"
            entry["traceback"] = traceback.format_exc(limit=8)
            print(f"bench {name} failed: {entry['error']}", flush=True)
        entry["wall_s"] = time.perf_counter() - t0
        print(f"-- bench {name}: {entry['wall_s']:.1f} s", flush=True)
        report["benchmarks"][name] = entry
    report["wall_s"] = time.perf_counter() - t_all
    failed = [n for n, e in report["benchmarks"].items() if "error" in e]
    print(
        f"== {len(names)} benchmark(s) in {report['wall_s']:.0f} s"
        + (f"; failed: {', '.join(failed)}" if failed else "")
    )
    if json_path is not None:
        doc = json.dumps(_jsonable(report), indent=2, ensure_ascii=False, allow_nan=False)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(doc + "\n", encoding="utf-8")
        print(f"wrote {json_path}")
    return report


def run(
    name: str | None = None, *, quick: bool | None = None, json_path: Path | None = None
) -> int:
    """``cell bench [NAME]``: one benchmark, ``all`` of them, or, with no name, all of them
    in quick mode; returns a process exit code (1 when a benchmark failed).

    ``quick`` overrides the mode (None: quick only when no name is given).
    """
    if name is None:
        names, mode = list(BENCHMARKS), True if quick is None else quick
    elif name == "all":
        names, mode = [n for n in BENCHMARKS if n not in LONG], bool(quick)
    elif name in BENCHMARKS:
        names, mode = [name], bool(quick)
    else:
        known = ", ".join(sorted(BENCHMARKS))
        print(f"unknown benchmark {name!r}; known: {known}, all", file=sys.stderr)
        return 2
    report = run_all(names, quick=mode, json_path=json_path)
    return 1 if any("error" in e for e in report["benchmarks"].values()) else 0


def time_calls(
    fn: Callable[[], object],
    repeats: int = 7,
    min_time_s: float = 0.2,
    clock: Callable[[], float] = time.perf_counter,
) -> float:
    """Median seconds per call of ``fn``, over ``repeats`` batches of at least ``min_time_s``.

    ``clock`` is wall time by default; ``time.process_time`` gives the CPU time this
    process spent, which a machine busy with other work inflates far less.
    """
    fn()
    number = 1
    while True:
        t0 = clock()
        for _ in range(number):
            fn()
        dt = clock() - t0
        if dt >= min_time_s / repeats:
            break
        number *= 2
    samples = []
    for _ in range(repeats):
        t0 = clock()
        for _ in range(number):
            fn()
        samples.append((clock() - t0) / number)
    return statistics.median(samples)


def bench_lie(quick: bool = False) -> dict[str, Any]:
    """µs per call of ``fit`` + ``log`` on 4 marker points (target ≤ 30 µs), beside one
    bare 3×3 numpy product (numpy's per-call floor on this machine)."""
    from cell.core import lie

    min_time = 0.05 if quick else 0.2
    src = np.array([[-60.0, -30.0], [60.0, -30.0], [40.0, 30.0], [-40.0, 30.0]])
    a = lie.exp([12.0, -7.0, math.radians(15.0), 0.1, 0.03, -0.02])
    dst = src @ a[:2, :2].T + a[:2, 2]
    v = [1.0, 2.0, 0.1, 0.05, 0.02, 0.01]
    fit_log = time_calls(lambda: lie.log(lie.fit(src, dst).matrix), min_time_s=min_time)
    fit_only = time_calls(lambda: lie.fit(src, dst), min_time_s=min_time)
    exp_only = time_calls(lambda: lie.exp(v), min_time_s=min_time)
    exp_plain = time_calls(lambda: lie.exp_parts(*v), min_time_s=min_time)
    bare = time_calls(lambda: a @ a, min_time_s=min_time)
    figures = {
        "fit_log_us": fit_log * 1e6,
        "fit_us": fit_only * 1e6,
        "exp_us": exp_only * 1e6,
        "exp_parts_us": exp_plain * 1e6,
        "baseline_matmul_3x3_us": bare * 1e6,
        "ratio_fit_log": fit_log / bare,
    }
    print(
        f"fit + log, 4 points : {figures['fit_log_us']:7.2f} µs/call   (target ≤ 30 µs)"
        f"   {figures['ratio_fit_log']:.1f}× the baseline"
    )
    print(f"fit only            : {figures['fit_us']:7.2f} µs/call")
    print(f"exp                 : {figures['exp_us']:7.2f} µs/call")
    print(f"exp on plain floats : {figures['exp_parts_us']:7.2f} µs/call (the hot path's)")
    print(f"baseline: 3×3 a @ a : {figures['baseline_matmul_3x3_us']:7.2f} µs/call")
    return figures
