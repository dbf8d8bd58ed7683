"""The dice tower on other scenes than the default (``cell bench tasks``'s), each with its own
calibration, on virtual time. Apart from test_tower.py so that ``make test``'s processes,
which take a test file each, can run this long test beside that file's."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from cell.runtime.coordinator import CellRuntime
from tests.tasks.test_tower import _assert_tower, _job
from tests.tasks.towercell import run, teach_two_poses, world

# Scenes of `cell bench tasks` (tools/bench/scenes/tower): dice at other positions and
# yaws, cameras 30-90° apart, noise 0.1-0.3 px. One runs in the suite, the cameras closest
# (a, 30°), with its own calibration; `cell bench tasks` builds the tower on all of them.
# b (60°) and c (90°) are left out to keep the suite short (each about 2 minutes here).
BENCH_SCENES = Path(__file__).parents[2] / "tools" / "bench" / "scenes" / "tower"
SUITE_SCENES = ["a_30deg_0p2px"]


def _scene(name: str) -> dict[str, Any]:
    raw: dict[str, Any] = yaml.safe_load((BENCH_SCENES / f"{name}.yaml").read_text("utf-8"))
    return {"cameras": raw["cameras"], "world": {"objects": raw["objects"]}}


@pytest.mark.slow
@pytest.mark.parametrize("name", SUITE_SCENES)
def test_tower_stands_on_another_scene(name: str, tmp_path: Path) -> None:
    scene = _scene(name)
    db = tmp_path / "cell.db"

    async def go(rt: CellRuntime) -> dict[str, Any]:
        rec = await rt.wait_job(rt.start_calibration().id)
        assert rec.state == "succeeded", rec.error
        truth = world(rt).truth()
        taught = sorted(n for n, d in truth["dice"].items() if d["grasp_joints_deg"])[0]
        await teach_two_poses(rt, taught)
        # two dice: the first goes onto the taught place, the second onto a die found
        # in the images; `cell bench tasks` stacks three
        job = await _job(rt, "dice_tower", {"count": 2})
        return {"job": job, "truth": world(rt).truth()}

    _assert_tower(run(go, db, scene), 2)
