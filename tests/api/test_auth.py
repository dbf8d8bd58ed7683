"""Bearer-token auth on the real server, and where the token comes from."""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Callable, Iterable
from pathlib import Path

import httpx
import pytest
from fastapi.routing import APIRoute
from starlette.routing import BaseRoute

from api.app import create_app, public_paths
from api.auth import ApiToken, check_token, describe_token, resolve_token
from api.routes import ProtectedRoute
from cell.config import ApiConfig, load_config
from cell.core.errors import ConfigError
from tests.api.conftest import AUTH, TOKEN, Server, cell_config, error_of

# DESIGN.md's contract table (plus POST /grip, GET /tasks and POST /recover): every row must
# be served.
CONTRACT = {
    ("GET", "/health"),
    ("GET", "/status"),
    ("POST", "/calibrate"),
    ("GET", "/calibration"),
    ("POST", "/jog"),
    ("POST", "/teach"),
    ("GET", "/targets"),
    ("GET", "/targets/{name}"),
    ("DELETE", "/targets/{name}"),
    ("POST", "/move"),
    ("POST", "/jobs"),
    ("GET", "/jobs"),
    ("GET", "/jobs/{job_id}"),
    ("POST", "/jobs/{job_id}/cancel"),
    ("POST", "/stop"),
    ("PUT", "/override"),
    ("POST", "/reset"),
    ("POST", "/recover"),
    ("GET", "/events"),
    ("GET", "/sim/truth"),
    ("POST", "/grip"),
    ("GET", "/tasks"),
}


# The refusal tests fail hundreds of times from one address: no lockout for them here.
NO_LOCKOUT = {"auth_max_failures": 100_000}


@pytest.fixture(scope="module")
def srv(server_factory: Callable[..., Server]) -> Server:
    return server_factory(api=NO_LOCKOUT)


def routes_of(routes: Iterable[BaseRoute]) -> list[BaseRoute]:
    """Every route the app serves, those of included routers too (FastAPI keeps an included
    router as one entry that holds the router it was given)."""
    out: list[BaseRoute] = []
    for route in routes:
        inner = getattr(route, "original_router", None)
        out.extend(routes_of(inner.routes) if inner is not None else [route])
    return out


def _served(srv: Server) -> list[tuple[str, str]]:
    """Every (method, path) the app routes, documented or not, HEAD and OPTIONS aside."""
    out = []
    for route in routes_of(srv.thread.app.routes):
        for method in sorted(getattr(route, "methods", None) or ()):
            if method not in ("HEAD", "OPTIONS"):
                out.append((method, str(getattr(route, "path", ""))))
    return sorted(out)


def _operations(srv: Server) -> dict[tuple[str, str], dict[str, object]]:
    doc = srv.client.get("/openapi.json").json()
    return {
        (method.upper(), path): op
        for path, item in doc["paths"].items()
        for method, op in item.items()
    }


def test_openapi_serves_every_row_of_the_contract(srv: Server) -> None:
    assert set(_operations(srv)) == CONTRACT


def test_every_route_but_health_is_protected_in_the_openapi_document(srv: Server) -> None:
    ops = _operations(srv)
    unprotected = {key for key, op in ops.items() if not op.get("security")}
    assert unprotected == {("GET", "/health")}


@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"Authorization": "Bearer wrong-token-0123456789abcdef"},
        {"Authorization": f"Bearer {TOKEN}x"},
        {"Authorization": f"Basic {TOKEN}"},
        {"Authorization": "Bearer"},
        {"Authorization": TOKEN},
    ],
    ids=["missing", "wrong", "longer", "basic", "empty", "no-scheme"],
)
def test_every_protected_route_refuses_a_missing_or_wrong_token(
    srv: Server, headers: dict[str, str]
) -> None:
    # The app's own routes, not a list kept here: a route added without auth fails this.
    served = _served(srv)
    assert set(_operations(srv)) <= set(served)
    for method, path in served:
        if path in public_paths(srv.thread.app):
            continue
        url = path.replace("{name}", "some_target").replace("{job_id}", "0123456789ab")
        # A well-formed body too: auth is checked before the body is even parsed.
        body = {"delta_deg": [1, 0, 0, 0, 0, 0]} if path == "/jog" else {}
        resp = srv.client.request(method, url, headers=headers, json=body)
        assert resp.status_code == 401, (method, path, resp.text)
        assert error_of(resp)["code"] == "UNAUTHORIZED"
        assert resp.headers["www-authenticate"].startswith("Bearer")
    # None of the refused requests did anything.
    assert srv.get("/jobs").json() == {"jobs": []}
    status = srv.get("/status").json()
    assert status["state"] == "idle" and not status["halted"]


