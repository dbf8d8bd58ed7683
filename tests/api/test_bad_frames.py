"""Images of the wrong shape, dtype or size from a camera: refused before the tracker with a
clear reason, counted in /status, and the camera goes on; the robot does not move.

The camera is the simulated one with a fault injected in its output: every third frame is
replaced by one of the bad images a broken driver or a misconfigured device could hand
over (a grey or BGRA image, floats, another resolution, a few pixels, nothing)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from api.app import create_app
from api.auth import ApiToken
from api.server import ServerThread
from cell.config import CellConfig
from cell.core.types import Frame
from cell.runtime.build import build_cell
from cell.runtime.coordinator import BuiltCell, CellRuntime
from cell.runtime.pipeline import MeasurementStore, TrackerStage
from cell.runtime.store import Store
from cell.runtime.tracking import build_detector
from drivers.base import Camera
from tests.api.conftest import TOKEN, Server, cell_config, error_of
from tests.cell.vision import synth

W, H = 640, 480
BAD: dict[str, Any] = {
    "grey": np.zeros((H, W), np.uint8),
    "bgra": np.zeros((H, W, 4), np.uint8),
    "float": np.zeros((H, W, 3), np.float32),
    "uint16": np.zeros((H, W, 3), np.uint16),
    "nan": np.full((H, W, 3), np.nan),
    "other size": np.zeros((240, 320, 3), np.uint8),
    "tiny": np.zeros((4, 4, 3), np.uint8),
    "empty": np.zeros((0, 0, 3), np.uint8),
    "none": None,
}
REASON = {
    "grey": "H×W×3",
    "bgra": "H×W×3",
    "float": "dtype float32",
    "uint16": "dtype uint16",
    "nan": "NaN",
    "other size": "320×240 px, the camera's resolution is 640×480",
    "tiny": "too small",
    "empty": "empty",
    "none": "None",
}


@pytest.mark.parametrize("kind", list(BAD))
def test_a_bad_frame_is_refused_with_its_reason_and_the_stage_goes_on(kind: str) -> None:
    config = cell_config(Path("/nonexistent"))
    store = MeasurementStore(["left"])
    stage = TrackerStage(
        "left",
        build_detector(config, "left", camera_rate_hz=30.0),
        store,
        now=lambda: 0.0,
        resolution=(W, H),
    )
    good, _ = synth.marker_image(shape=(H, W))
    assert stage.process(Frame("left", 0, 0.0, good)).raw is not None
    m = stage.process(Frame("left", 1, 0.1, BAD[kind]))
    assert m.raw is None and m.points is None  # measured as "not found"
    assert stage.bad_frames == 1 and stage.errors == 0
    assert REASON[kind] in (stage.last_bad_frame or ""), stage.last_bad_frame
    assert stage.process(Frame("left", 2, 0.2, good)).raw is not None
    assert stage.processed == 3


class CorruptingCamera(Camera):
    """The simulated camera with every ``every``-th frame replaced by a bad image."""

    def __init__(self, inner: Camera, every: int = 3) -> None:
        self.inner = inner
        self.every = every
        self.name = inner.name
        self.rate_hz = inner.rate_hz
        self.resolution = inner.resolution
        self._bad = itertools.cycle(BAD.values())

    def capture(self) -> Frame:
        frame = self.inner.capture()
        if frame.seq % self.every == self.every - 1:
            return dataclasses.replace(frame, image=next(self._bad))
        return frame

    def close(self) -> None:
        self.inner.close()


def _corrupting_left_camera(config: CellConfig) -> BuiltCell:
    """``build_runtime`` with the left camera's output corrupted."""
    parts = build_cell(config)
    cameras = dict(parts.cameras)
    cameras["left"] = CorruptingCamera(cameras["left"])
    runtime = CellRuntime(
        config,
        robot=parts.robot,
        cameras=cameras,
        clock=parts.clock,
        store=Store(config.store.path),
        detectors=parts.detectors,
        release=None if parts.sim is None else parts.sim.close,
    )
    return BuiltCell(runtime, parts.sim)


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    config = cell_config(tmp_path_factory.mktemp("bad-frames"))
    app = create_app(config, _corrupting_left_camera, token=ApiToken(TOKEN, "config"))
    thread = ServerThread(app).start()
    server = Server(thread, httpx.Client(base_url=thread.url, timeout=120.0), config)
    yield server
    server.client.close()
    thread.stop()


def test_bad_frames_are_counted_in_status_and_nothing_moves(srv: Server) -> None:
    before = srv.get("/status").json()
    # 0.6 s of cell time: 18 frames per camera, 6 of the left camera's bad.
    job = srv.post("/jobs", json={"steps": [{"step": "wait", "seconds": 0.6}]}).json()
    assert srv.wait_job(job["job_id"])["state"] == "succeeded"
    status = srv.get("/status").json()
    left, right = status["cameras"]["left"], status["cameras"]["right"]
    assert left["bad_frames"] >= 5, left
    assert left["bad_frame"] and left["tracker_errors"] == 0
    assert any(reason in left["bad_frame"] for reason in REASON.values()), left["bad_frame"]
    assert left["frames"] >= 3 * left["bad_frames"] - 3  # the good frames were tracked
    assert left["marker_visible"] or left["age_ms"] is not None
    assert (right["bad_frames"], right["bad_frame"]) == (0, None)
    assert status["state"] == "idle" and not status["faults"]
    assert all(
        math.isclose(a, b, abs_tol=1e-6)
        for a, b in zip(before["joints_deg"], status["joints_deg"], strict=True)
    )
    # The API still refuses bad requests as before: the camera's faults are not the client's.
    assert error_of(srv.post("/jog", json={"delta_deg": [1]}))["code"] == "VALIDATION_ERROR"
