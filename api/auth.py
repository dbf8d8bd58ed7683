"""Bearer-token auth: where the token comes from, and the constant-time check of each request.

The token is, in this order: ``CELL_API_TOKEN`` (``load_config`` puts it into ``api.token``,
and it is read here too for configs built in code), ``api.token`` from the config file, the
token file ``api.token_file`` from an earlier start, or a new random token that is written to
the token file with mode 0600 and printed once.
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from fastapi import Request
from fastapi.security import HTTPBearer

from api.errors import ApiError
from cell.config import CellConfig
from cell.core.errors import ConfigError

MIN_TOKEN_LENGTH = 16

# Only documents the scheme in OpenAPI; the check itself is ``check_request`` so that it runs
# before the body is parsed (a client without a token gets 401, whatever it sent).
bearer_scheme = HTTPBearer(
    auto_error=False,
    scheme_name="bearer",
    description="`Authorization: Bearer <token>`; the token is CELL_API_TOKEN, api.token, "
    "or the one the server generated into api.token_file.",
)

TokenSource = Literal["env", "config", "file", "generated"]


@dataclass(frozen=True)
class ApiToken:
    """The token the server accepts, and where it came from."""

    value: str
    source: TokenSource
    path: Path | None = None

    def matches(self, given: str) -> bool:
        """Constant-time comparison with a presented token."""
        return hmac.compare_digest(given.encode("utf-8"), self.value.encode("utf-8"))


def resolve_token(config: CellConfig, env: dict[str, str] | None = None) -> ApiToken:
    """Find the API token, generating and storing one when none is set.

    A generated token is printed once to stderr; later starts read it from the token file,
    so clients keep working across restarts. A token file readable by group or others is
    not trusted: a new token replaces it.
    """
    env = dict(os.environ) if env is None else env
    from_env = env.get("CELL_API_TOKEN")
    if from_env:
        if len(from_env) < MIN_TOKEN_LENGTH:
            raise ConfigError(
                f"CELL_API_TOKEN must be at least {MIN_TOKEN_LENGTH} characters",
                key="api.token",
            )
        return ApiToken(from_env, "env")
    if config.api.token:
        return ApiToken(config.api.token, "config")
    path = Path(config.api.token_file)
    existing = _read_token_file(path)
    if existing is not None:
        return ApiToken(existing, "file", path)
    token = secrets.token_urlsafe(32)
    _write_token_file(path, token)
    print(
        f"cell api: generated an API token (stored in {path}, mode 0600):\n  {token}",
        file=sys.stderr,
        flush=True,
    )
    return ApiToken(token, "generated", path)


def _read_token_file(path: Path) -> str | None:
    try:
        st = path.stat()
    except OSError:
        return None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        return None
    try:
        text = path.read_text(encoding="utf-8").strip()
    except OSError:
        return None
    return text if len(text) >= MIN_TOKEN_LENGTH else None


def _write_token_file(path: Path, token: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    # Created 0600 from the start: the token is never readable by others, not even briefly.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (token + "\n").encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="cell"'}


def check_request(request: Request, token: ApiToken) -> None:
    """Refuse a request without the right ``Authorization: Bearer`` token.

    Raises:
        ApiError: ``UNAUTHORIZED`` (401) with a ``WWW-Authenticate`` challenge.
    """
    header = request.headers.get("authorization")
    if not header:
        raise ApiError(
            "UNAUTHORIZED",
            "this endpoint needs an 'Authorization: Bearer <token>' header",
            headers=_CHALLENGE,
        )
    scheme, _, given = header.partition(" ")
    if scheme.lower() != "bearer" or not given.strip():
        raise ApiError(
            "UNAUTHORIZED",
            "the Authorization header must be 'Bearer <token>'",
            headers=_CHALLENGE,
        )
    if not token.matches(given.strip()):
        raise ApiError(
            "UNAUTHORIZED",
            "the bearer token is not valid",
            headers={"WWW-Authenticate": 'Bearer realm="cell", error="invalid_token"'},
        )
