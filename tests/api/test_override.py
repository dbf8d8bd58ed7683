"""PUT /override and /status's override_percent on the real server, over HTTP."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from tests.api.conftest import AUTH, Server, error_of


@pytest.fixture(scope="module")
def srv(server_factory: Callable[..., Server]) -> Server:
    return server_factory(control={"override_percent": 60})


def _put(srv: Server, body: Any, **kw: Any) -> Any:
    return srv.client.put("/override", json=body, **{"headers": AUTH, **kw})


def test_the_override_starts_at_the_configured_percentage(srv: Server) -> None:
    assert srv.get("/status").json()["override_percent"] == 60


def test_put_override_sets_it_and_status_reports_it(srv: Server) -> None:
    resp = _put(srv, {"percent": 30})
    assert resp.status_code == 200, resp.text
    assert resp.json() == {"percent": 30}
    assert srv.get("/status").json()["override_percent"] == 30
    assert _put(srv, {"percent": 100}).json() == {"percent": 100}
    assert srv.get("/status").json()["override_percent"] == 100


@pytest.mark.parametrize(
    "body", [{"percent": 0}, {"percent": 101}, {"percent": 30.5}, {"percent": "30"}, {}, [30]]
)
def test_put_override_refuses_anything_but_a_whole_1_to_100(srv: Server, body: Any) -> None:
    _put(srv, {"percent": 45})
    resp = _put(srv, body)
    assert resp.status_code == 422
    err = error_of(resp)
    assert err["code"] == "VALIDATION_ERROR"
    assert srv.get("/status").json()["override_percent"] == 45  # unchanged


def test_put_override_needs_the_token(srv: Server) -> None:
    _put(srv, {"percent": 45})
    resp = srv.client.put("/override", json={"percent": 10})
    assert resp.status_code == 401
    assert error_of(resp)["code"] == "UNAUTHORIZED"
    assert srv.get("/status").json()["override_percent"] == 45
