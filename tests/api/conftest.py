"""The real API server for the tests: uvicorn on 127.0.0.1 and a free port, in a background
thread, on the simulated cell on virtual time, with its store in a temporary directory."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from api.app import create_app
from api.auth import ApiToken
from api.server import ServerThread
from cell.config import CellConfig, parse_config

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def cell_config(tmp: Path, **sections: Any) -> CellConfig:
    """The built-in simulated cell on virtual time, with its files under ``tmp``."""
    raw: dict[str, Any] = {
        "store": {"path": str(tmp / "cell.db")},
        "api": {"token_file": str(tmp / "api-token")},
        "robot": {"driver": "sim", "time": "virtual"},
    }
    for key, value in sections.items():
        raw[key] = {**raw.get(key, {}), **value}
    return parse_config(raw)


def small_cell_config(tmp: Path, **sections: Any) -> CellConfig:
    """:func:`cell_config` with the built-in cell's two cameras at 320×240: a quarter of the
    rendering, for tests where the image's resolution does not matter."""
    base = cell_config(tmp, **sections)
    raw = base.model_dump(mode="json", exclude_unset=True)
    raw["cameras"] = [{**c.model_dump(mode="json"), "resolution": [320, 240]} for c in base.cameras]
    return parse_config(raw)


@dataclass
class Server:
    """A running API server and a client for it."""

    thread: ServerThread
    client: httpx.Client
    config: CellConfig

    @property
    def url(self) -> str:
        return self.thread.url

    def get(self, path: str, **kw: Any) -> httpx.Response:
        return self.client.get(path, headers=AUTH, **kw)

    def post(self, path: str, json: Any = None, **kw: Any) -> httpx.Response:
        return self.client.post(path, json=json, headers=AUTH, **kw)

    def delete(self, path: str, **kw: Any) -> httpx.Response:
        return self.client.delete(path, headers=AUTH, **kw)

    def wait_job(self, job_id: str, timeout_s: float = 240.0) -> dict[str, Any]:
        """Poll the job until it has ended; returns its record."""
        end = time.monotonic() + timeout_s
        while True:
            job: dict[str, Any] = self.get(f"/jobs/{job_id}").json()
            if job["state"] in ("succeeded", "failed", "cancelled"):
                return job
            if time.monotonic() > end:
                raise AssertionError(f"job {job_id} still {job['state']} after {timeout_s} s")
            time.sleep(0.05)


def start_server(config: CellConfig) -> Server:
    """Start a server for ``config`` with the test token."""
    app = create_app(config, token=ApiToken(TOKEN, "config"))
    thread = ServerThread(app).start()
    client = httpx.Client(base_url=thread.url, timeout=120.0)
    return Server(thread, client, config)


@pytest.fixture(scope="module")
def server_factory(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[Callable[..., Server]]:
    """Start servers on demand for one module; all are stopped at its end."""
    started: list[Server] = []

    def make(tmp: Path | None = None, **sections: Any) -> Server:
        srv = start_server(cell_config(tmp or tmp_path_factory.mktemp("cell"), **sections))
        started.append(srv)
        return srv

    yield make
    for srv in started:
        srv.client.close()
        srv.thread.stop()


def error_of(resp: httpx.Response) -> dict[str, Any]:
    """The ``error`` of a DESIGN.md error body, checking the body's shape on the way."""
    body = resp.json()
    assert set(body) == {"error"}, body
    err: dict[str, Any] = body["error"]
    assert set(err) == {"code", "message", "details"}, err
    assert isinstance(err["message"], str) and err["message"]
    assert isinstance(err["details"], dict)
    return err