def test_every_route_but_health_and_the_docs_checks_the_token_itself(srv: Server) -> None:
    """Behind the gate, each API route checks the token once more (defence in depth)."""
    unchecked = {
        route.path
        for route in routes_of(srv.thread.app.routes)
        if isinstance(route, APIRoute) and not isinstance(route, ProtectedRoute)
    }
    assert unchecked == {"/health"}
    assert public_paths(srv.thread.app) == {
        "/health",
        "/openapi.json",
        "/docs",
        "/docs/oauth2-redirect",
        "/redoc",
    }


def test_an_unknown_path_is_refused_before_it_is_looked_up(srv: Server) -> None:
    """No token, no map of the API: an anonymous client cannot tell what exists."""
    for path in ("/no/such/path", "/targets/x/y", "/sim/nothing"):
        resp = srv.client.get(path)
        assert resp.status_code == 401, (path, resp.text)
    assert srv.get("/no/such/path").status_code == 404


def test_health_and_docs_need_no_token(srv: Server) -> None:
    assert srv.client.get("/health").json() == {"status": "ok", "ready": True, "state": "idle"}
    for path in ("/openapi.json", "/docs", "/redoc"):
        assert srv.client.get(path).status_code == 200, path


def test_the_right_token_is_accepted(srv: Server) -> None:
    assert srv.client.get("/status", headers=AUTH).status_code == 200
    lower = {"Authorization": f"bearer {TOKEN}"}  # the scheme is case-insensitive (RFC 7235)
    assert srv.client.get("/targets", headers=lower).status_code == 200


