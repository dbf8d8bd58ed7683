"""``cell bench sim``: the simulated cell's render and physics rates (:func:`tools.sim.bench_sim`),
each frame's incremental render beside the full-frame render of the same scene."""

from __future__ import annotations

from typing import Any


def bench_sim() -> dict[str, Any]:
    """The figures of :func:`tools.sim.bench_sim`, plus per resolution the ratio of the
    incremental render (moving layer + marker patch) to the full-frame render, the
    baseline measured in the same run."""
    from tools.sim import bench_sim as figures_of_the_sim

    figures = figures_of_the_sim()
    for res in ("320x240", "640x480"):
        total, full = figures.get(f"total_ms_{res}"), figures.get(f"full_frame_ms_{res}")
        if total and full:
            figures[f"ratio_total_to_full_frame_{res}"] = total / full
            print(
                f"{res}: the incremental frame takes {total / full:.2f}× the full-frame "
                f"render ({total:.2f} ms against {full:.2f} ms)"
            )
    return figures
