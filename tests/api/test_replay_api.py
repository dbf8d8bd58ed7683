"""A replayed cell behind the real server: it measures, it refuses motion with a code, and
the end of its recording is a camera fault that /status shows."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from cell.config import parse_config
from tests.api.conftest import Server, cell_config, error_of, start_server
from tools.cameras import record

pytestmark = pytest.mark.serial  # recordings replayed on the wall clock

FRAMES = 15  # 0.5 s at 30 Hz


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("replay")
    record(parse_config({}), tmp / "rec", seconds=FRAMES / 30)
    base = cell_config(tmp)
    cams = [
        {"name": n, "source": "replay", "path": str(tmp / "rec"), "time": "wall"}
        for n in ("left", "right")
    ]
    config = parse_config(
        {
            **base.model_dump(include={"store", "api"}),
            "cameras": cams,
            "control": {"realtime_priority": False},
        }
    )
    server = start_server(config)
    yield server
    server.client.close()
    server.thread.stop()


@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("/calibrate", None),
        ("/jog", {"delta_deg": [1.0, 0, 0, 0, 0, 0]}),
        ("/grip", {"closed": True}),
    ],
)
def test_a_replayed_cell_refuses_motion_with_a_clear_code(
    srv: Server, path: str, body: object
) -> None:
    resp = srv.post(path, json=body)
    assert resp.status_code == 409
    err = error_of(resp)
    assert err["code"] == "INVALID_STATE"
    assert err["details"] == {"reason": "MEASUREMENT_ONLY"}
    assert "measurement only" in err["message"]


def test_a_replayed_cell_tracks_and_its_ending_recording_is_a_camera_fault(srv: Server) -> None:
    def settled(st: dict[str, object]) -> bool:
        # both recordings ended, and each one's last frame has left the tracker (the end
        # of one camera is reported while the other's last frame may still be in flight)
        cams = st["cameras"]
        assert isinstance(cams, dict)
        return bool(st["faults"]) and all(
            c["frames"] + c["dropped_frames"] == FRAMES and c["fault"] for c in cams.values()
        )

    deadline = time.monotonic() + 10.0
    status = srv.get("/status").json()
    while not settled(status) and time.monotonic() < deadline:
        time.sleep(0.1)
        status = srv.get("/status").json()
    for name in ("left", "right"):
        cam = status["cameras"][name]
        # every recorded frame was tracked or, on a busy machine, dropped (and counted)
        assert cam["frames"] + cam["dropped_frames"] == FRAMES
        assert cam["frames"] > 0 and cam["marker_visible"]
    assert status["faults"][0]["code"] == "DRIVER_UNAVAILABLE"
    assert "ended after 15 frames" in status["faults"][0]["message"]
    assert any(status["cameras"][n]["fault"] for n in ("left", "right"))