def test_no_cors_headers_by_default(srv: Server) -> None:
    resp = srv.client.get("/status", headers={**AUTH, "Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in resp.headers
    pre = srv.client.options(
        "/status",
        headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "GET"},
    )
    assert "access-control-allow-origin" not in pre.headers


def test_cors_only_for_configured_origins(server_factory: Callable[..., Server]) -> None:
    srv = server_factory(api={"cors_origins": ["http://panel.local"]})
    ok = srv.client.get("/health", headers={"Origin": "http://panel.local"})
    assert ok.headers["access-control-allow-origin"] == "http://panel.local"
    other = srv.client.get("/health", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in other.headers
    # A preflight carries no token (browsers never send one): it is answered, and the
    # request it announces still needs the token.
    pre = srv.client.options(
        "/status",
        headers={"Origin": "http://panel.local", "Access-Control-Request-Method": "GET"},
    )
    assert pre.status_code == 200
    assert pre.headers["access-control-allow-origin"] == "http://panel.local"
    assert srv.client.get("/status", headers={"Origin": "http://panel.local"}).status_code == 401


def test_the_default_bind_is_localhost(tmp_path: Path) -> None:
    assert cell_config(tmp_path).api.host == "127.0.0.1"
    assert load_config(None, env={}).api.host == "127.0.0.1"
    assert ApiConfig().host == "127.0.0.1"


# --- where the token comes from -----------------------------------------------------------


# Tokens as secrets.token_urlsafe makes them (the rule needs >= 128 random bits).
CONFIG_TOKEN = "q3Vd9LmTzx1PaR0w8YbN6c"
ENV_TOKEN = "Hk2s7DfQw9XeLr4TbZ1yUm"


def test_token_from_the_environment_wins(tmp_path: Path) -> None:
    cfg = cell_config(tmp_path, api={"token": CONFIG_TOKEN})
    tok = resolve_token(cfg, env={"CELL_API_TOKEN": ENV_TOKEN})
    assert (tok.value, tok.source) == (ENV_TOKEN, "env")
    assert not (tmp_path / "api-token").exists()


@pytest.mark.parametrize(
    ("weak", "why"),
    [
        ("short", "has at most 30 random bits"),
        ("0123456789abcdef0123456789abcd", "at most 120 random bits"),  # 30 hex: 120 bits
        ("q3Vd9LmTzx1PaR0w8YbN6", "at most 126 random bits"),  # 21 base64url: 126 bits
        ("a" * 64, "mostly one character"),
        ("xK4q" * 8, "one short unit repeated"),
        ("abcdefghijklmnopqrstuvwxyz0123456789", "neighbouring characters"),
        ("token with spaces in it, long enough", "printable ASCII without spaces"),
    ],
)
def test_a_weak_environment_token_is_refused_naming_the_variable(
    tmp_path: Path, weak: str, why: str
) -> None:
    with pytest.raises(ConfigError) as info:
        resolve_token(cell_config(tmp_path), env={"CELL_API_TOKEN": weak})
    msg = info.value.message
    assert msg.startswith("CELL_API_TOKEN: the token ") and why in msg
    assert "secrets.token_urlsafe(32)" in msg  # how to make a good one
    assert weak not in msg  # even a weak token is not echoed
    assert not (tmp_path / "api-token").exists()  # no token was generated instead


def test_a_weak_token_file_is_refused_not_replaced(tmp_path: Path) -> None:
    cfg = cell_config(tmp_path)
    path = Path(cfg.api.token_file)
    path.write_text("letmein-letmein\n")
    os.chmod(path, 0o600)
    with pytest.raises(ConfigError) as info:
        resolve_token(cfg, env={})
    assert info.value.details["key"] == "api.token_file"
    assert str(path) in info.value.message and "letmein" not in info.value.message
    assert path.read_text() == "letmein-letmein\n"  # the operator's file is left alone


def test_a_weak_token_given_to_the_app_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"api\.token: the token is mostly one character"):
        create_app(cell_config(tmp_path), token=ApiToken("t" * 30, "config"))


def test_random_tokens_pass_the_rule() -> None:
    for _ in range(200):
        for tok in (secrets.token_urlsafe(16), secrets.token_hex(16), secrets.token_urlsafe(32)):
            assert check_token(ApiToken(tok, "env")).value == tok


def test_token_from_the_config(tmp_path: Path) -> None:
    tok = resolve_token(cell_config(tmp_path, api={"token": CONFIG_TOKEN}), env={})
    assert (tok.value, tok.source) == (CONFIG_TOKEN, "config")


def test_a_generated_token_is_stored_0600_never_printed_and_reused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = cell_config(tmp_path / "sub")
    first = resolve_token(cfg, env={})
    path = Path(cfg.api.token_file)
    assert first.source == "generated" and len(first.value) >= 32
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_text().strip() == first.value
    again = resolve_token(cfg, env={})
    assert (again.value, again.source) == (first.value, "file")
    out = capsys.readouterr()
    assert first.value not in out.out + out.err
    said = describe_token(first)
    assert str(path.resolve()) in said and "0600" in said and first.value not in said
    assert str(path.resolve()) in describe_token(again)


def test_a_token_file_others_can_read_is_replaced(tmp_path: Path) -> None:
    cfg = cell_config(tmp_path)
    path = Path(cfg.api.token_file)
    path.write_text("leaked-token-0123456789abcdef\n")
    os.chmod(path, 0o644)
    tok = resolve_token(cfg, env={})
    assert tok.source == "generated" and tok.value != "leaked-token-0123456789abcdef"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_tokens_compare_exactly() -> None:
    tok = ApiToken("a" * 20, "config")
    assert tok.matches("a" * 20)
    assert not tok.matches("a" * 19)
    assert not tok.matches("a" * 21)
    assert not tok.matches("")


def test_unauthorized_body_is_the_error_body(srv: Server) -> None:
    resp = httpx.get(srv.url + "/calibration")
    err = error_of(resp)
    assert err["code"] == "UNAUTHORIZED" and "Bearer" in err["message"]
