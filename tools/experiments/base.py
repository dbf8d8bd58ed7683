"""The interface every experiment of ``cell experiments`` follows.

An experiment is a module-level function ``run(ctx: Context) -> ExperimentResult``,
registered in :data:`EXPERIMENTS` as ``"key": "module:function"`` so that importing this
module stays cheap (matplotlib, pybullet and the runtime load only when an experiment
runs). The runner (:mod:`tools.experiments.runner`) calls each in registry order, times it,
and writes ``report.md`` (the thesis's claim beside our measured result, a table and the
plots per experiment) and ``results.json`` (every :class:`ExperimentResult`, ``data``
included).

Rules for an experiment:

- Virtual time only: no wall-clock sleeps; the whole sweep must finish in minutes.
- ``ctx.quick``: a few points per sweep (the suite runs ``--quick`` in at most 30 s, all
  experiments together), the full run otherwise.
- Wrap each sweep's loop in ``ctx.sweep(items, "description")`` (a progress bar).
- Write plots only through ``ctx.save_figure(fig, "name.png")`` and list the returned
  file names in ``ExperimentResult.figures``.
- ``data`` must be JSON-serialisable (floats, ints, str, bool, None, lists, dicts);
  :func:`jsonable` converts numpy values.
- Say in ``method`` what ran: the real runtime and simulated cell on virtual time, or the
  pure core on a synthetic plant.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

# Registry: key -> "module:function", in report order. The slot "delay" belongs to the
# delay-compensation work (issue #16 item 2): tools/experiments/delay.py defines
# ``run(ctx) -> ExperimentResult``. A registered module that is absent from this checkout
# is reported as "not available" rather than failing the run.
EXPERIMENTS: dict[str, str] = {
    "single_camera_angle": "tools.experiments.geometry:single_camera_angle",
    "stereo_angle": "tools.experiments.geometry:stereo_angle",
    "gain": "tools.experiments.gain:gain_sweep",
    "open_loop": "tools.experiments.plant:open_loop",
    "feedforward": "tools.experiments.plant:feedforward",
    "weighting": "tools.experiments.plant:weighting",
    "jacobian_update": "tools.experiments.plant:jacobian_update",
    "delay": "tools.experiments.delay:run",
}

Scalar = float | int | str | bool | None


@dataclass
class ExperimentResult:
    """One experiment's outcome, as the report and results.json show it.

    ``agrees`` is True where our measurement reproduces the thesis's claim, False where it
    does not, None where the thesis makes no claim to compare (e.g. beyond-thesis work).
    ``columns``/``rows`` form the report's table (one row per sweep point, cells are
    scalars, units in the column names). ``figures`` are file names in ``ctx.out_dir``.
    """

    key: str
    title: str
    thesis_ref: str  # e.g. "§4.2.2, Fig. 4.9"
    thesis_claim: str  # what the thesis found, in one or two sentences
    measured_summary: str  # what we found, in one or two sentences, with numbers
    agrees: bool | None
    method: str  # what ran: "runtime + simulated cell, virtual time" or "core, synthetic plant"
    columns: list[str] = field(default_factory=list)
    rows: list[list[Any]] = field(default_factory=list)  # each cell a Scalar
    figures: list[str] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)
    notes: str = ""
    wall_s: float = 0.0  # set by the runner


@dataclass
class Context:
    """What an experiment gets: where to write, how big to run, and a progress bar.

    ``progress_factory(total, description)`` returns an object with ``advance()`` and
    ``close()``; the runner passes a rich progress bar, tests may pass a silent one.
    """

    out_dir: Path
    quick: bool = False
    seed: int = 0
    progress_factory: Callable[[int | None, str], Any] | None = None

    def sweep(self, items: Iterable[T], description: str) -> Iterator[T]:
        """Iterate ``items`` with a progress bar titled ``description``."""
        seq: Sequence[T] | None = items if isinstance(items, Sequence) else None
        total = len(seq) if seq is not None else None
        bar = None if self.progress_factory is None else self.progress_factory(total, description)
        try:
            for item in items:
                yield item
                if bar is not None:
                    bar.advance()
        finally:
            if bar is not None:
                bar.close()

    def save_figure(self, fig: Any, name: str) -> str:
        """Save a matplotlib figure as ``out_dir/name`` (PNG), close it; returns ``name``."""
        import matplotlib.pyplot as plt

        if not name.endswith(".png"):
            raise ValueError(f"figure {name!r}: plots are PNG files")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        fig.savefig(self.out_dir / name, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        return name


Experiment = Callable[[Context], ExperimentResult]


def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars/arrays turned into Python ones and NaN/inf into None
    (results.json is strict JSON)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy array or scalar
        return jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
