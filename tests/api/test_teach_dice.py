"""Teach-by-showing at a die over REST: ``POST /teach {"name", "object": "dice"}`` stores
the marker's image and that die's, and ``/move`` to such a target is refused."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from tests.api.conftest import Server, error_of
from tests.tasks.towercell import copy_store


@pytest.fixture(scope="module")
def srv(
    server_factory: Callable[..., Server],
    calibrated_db: Path,
    tmp_path_factory: pytest.TempPathFactory,
) -> Server:
    tmp = tmp_path_factory.mktemp("teach-dice")
    copy_store(calibrated_db, tmp / "cell.db")
    # a short teach and settle: what is stored is under test, not the pose's precision
    return server_factory(tmp, calibration={"teach_frames": 20}, control={"settle_s": 1.0})


def test_teach_at_a_die_stores_its_image_and_move_to_it_is_refused(srv: Server) -> None:
    truth = srv.get("/sim/truth").json()
    q = truth["dice"]["dice1"]["grasp_joints_deg"]
    assert srv.post("/jog", {"joints_deg": q}).status_code == 200
    resp = srv.post("/teach", {"name": "grasp", "object": "dice"})
    assert resp.status_code == 200, resp.text
    obj = resp.json()["object"]
    assert obj["kind"] == "dice" and obj["color"] == "green"  # dice1 is the green die
    assert set(obj["views"]) == {"left", "right"}
    for view in obj["views"].values():
        assert len(view["center"]) == 2 and len(view["corners"]) == 4
        assert view["edge"][1] > 5.0  # a vertical edge runs down the image
    assert srv.get("/targets/grasp").json()["object"] == obj

    moved = srv.post("/move", {"target": "grasp"})
    assert moved.status_code == 422
    err = error_of(moved)
    assert err["code"] == "TARGET_NEEDS_OBJECT"
    assert "taught at a dice" in err["message"]

    # a plain target stays a pose the cell moves to
    assert srv.post("/teach", {"name": "here"}).json()["object"] is None
    job = srv.post("/move", {"target": "here", "duration_s": 0.5})
    assert job.status_code == 202, job.text
    assert srv.wait_job(job.json()["job_id"])["state"] == "succeeded"


def test_teach_with_an_unknown_object_is_refused(srv: Server) -> None:
    resp = srv.post("/teach", {"name": "x", "object": "box"})
    assert resp.status_code == 422
    assert error_of(resp)["code"] == "VALIDATION_ERROR"
