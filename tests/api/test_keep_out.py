"""A jog into a keep-out box over HTTP: 422 KEEP_OUT, the box named, nothing moved."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tests.api.conftest import Server, error_of

BOX = {"name": "fixture", "lower_deg": [None, None, None, 4, None, None], "upper_deg": [None] * 6}


def test_a_jog_into_a_keep_out_box_is_refused_422(server_factory: Callable[..., Server]) -> None:
    srv = server_factory(safety={"keep_out": [BOX]})
    before = srv.get("/status").json()["joints_deg"]
    for body in ({"delta_deg": [0, 0, 0, 20, 0, 0]}, {"joints_deg": [0, 12, 30, 45, 48, 0]}):
        resp = srv.post("/jog", json=body)
        assert resp.status_code == 422, resp.text
        err = error_of(resp)
        assert err["code"] == "KEEP_OUT" and err["details"]["box"] == "fixture"
        assert "keep-out box 'fixture'" in err["message"]
    assert np.allclose(srv.get("/status").json()["joints_deg"], before, atol=1e-6)
    assert srv.get("/status").json()["state"] == "idle"
