"""``cell bench tasks``: the dice tower on virtual time, on the default scene and others.

The scenes: the default one, and each file under ``tools/bench/scenes/tower`` (dice at
other positions and yaws, cameras 30°, 60°, 75° and 90° apart, noise 0.1 to 0.3 px). For each,
a fresh cell is served on 127.0.0.1 and driven over REST as ``cell demo`` drives it
(:func:`tools.tower.build_tower`): calibrate, teach through the stand-in, one
``POST /jobs {"task": "dice_tower"}``. Printed per scene: success (the tower stands, by
the truth), each placement's error in mm (its centre against the centre of the die below,
or the pad's, from the truth), and the job's duration in cell time and in wall time.
Figures are printed, never asserted. ``CELL_BENCH_TOWER_SCENES`` (comma-separated paths,
``default`` for the built-in scene) overrides the list.
"""

from __future__ import annotations

import math
import os
import secrets
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from api.app import create_app
from api.auth import ApiToken
from api.server import ServerThread
from cell.config import parse_config
from cell.core.errors import CellError
from tools.tower import RestClient, build_tower

SCENES = Path(__file__).with_name("scenes") / "tower"


def scenes() -> list[tuple[str, Path | None]]:
    """(label, scene file or None for the default scene), in the order they run."""
    env = os.environ.get("CELL_BENCH_TOWER_SCENES")
    if env:
        picked = [s.strip() for s in env.split(",") if s.strip()]
        return [(s, None if s == "default" else Path(s)) for s in picked]
    return [("default", None)] + [(p.stem, p) for p in sorted(SCENES.glob("*.yaml"))]


def run_scene(scene: Path | None, workdir: Path, count: int = 3) -> dict[str, Any]:
    """Build the tower on one scene; its figures (``error`` names a failure)."""
    raw: dict[str, Any] = {}
    if scene is not None:
        raw = yaml.safe_load(scene.read_text(encoding="utf-8")) or {}
    raw["store"] = {"path": str(workdir / "cell.db")}
    raw["api"] = {"token_file": str(workdir / "api-token")}
    raw.setdefault("robot", {})["time"] = "virtual"
    raw["robot"].setdefault("render_workers", True)  # as cell demo: the same images, sooner
    config = parse_config(raw)
    token = secrets.token_urlsafe(24)
    t0 = time.perf_counter()
    with ServerThread(create_app(config, token=ApiToken(token, "generated"))) as server:
        api = RestClient(server.url, token)
        try:
            report = build_tower(api, count, say=lambda _: None)
        except CellError as exc:
            return {"success": False, "error": str(exc), "wall_s": time.perf_counter() - t0}
        finally:
            api.close()
    v = report.verdict
    job = report.run.job
    err = job.get("error") or {}
    return {
        "success": v.stands,
        "state": job["state"],
        "error": f"{err.get('code')}: {err.get('message')}" if err else None,
        "placements_mm": [p.offset_mm for p in v.placements],
        "height_mm": v.height_m * 1e3,
        "expected_mm": v.expected_m * 1e3,
        "job_cell_s": report.run.cell_s,
        "job_wall_s": report.run.wall_s,
        "wall_s": time.perf_counter() - t0,
    }


def bench_tasks(quick: bool = False) -> dict[str, Any]:
    """Print, per scene, success, placement errors (mm), job time (cell and wall).

    ``quick``: the default scene only (unless ``CELL_BENCH_TOWER_SCENES`` names others).
    """
    print(f"{'scene':<18} {'tower':<6} {'placements (mm, from the die below)':<38} job cell / wall")
    rows: dict[str, Any] = {}
    picked = scenes()
    if quick and not os.environ.get("CELL_BENCH_TOWER_SCENES"):
        picked = picked[:1]
    for label, path in picked:
        with tempfile.TemporaryDirectory(prefix="cell-bench-tasks-") as tmp:
            r = run_scene(path, Path(tmp))
        rows[label] = r
        placed = ", ".join(f"{x:.1f}" for x in r.get("placements_mm", [])) or "-"
        cell_s, wall_s = r.get("job_cell_s", math.nan), r.get("job_wall_s", math.nan)
        print(
            f"{label:<18} {'stands' if r['success'] else 'FAILS':<6} {placed:<38} "
            f"{cell_s:6.1f} s / {wall_s:5.1f} s"
        )
        if r.get("error"):
            print(f"{'':<18} {r.get('state', 'error')}: {r['error']}")
    ok = sum(bool(r["success"]) for r in rows.values())
    print(f"{ok} of {len(rows)} towers stand (virtual time; wall time on this machine)")
    return rows
