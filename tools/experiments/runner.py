"""``cell experiments``: run the registered experiments and write the report.

Writes into ``--out DIR``: ``report.md`` (a summary table of the thesis's claims beside our
measurements, then per experiment its claim, result, method, table and plots), the PNG
plots, and ``results.json`` (every :class:`~tools.experiments.base.ExperimentResult`, the
machine, the wall time). An experiment that raises is reported as failed and the others
still run (exit code 1); a registered experiment whose module is not in this build is
reported as not available.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib
import json
import os
import platform
import sys
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tools.experiments.base import EXPERIMENTS, Context, Experiment, ExperimentResult, jsonable


class _Bar:
    """One sweep's bar in a shared rich progress display."""

    def __init__(self, progress: Any, total: int | None, description: str) -> None:
        self._progress = progress
        self._task = progress.add_task(description, total=total)

    def advance(self) -> None:
        self._progress.advance(self._task)

    def close(self) -> None:
        self._progress.stop_task(self._task)


def _load(key: str) -> Experiment | None:
    """The experiment registered as ``key``, or None when its module is not in this build."""
    module, func = EXPERIMENTS[key].split(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            return None
        raise
    fn: Experiment = getattr(mod, func)
    return fn


def _placeholder(key: str, summary: str, notes: str = "") -> ExperimentResult:
    return ExperimentResult(
        key=key,
        title=key,
        thesis_ref="-",
        thesis_claim="-",
        measured_summary=summary,
        agrees=None,
        method="-",
        notes=notes,
    )


def machine() -> dict[str, Any]:
    """The machine and library versions the figures came from."""
    import matplotlib
    import numpy

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if "model name" in ln), cpu)
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "numpy": numpy.__version__,
        "matplotlib": matplotlib.__version__,
    }


def run(
    out_dir: Path,
    *,
    quick: bool = False,
    only: Sequence[str] | None = None,
    seed: int = 0,
    progress: bool = True,
) -> tuple[list[ExperimentResult], bool]:
    """Run the experiments (all, or ``only`` those keys) and write the report into
    ``out_dir``. Returns the results and whether every one ran."""
    import matplotlib

    matplotlib.use("Agg")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    keys = list(EXPERIMENTS) if not only else list(only)
    for k in keys:
        if k not in EXPERIMENTS:
            raise KeyError(f"unknown experiment {k!r}; known: {', '.join(EXPERIMENTS)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    results: list[ExperimentResult] = []
    ok = True
    t_all = time.perf_counter()
    bars = Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        disable=not progress,
        transient=False,
    )
    with bars:
        ctx = Context(
            out_dir=out_dir,
            quick=quick,
            seed=seed,
            progress_factory=lambda total, desc: _Bar(bars, total, desc),
        )
        for key in keys:
            t0 = time.perf_counter()
            try:
                fn = _load(key)
                res = fn(ctx) if fn is not None else _placeholder(key, "not in this build")
            except Exception as exc:
                ok = False
                res = _placeholder(
                    key, f"failed: {type(exc).__name__}: {exc}", traceback.format_exc()
                )
            res.wall_s = time.perf_counter() - t0
            results.append(res)
    wall = time.perf_counter() - t_all
    meta = {
        "generated": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "quick": quick,
        "seed": seed,
        "wall_s": wall,
        "command": "cell experiments --out DIR" + (" --quick" if quick else ""),
        "machine": machine(),
    }
    doc = {**meta, "experiments": [jsonable(dataclasses.asdict(r)) for r in results]}
    (out_dir / "results.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    (out_dir / "report.md").write_text(report(results, meta), encoding="utf-8")
    return results, ok


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def _verdict(agrees: bool | None) -> str:
    return {True: "yes", False: "**no**", None: "n/a"}[agrees]


def report(results: Sequence[ExperimentResult], meta: dict[str, Any]) -> str:
    """The Markdown report: a summary table, then one section per experiment."""
    m = meta["machine"]
    lines = [
        "# The thesis's experiments, reproduced",
        "",
        f"Generated {meta['generated']} by `{meta['command']}` in {meta['wall_s']:.0f} s of "
        f"wall time on {m['cpu']} ({m['cores']} cores), Python {m['python']}, numpy "
        f"{m['numpy']}." + (" **Quick run: a few points per sweep.**" if meta["quick"] else ""),
        "",
        "| experiment | thesis | thesis's claim | measured here | agrees |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in results:
        lines.append(
            f"| [{_cell(r.title)}](#{r.key}) | {_cell(r.thesis_ref)} | {_cell(r.thesis_claim)} "
            f"| {_cell(r.measured_summary)} | {_verdict(r.agrees)} |"
        )
    for r in results:
        lines += [
            "",
            f'<a id="{r.key}"></a>',
            f"## {r.title}",
            "",
            f"- **Thesis ({r.thesis_ref}):** {r.thesis_claim}",
            f"- **Measured:** {r.measured_summary}",
            f"- **Agrees:** {_verdict(r.agrees)}",
            f"- **How:** {r.method}",
            f"- **Wall time:** {r.wall_s:.1f} s",
        ]
        if r.columns:
            lines += ["", "| " + " | ".join(_cell(c) for c in r.columns) + " |"]
            lines.append("|" + " --- |" * len(r.columns))
            lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in r.rows]
        for f in r.figures:
            lines += ["", f"![{r.title}]({f})"]
        if r.notes:
            lines += ["", "```", r.notes.rstrip(), "```"]
    return "\n".join(lines) + "\n"


def add_command(sub: Any) -> None:
    """Register ``cell experiments`` on the CLI's sub-parsers."""
    p = sub.add_parser(
        "experiments",
        help="reproduce the thesis's experiments on virtual time; writes report.md, PNG "
        "plots and results.json",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the report")
    p.add_argument("--quick", action="store_true", help="a few points per sweep")
    p.add_argument(
        "--only", nargs="+", choices=list(EXPERIMENTS), metavar="KEY", help="run these only"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic noise")
    p.set_defaults(func=_cmd)


def _cmd(args: argparse.Namespace) -> int:
    results, ok = run(
        Path(args.out),
        quick=args.quick,
        only=args.only,
        seed=args.seed,
        progress=sys.stderr.isatty(),
    )
    for r in results:
        print(f"{r.key:22s} {_verdict(r.agrees):7s} {r.wall_s:6.1f} s  {r.measured_summary}")
    print(f"report: {Path(args.out) / 'report.md'}")
    return 0 if ok else 1
