"""Ground truth reaches the API from whoever built the simulated world, never from the
controller: ``/sim/truth`` reads the provider the app factory was given."""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np

from api.app import RuntimeFactory, create_app
from api.auth import ApiToken
from api.server import ServerThread
from cell.config import CellConfig
from cell.runtime.coordinator import BuiltCell, CellRuntime, build_runtime
from tests.api.conftest import AUTH, TOKEN, cell_config, error_of


def _get_truth(config: CellConfig, factory: RuntimeFactory | None = None) -> httpx.Response:
    app = create_app(config, factory, token=ApiToken(TOKEN, "config"))
    with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=60.0) as client:
        return client.get("/sim/truth", headers=AUTH)


def test_the_runtime_holds_no_simulator_and_no_truth() -> None:
    assert not hasattr(CellRuntime, "truth")
    assert "sim" not in CellRuntime.__init__.__code__.co_varnames


def test_sim_truth_comes_from_the_built_world(tmp_path: Path) -> None:
    resp = _get_truth(cell_config(tmp_path))
    assert resp.status_code == 200
    body = resp.json()
    assert np.asarray(body["tool_pose"]).shape == (4, 4)
    assert len(body["joints_deg"]) == 6
    # the operator's stand-in: joints (deg) for every die and for the pad
    assert len(body["dice"]) >= 3 and set(body["places"]) == {"pad"}
    for item in [*body["dice"].values(), *body["places"].values()]:
        assert len(item["grasp_joints_deg"]) == 6
        assert all(abs(a) <= 200.0 for a in item["grasp_joints_deg"])
    assert body["places"]["pad"]["thickness_m"] == 0.005


def test_without_a_truth_provider_sim_truth_is_unavailable(tmp_path: Path) -> None:
    def no_truth(config: CellConfig) -> BuiltCell:
        # the world is still closed with the runtime; only its truth is not handed over
        return BuiltCell(build_runtime(config).runtime, None)

    resp = _get_truth(cell_config(tmp_path), no_truth)
    assert resp.status_code == 503
    assert error_of(resp)["code"] == "DRIVER_UNAVAILABLE"
