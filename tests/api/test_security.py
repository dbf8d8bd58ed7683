"""The API's defences on the real server: failed authentication is rate-limited per client,
the token is checked before the body limit, the token never reaches a log, the default bind
is loopback, and the simulator's endpoints exist only on a wholly simulated cell."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
import yaml
from starlette.routing import BaseRoute

from api.app import create_app, public_paths
from api.auth import ApiToken, FailureLimiter
from cell.config import parse_config
from tests.api.conftest import AUTH, TOKEN, Server, error_of
from tests.api.test_auth import routes_of

WRONG = {"Authorization": "Bearer wrong-token-0123456789abcdef"}


# --- rate limit ---------------------------------------------------------------------------


def test_the_limiter_locks_out_after_max_failures_until_the_oldest_ages_out() -> None:
    now = [100.0]
    lim = FailureLimiter(3, 60.0, clock=lambda: now[0])
    for t in (100.0, 110.0, 120.0):
        now[0] = t
        assert lim.retry_after("a") == 0
        lim.failed("a")
    assert lim.retry_after("a") == 40  # the failure at 100 s ages out at 160 s
    assert lim.retry_after("b") == 0  # per client
    now[0] = 159.5
    assert lim.retry_after("a") == 1  # rounded up, never 0 while locked out
    now[0] = 160.0
    assert lim.retry_after("a") == 0  # two failures left in the window: one more try
    lim.failed("a")
    assert lim.retry_after("a") == 10  # locked again until the one at 110 s ages out
    now[0] = 1000.0
    assert lim.retry_after("a") == 0


def test_the_limiters_table_is_bounded() -> None:
    lim = FailureLimiter(1, 60.0, clock=lambda: 0.0, max_clients=3)
    for client in ("a", "b", "c", "d"):
        lim.failed(client)
    assert lim.retry_after("a") == 0  # the longest quiet client was dropped
    assert all(lim.retry_after(c) == 60 for c in ("b", "c", "d"))


@pytest.fixture(scope="module")
def limited(server_factory: Callable[..., Server]) -> Server:
    return server_factory(api={"auth_max_failures": 3, "auth_failure_window_s": 600})


def _from(address: str) -> httpx.Client:
    """A client whose connections come from ``address`` (any of 127.0.0.0/8)."""
    return httpx.Client(transport=httpx.HTTPTransport(local_address=address), timeout=30.0)


def test_wrong_tokens_are_rate_limited_per_client(limited: Server) -> None:
    with _from("127.0.0.3") as attacker, _from("127.0.0.4") as operator:
        for _ in range(3):
            assert attacker.get(limited.url + "/status", headers=WRONG).status_code == 401
        # Locked out: each further wrong token gets 429, with when to try again.
        for headers in (WRONG, {"Authorization": f"Bearer {TOKEN}x"}):
            resp = attacker.get(limited.url + "/status", headers=headers)
            assert resp.status_code == 429, resp.text
            err = error_of(resp)
            assert err["code"] == "RATE_LIMITED"
            wait = int(resp.headers["retry-after"])
            assert 0 < wait <= 600 and err["details"]["retry_after_s"] == wait
            assert err["details"]["max_failures"] == 3
        # No credentials (or a header that is not a bearer token) is still a plain 401.
        for headers in ({}, {"Authorization": TOKEN}, {"Authorization": "Bearer"}):
            resp = attacker.get(limited.url + "/status", headers=headers)
            assert resp.status_code == 401, resp.text
            assert error_of(resp)["code"] == "UNAUTHORIZED"
        # The right token is served to the locked-out client.
        assert attacker.get(limited.url + "/status", headers=AUTH).status_code == 200
        # The probe still answers the locked-out client; another client is not affected.
        assert attacker.get(limited.url + "/health").status_code == 200
        assert operator.get(limited.url + "/status", headers=AUTH).status_code == 200
        assert operator.get(limited.url + "/status", headers=WRONG).status_code == 401
    assert limited.thread.app.state.auth_limiter.refused == 2


def test_requests_without_credentials_do_not_count_toward_the_lockout(limited: Server) -> None:
    """A missing or malformed header guesses nothing: a fuzzer or a client that forgot its
    token gets 401 every time, and never locks out its address."""
    with _from("127.0.0.5") as client:
        for headers in ({}, {"Authorization": "Basic dXNlcjpwYXNz"}, {"Authorization": "Bearer"}):
            for _ in range(10):
                resp = client.post(limited.url + "/stop", headers=headers)
                assert resp.status_code == 401, resp.text
        # Three wrong tokens are still allowed before the lockout: nothing was counted.
        for _ in range(3):
            assert client.get(limited.url + "/status", headers=WRONG).status_code == 401
        assert client.get(limited.url + "/status", headers=WRONG).status_code == 429
    assert limited.get("/status").json()["state"] == "idle"  # none of the stops was served


def test_a_locked_out_client_with_the_right_token_can_stop_the_cell(limited: Server) -> None:
    """The stop is always reachable: 20 wrong tokens from one client, then /stop with the
    right token from that same client is served and halts the cell."""
    with _from("127.0.0.6") as client:
        codes = [client.get(limited.url + "/status", headers=WRONG).status_code for _ in range(20)]
        assert codes == [401] * 3 + [429] * 17
        resp = client.post(limited.url + "/stop", headers=AUTH, json={"reason": "locked out"})
        assert resp.status_code == 200, resp.text
        assert resp.json()["halted"] and resp.json()["state"] == "halted"
        status = client.get(limited.url + "/status", headers=AUTH).json()
        assert status["state"] == "halted" and status["halt_reason"] == "locked out"
        # A wrong token from it is still refused, with Retry-After.
        resp = client.post(limited.url + "/reset", headers=WRONG)
        assert resp.status_code == 429 and int(resp.headers["retry-after"]) > 0
        assert client.post(limited.url + "/reset", headers=AUTH).status_code == 200
    assert limited.get("/status").json()["state"] == "idle"


def test_429_is_documented_on_every_protected_operation(limited: Server) -> None:
    doc = limited.client.get("/openapi.json").json()
    public = public_paths(limited.thread.app)
    operations = [
        (path, method, op)
        for path, item in doc["paths"].items()
        for method, op in item.items()
        if path not in public
    ]
    assert len(operations) >= 19
    for path, method, op in operations:
        assert op.get("security"), (method, path)
        resp = op["responses"]["429"]
        assert "RATE_LIMITED" in resp["description"], (method, path)
        assert "Retry-After" in resp["headers"], (method, path)
        assert resp["content"]["application/json"]["schema"] == {
            "$ref": "#/components/schemas/ErrorBody"
        }
        assert "401" in op["responses"], (method, path)


# --- authentication before the body limit -------------------------------------------------


@pytest.fixture(scope="module")
def small(server_factory: Callable[..., Server]) -> Server:
    return server_factory(api={"max_body_bytes": 2048, "auth_max_failures": 1000})


def test_an_anonymous_oversized_body_gets_401_not_413(small: Server) -> None:
    big = b'{"name": "' + b"x" * 100_000 + b'"}'

    def chunks() -> Iterator[bytes]:
        for i in range(0, len(big), 4096):
            yield big[i : i + 4096]

    json_type = {"Content-Type": "application/json"}
    for headers in ({}, WRONG):
        for content in (big, chunks()):
            resp = small.client.post("/teach", content=content, headers={**headers, **json_type})
            assert resp.status_code == 401, resp.text
            assert error_of(resp)["code"] == "UNAUTHORIZED"
    resp = small.client.post("/teach", content=big, headers={**AUTH, **json_type})
    assert resp.status_code == 413
    err = error_of(resp)
    assert err["code"] == "PAYLOAD_TOO_LARGE" and err["details"] == {"max_body_bytes": 2048}
    assert small.get("/targets").json() == {"targets": []}


@pytest.mark.parametrize("path", ["/jog", "/move", "/jobs", "/teach", "/grip", "/stop"])
def test_every_body_route_refuses_an_oversized_body_with_413(small: Server, path: str) -> None:
    body = b'{"x": "' + b"y" * 3000 + b'"}'
    resp = small.client.post(
        path, content=body, headers={**AUTH, "Content-Type": "application/json"}
    )
    assert resp.status_code == 413, resp.text
    assert error_of(resp)["code"] == "PAYLOAD_TOO_LARGE"
    status = small.get("/status").json()
    assert status["state"] == "idle" and not status["halted"]  # /stop's body was refused


# --- simulator endpoints --------------------------------------------------------------------


# A simulated camera watching the real robot (as in tests/drivers/abb/test_e2e.py).
_SIM_CAMERA = {"name": "left", "source": "sim", "position": (3.2, -0.96, 1.3)}


def _paths(routes: list[BaseRoute]) -> set[str]:
    return {str(getattr(r, "path", "")) for r in routes_of(routes)}


@pytest.mark.parametrize(
    "cell",
    [
        {"robot": {"driver": "abb"}, "cameras": [_SIM_CAMERA]},
        {"robot": {"driver": "abb-egm", "host": "127.0.0.1"}, "cameras": [_SIM_CAMERA]},
        {"cameras": [{"name": "left", "source": "replay", "path": "rec"}]},
        {"cameras": [{"name": "left", "source": "opencv", "device": 0}]},
    ],
    ids=["abb", "abb-egm", "replay", "opencv"],
)
def test_sim_endpoints_are_absent_with_real_drivers(
    tmp_path: Path, cell: dict[str, object]
) -> None:
    raw = {"store": {"path": str(tmp_path / "cell.db")}, "api": {"token": TOKEN}, **cell}
    app = create_app(parse_config(raw), token=ApiToken(TOKEN, "config"))
    paths = _paths(app.routes)
    assert "/status" in paths
    assert not {p for p in paths if p.startswith("/sim")}
    assert not [p for p in app.openapi()["paths"] if p.startswith("/sim")]


def test_sim_endpoints_are_served_on_the_simulated_cell(tmp_path: Path) -> None:
    raw = {"store": {"path": str(tmp_path / "cell.db")}}
    app = create_app(parse_config(raw), token=ApiToken(TOKEN, "config"))
    assert "/sim/truth" in _paths(app.routes)


# --- `cell serve`: the token never reaches a log, loopback by default ----------------------


def test_cell_serve_logs_where_the_token_is_never_the_token(tmp_path: Path) -> None:
    token_file = tmp_path / "secret" / "api-token"
    config = tmp_path / "cell.yaml"
    # No api.host: the default bind.
    config.write_text(
        yaml.safe_dump(
            {
                "api": {"port": 0, "token_file": str(token_file), "auth_max_failures": 3},
                "store": {"path": str(tmp_path / "cell.db")},
            }
        )
    )
    env = {k: v for k, v in os.environ.items() if k != "CELL_API_TOKEN"}
    env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "serve", "--config", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None
        first = ""
        for _ in range(50):
            first = proc.stdout.readline()
            if "listening on" in first or not first:
                break
        match = re.search(r"listening on (http://([^:/]+):\d+)", first)
        assert match, first
        url, host = match.groups()
        assert host == "127.0.0.1", "the default bind is loopback"
        end = time.monotonic() + 120
        while True:
            try:
                if httpx.get(url + "/health", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < end, "cell serve did not start"
            time.sleep(0.1)
        token = token_file.read_text().strip()
        auth = {"Authorization": f"Bearer {token}"}
        # Requests that succeed, fail, and fail with the token in the wrong place.
        assert httpx.get(url + "/status", headers=auth).status_code == 200
        assert httpx.post(url + "/jog", json={"x": token}, headers=auth).status_code == 422
        assert httpx.get(url + "/status", headers={"Authorization": token}).status_code == 401
        assert httpx.get(url + "/status", params={"token": token}).status_code == 401
        for _ in range(3):
            assert httpx.get(url + "/status", headers=WRONG).status_code == 401
        assert httpx.get(url + "/status", headers=WRONG).status_code == 429  # locked out
        assert httpx.get(url + "/status", headers=auth).status_code == 200  # yet served
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate(timeout=30)
    logs = first + out + err
    assert token not in logs, "the token reached the logs"
    assert f"generated an API token into {token_file} (mode 0600)" in err
    assert "127.0.0.1 failed authentication 3 times within 60 s: locked out" in err


# --- secrets never shown -------------------------------------------------------------------


def test_status_never_shows_the_token(limited: Server) -> None:
    """A secret that reaches a message /status shows (here the halt reason, which an
    operator typed) is masked there."""
    resp = limited.post("/stop", json={"reason": f"pasted {TOKEN} by mistake"})
    assert resp.status_code == 200, resp.text
    try:
        text = limited.get("/status").text
        assert TOKEN not in text
        assert (
            limited.get("/status").json()["halt_reason"] == "pasted <secret, not shown> by mistake"
        )
    finally:
        assert limited.post("/reset").status_code == 200
