"""A scripted job: a Python script drives a running cell through ``tasks.client.Cell``.

Start a cell (the simulated one here), with the example sequences listed::

    printf 'tasks:\\n  dirs: [examples/sequences]\\n' > /tmp/cell.yaml
    cell serve --config /tmp/cell.yaml &
    python examples/scripted_job.py            # or: --url http://host:8000 --token ...

The token: ``--token``, else ``CELL_API_TOKEN``, else the file the server wrote at its first
start (``var/api-token``). The script calibrates when the cell is not calibrated, teaches a
pose by showing (jog there, teach, jog back), servos to it from 20 px above it (a via point,
thesis Fig. 4.15), runs the user's sequence ``show_and_return`` when the server has it,
following its progress on the event stream, and prints one line per result.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from tasks.client import Cell, CellApiError

SHOW_DELTA_DEG = [3.0, -2.0, 2.0, 4.0, 3.0, 3.0]  # where the pose is shown, from here (deg)
ABOVE_PX = 20.0  # the via point's height above the pose, in each camera's image (px)


def run(cell: Cell) -> dict[str, Any]:
    """The scripted job on ``cell``; returns what it printed, as data."""
    out: dict[str, Any] = {}
    if cell.status()["calibration_id"] is None:
        cal = cell.calibrate()
        print(f"calibrated: condition number {cal['result']['condition_number']:.1f}")
    cell.jog(delta_deg=SHOW_DELTA_DEG)
    taught = cell.teach("scripted_pose")
    cell.jog(delta_deg=[-x for x in SHOW_DELTA_DEG])
    # The via point: the taught pose's image moved up (-y) in every camera.
    above = list(taught["affine"])
    for c in range(len(taught["cameras"])):
        above[6 * c + 1] -= ABOVE_PX
    move = cell.move("scripted_pose", via=[{"affine": above, "share": 0.6}], duration_s=3.0)
    out["move_residual_px"] = move["result"]["residual_px"]
    print(f"move via {ABOVE_PX:g} px above: residual {out['move_residual_px']:.3f} px")

    if any(t["name"] == "show_and_return" for t in cell.tasks()):
        job = cell.run_job("show_and_return", {"goal": "scripted_pose"}, wait=False)
        steps = []
        # since=0: the recent events first (this job's first steps among them), then live
        for ev in cell.events(since=0, timeout_s=300.0):
            if ev.type != "job" or ev.data.get("job_id") != job["job_id"]:
                continue
            if "step" in ev.data:
                steps.append(ev.data["step"])
                print(f"  step {ev.data['index']}/{ev.data['of']}: {ev.data['step']}")
            if ev.data.get("state") in ("succeeded", "failed", "cancelled"):
                break
        rec = cell.wait(job)
        out["sequence_steps"] = steps
        out["sequence_residuals_px"] = [
            r["residual_px"] for r in rec["result"]["steps"] if "residual_px" in r
        ]
        print(f"show_and_return: {rec['state']}, residuals {out['sequence_residuals_px']} px")
    return out


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, run the job; exit 1 with the API's code when the cell refuses."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default=os.environ.get("CELL_URL", "http://127.0.0.1:8000"))
    ap.add_argument("--token", default=os.environ.get("CELL_API_TOKEN"))
    ap.add_argument("--token-file", default="var/api-token")
    args = ap.parse_args(argv)
    token = args.token or Path(args.token_file).read_text(encoding="utf-8").strip()
    try:
        with Cell(args.url, token) as cell:
            run(cell)
    except CellApiError as err:
        print(f"scripted job: {err.code}: {err.message}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
