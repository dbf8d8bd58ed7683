"""A move on a noisier scene than the default ends ``succeeded``, on the taught pose.

Issue #11, item 3.1–3.2: two cameras 60° apart at 2.8 m with 0.2 px of dot noise. Before
arrival was decided from the calibrated noise, this move timed out (``MOVE_TIMEOUT``,
residual 0.08 px against a fixed 0.05 px bound) with the tool 0.13 mm / 0.34° off.
Virtual time; the simulator's truth gives the tool error.
"""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path

import pytest
import yaml

from tests.cell.runtime.simcell import RENDER_WORKERS
from tools.bench.noisy import SCENES, move, predicted_deg, prepare

SCENE = SCENES / "noisy_60deg_2p8m.yaml"


def _scene(tmp: Path) -> Path:
    """The scene; with its cameras rendered in this process where simcell.RENDER_WORKERS
    says no core is free for worker processes (the bench renders them side by side)."""
    if RENDER_WORKERS:
        return SCENE
    raw = yaml.safe_load(SCENE.read_text(encoding="utf-8"))
    raw["robot"] = {**raw.get("robot", {}), "render_workers": False}
    path = tmp / SCENE.name
    path.write_text(yaml.safe_dump(raw), encoding="utf-8")
    return path


@pytest.mark.slow
def test_a_move_on_a_noisy_scene_succeeds_on_the_taught_pose(tmp_path: Path) -> None:
    scene = _scene(tmp_path)
    db = tmp_path / "cell.db"
    prep = asyncio.run(prepare(scene, db))
    assert "error" not in prep, prep
    copy = tmp_path / "move.db"
    shutil.copy(db, copy)
    res = asyncio.run(move(scene, copy, prep["taught"]))
    assert res["state"] == "succeeded", res
    assert res["settle_s"] is not None and res["settle_s"] < 2.0 * res["settle_setting_s"]
    assert res["tool_mm"] < 1.0
    # The target is 0.2°; the noise predicts an RMS of about 0.17° here (one frame reads
    # the orientation to 1.25°, averaged over 150 taught and ~90 settle frames: cell bench
    # noisy prints the budget).
    assert predicted_deg(prep, res["settle_setting_s"]) < 0.2
    assert res["tool_deg"] < 0.25
