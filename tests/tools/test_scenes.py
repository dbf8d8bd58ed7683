"""``cell scenes generate``: draws inside issue 24's envelope that reach each of its edges."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from cell.config import load_config
from drivers.sim.config import load_scene, parse_scene, work_point
from tools.scenes import ENVELOPE, generate, marker_width_px
from tools.scenes_seeds import HOLDOUT_SEEDS, TUNE_SEEDS

SEEDS = range(200)
TOL = 1e-3  # the output's rounding (4 decimals of m, 3 of degrees) and a margin


def _measures(scene: dict[str, Any]) -> dict[str, Any]:
    """What the envelope bounds, measured on the loaded scene (not read off the dict)."""
    tmp = yaml.safe_load(yaml.safe_dump(scene))  # through YAML, as a file would go
    sc = parse_scene(tmp)
    wp = np.array(work_point())
    dist, elev, az, width = [], [], [], []
    for cam in sc.cameras:
        d = np.array(cam.eye()) - wp
        dist.append(float(np.linalg.norm(d)))
        elev.append(math.degrees(math.asin(d[2] / np.linalg.norm(d))))
        az.append(math.degrees(math.atan2(d[1], d[0])))
        width.append(marker_width_px(cam.eye(), cam.focal_length_px()))
    dice = [o for o in sc.objects if o.kind == "dice"]
    return {
        "spread": abs(az[1] - az[0]),
        "dist": dist,
        "elev": elev,
        "width": width,
        "res": [tuple(c.resolution) for c in sc.cameras],
        "rates": [c.rate_hz for c in sc.cameras],
        "noise": [c.noise_px for c in sc.cameras],
        "dice_xy": [o.position[:2] for o in dice],
        "colours": [o["color"] for o in tmp["objects"] if o["kind"] == "dice"],
        "pad": [(p.position[0], p.position[1], p.yaw_deg) for p in sc.places],
        "loop": tmp["control"]["rate_hz"],
    }


@pytest.fixture(scope="module")
def draws() -> list[dict[str, Any]]:
    return [_measures(generate(s)) for s in SEEDS]


def _within(v: float, key: str) -> bool:
    lo, hi = ENVELOPE[key]
    return lo - TOL <= v <= hi + TOL


def test_every_draw_lies_inside_the_envelope(draws: list[dict[str, Any]]) -> None:
    for m in draws:
        assert _within(m["spread"], "spread_deg")
        assert all(_within(d, "distance_m") for d in m["dist"])
        assert all(_within(e, "elevation_deg") for e in m["elev"])
        assert all(30.0 - 0.05 <= w <= 45.0 + 0.05 for w in m["width"])
        assert m["res"] == [(640, 480), (640, 480)]
        assert all(r in (25.0, 30.0) for r in m["rates"])
        assert all(_within(n, "noise_px") for n in m["noise"])
        assert 40 <= m["loop"] <= 50
        xy = m["dice_xy"]
        assert len(xy) == 3 and len(set(m["colours"])) == 3
        for i, p in enumerate(xy):
            assert _within(p[0], "x_m") and _within(p[1], "y_m")
            assert all(math.dist(p, q) >= 0.16 - TOL for q in xy[i + 1 :])
        ((px, py, yaw),) = m["pad"]
        assert _within(px, "x_m") and _within(py, "y_m") and _within(yaw, "pad_yaw_deg")


def _reaches(values: list[float], edge: float, tol: float) -> bool:
    return any(abs(v - edge) <= tol for v in values)


def test_draws_reach_every_edge_of_the_envelope(draws: list[dict[str, Any]]) -> None:
    spreads = [m["spread"] for m in draws]
    dists = [d for m in draws for d in m["dist"]]
    elevs = [e for m in draws for e in m["elev"]]
    widths = [w for m in draws for w in m["width"]]
    yaws = [m["pad"][0][2] for m in draws]
    assert _reaches(spreads, 40.0, 0.01) and _reaches(spreads, 90.0, 0.01)
    assert _reaches(dists, 2.5, 0.001) and _reaches(dists, 3.3, 0.001)
    assert _reaches(elevs, 2.0, 0.01) and _reaches(elevs, 22.0, 0.01)
    assert _reaches(widths, 30.0, 0.05) and _reaches(widths, 45.0, 0.05)
    assert _reaches(yaws, -20.0, 0.01) and _reaches(yaws, 20.0, 0.01)
    colours = {c for m in draws for c in m["colours"]}
    assert {"red", "blue", "orange"} <= colours
    # and not only once: each edge in a fair share of the draws (p = 0.15 per edge)
    assert sum(abs(s - 40.0) <= 0.01 for s in spreads) >= 10
    assert sum(abs(e - 2.0) <= 0.01 for e in elevs) >= 20
    assert sum("red" in m["colours"] for m in draws) >= 50


def test_a_seed_gives_the_same_scene_and_seeds_differ() -> None:
    assert generate(7) == generate(7)
    assert generate(7) != generate(8)
    assert not set(TUNE_SEEDS) & set(HOLDOUT_SEEDS)


def test_the_cli_writes_a_config_the_cell_loads(tmp_path: Path) -> None:
    out = tmp_path / "cell.yaml"
    run = subprocess.run(
        [sys.executable, "-m", "tools.cli", "scenes", "generate", "--seed", "5", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    cfg = load_config(out)
    assert [c.name for c in cfg.cameras] == ["c1", "c2"]
    assert 40.0 <= cfg.control.rate_hz <= 50.0
    scene = load_scene(out)
    assert len([o for o in scene.objects if o.kind == "dice"]) == 3
    assert len(scene.places) == 1
