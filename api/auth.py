"""Bearer-token auth: where the token comes from, and the constant-time check of each request.

The token is, in this order: ``CELL_API_TOKEN`` (``load_config`` puts it into ``api.token``,
and it is read here too for configs built in code), ``api.token`` from the config file, the
token file ``api.token_file`` from an earlier start, or a new random token that is written to
the token file with mode 0600. The token itself is never printed or logged: only where it is
(:func:`describe_token`). Wherever it comes from, it must carry at least 128 random bits
(:func:`check_token`, the rule of :mod:`cell.core.credentials`).

:class:`AuthGate` is the ASGI middleware that checks every request but the public ones (the
health probe and the documentation) before anything else, the body-size limit included.
A client that keeps sending wrong tokens gets 429 for each further wrong one
(:class:`FailureLimiter`); the right token is always served, so ``/stop`` stays reachable
from a client that is locked out. The routes check the token once more
(:func:`check_request`), so a route is protected even without the gate.
"""

from __future__ import annotations

import hmac
import logging
import math
import os
import secrets
import stat
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from fastapi import Request
from fastapi.security import HTTPBearer
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

from api.errors import ApiError, error_response
from cell.config import CellConfig
from cell.core.credentials import GENERATE_HINT, token_problem
from cell.core.errors import ConfigError

log = logging.getLogger(__name__)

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

    A generated token is written to the token file (mode 0600) and never printed; later
    starts read it from there, so clients keep working across restarts. A token file
    readable by group or others is not trusted: a new token replaces it.
    """
    env = dict(os.environ) if env is None else env
    from_env = env.get("CELL_API_TOKEN")
    if from_env:
        return check_token(ApiToken(from_env, "env"))
    if config.api.token:
        return check_token(ApiToken(config.api.token, "config"))
    path = Path(config.api.token_file)
    existing = _read_token_file(path)
    if existing is not None:
        return check_token(ApiToken(existing, "file", path))
    token = secrets.token_urlsafe(32)
    _write_token_file(path, token)
    return ApiToken(token, "generated", path)


def check_token(token: ApiToken) -> ApiToken:
    """``token`` when it is unguessable (at least 128 random bits, not visibly patterned).

    The right token is never locked out (:class:`AuthGate`), so its strength is all that
    stands against guessing.

    Raises:
        ConfigError: naming where the token came from (``CELL_API_TOKEN``, ``api.token``
            or the token file), why it is weak, and how to generate a good one.
    """
    problem = token_problem(token.value)
    if problem is None:
        return token
    where = {
        "env": "CELL_API_TOKEN",
        "config": "api.token",
        "file": f"the token file {token.path} (api.token_file)",
        "generated": "the generated token",
    }[token.source]
    key = "api.token_file" if token.source == "file" else "api.token"
    raise ConfigError(f"{where}: the token {problem}; {GENERATE_HINT}", key=key)


def describe_token(token: ApiToken) -> str:
    """Where the token is, for the start-up line; never the token itself."""
    if token.source == "env":
        return "the API token is CELL_API_TOKEN's"
    if token.source == "config":
        return "the API token is api.token of the config"
    where = Path(token.path or "").resolve()
    if token.source == "generated":
        return f"generated an API token into {where} (mode 0600)"
    return f"the API token is in {where}"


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
    return text or None  # empty: none yet; a weak one is refused by check_token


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
    check_header(request.headers.get("authorization"), token)


def check_header(header: str | None, token: ApiToken) -> None:
    """Refuse an ``Authorization`` header value that is not ``Bearer <the token>``.

    Raises:
        ApiError: ``UNAUTHORIZED`` (401) with a ``WWW-Authenticate`` challenge.
    """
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


class FailureLimiter:
    """Failed authentications per client in a sliding window of ``window_s`` seconds.

    A client with ``max_failures`` failures in the window is locked out until the oldest
    of them is ``window_s`` old: then :meth:`retry_after` is the wait (s, rounded up), else
    0. The table holds at most ``max_clients`` clients; the longest quiet one goes first.

    Args:
        max_failures: failures allowed in the window (``api.auth_max_failures``).
        window_s: the window (s, ``api.auth_failure_window_s``).
        clock: monotonic seconds; ``time.monotonic`` by default.
    """

    def __init__(
        self,
        max_failures: int,
        window_s: float,
        clock: Callable[[], float] = time.monotonic,
        max_clients: int = 4096,
    ) -> None:
        self.max_failures = max_failures
        self.window_s = window_s
        self._clock = clock
        self._max_clients = max_clients
        self._failures: OrderedDict[str, deque[float]] = OrderedDict()
        self.refused = 0  # requests answered 429

    def _recent(self, client: str, now: float) -> deque[float] | None:
        times = self._failures.get(client)
        if times is None:
            return None
        while times and times[0] <= now - self.window_s:
            times.popleft()
        if not times:
            del self._failures[client]
            return None
        return times

    def retry_after(self, client: str) -> int:
        """Seconds until ``client`` may try again (0: it may now)."""
        now = self._clock()
        times = self._recent(client, now)
        if times is None or len(times) < self.max_failures:
            return 0
        return max(1, math.ceil(times[-self.max_failures] + self.window_s - now))

    def failed(self, client: str) -> None:
        """Count a failed authentication of ``client``."""
        now = self._clock()
        times = self._recent(client, now)
        if times is None:
            times = self._failures[client] = deque(maxlen=self.max_failures)
            while len(self._failures) > self._max_clients:
                self._failures.popitem(last=False)
        self._failures.move_to_end(client)
        times.append(now)


class AuthGate:
    """ASGI middleware: the bearer token on every request except ``public`` paths, checked
    before the body is read, and per-client lockout after repeated wrong tokens.

    It stands outside the body-size limit, so an anonymous client gets 401 whatever it
    sends, never 413; and outside routing, so a route added later is protected whether or
    not it checks the token itself.

    The lockout applies to wrong tokens only, so that ``/stop`` is always reachable:

    - the right token is served, from a locked-out client too (safe because the token has
      at least 128 random bits: :func:`check_token`);
    - no credentials, or an ``Authorization`` header that is not ``Bearer <token>``, gets
      401 and is not counted: it guesses nothing, and a client that merely forgot its
      token (or a fuzzer probing without one) must not lock out the operator beside it;
    - a wrong bearer token counts as a failure and gets 401, or, once the client has
      ``max_failures`` in the window, 429 ``RATE_LIMITED`` with ``Retry-After``.

    The token is compared first (in constant time) and the limiter read only after a
    mismatch, so a valid request never waits on the limiter's table.
    """

    def __init__(
        self,
        app: ASGIApp,
        token: ApiToken,
        limiter: FailureLimiter,
        public: Collection[str],
    ) -> None:
        self.app = app
        self.token = token
        self.limiter = limiter
        self.public = frozenset(public)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in self.public:
            await self.app(scope, receive, send)
            return
        header = Headers(scope=scope).get("authorization")
        try:
            check_header(header, self.token)
        except ApiError as exc:
            if _presents_token(header):
                client = _client(scope)
                wait = self.limiter.retry_after(client)
                if wait:
                    await self._locked_out(client, wait, scope, receive, send)
                    return
                self._count_failure(client, scope)
            else:
                log.info("refused a request to %s: %s", scope["path"], exc.message)
            response = error_response(exc.api_code, exc.message, exc.details, headers=exc.headers)
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)

    def _count_failure(self, client: str, scope: Scope) -> None:
        self.limiter.failed(client)
        log.info("refused a request from %s to %s: a wrong token", client, scope["path"])
        if self.limiter.retry_after(client):
            log.warning(
                "%s failed authentication %d times within %g s: locked out",
                client,
                self.limiter.max_failures,
                self.limiter.window_s,
            )

    async def _locked_out(
        self, client: str, wait: int, scope: Scope, receive: Receive, send: Send
    ) -> None:
        self.limiter.refused += 1
        response = error_response(
            "RATE_LIMITED",
            f"too many failed authentications from {client}: a wrong token is refused for "
            f"{wait} s more (the right token is still served)",
            {
                "retry_after_s": wait,
                "max_failures": self.limiter.max_failures,
                "window_s": self.limiter.window_s,
            },
            status=429,
            headers={"Retry-After": str(wait)},
        )
        await response(scope, receive, send)


def _presents_token(header: str | None) -> bool:
    """Whether an ``Authorization`` value is ``Bearer <something>``: a token that was tried
    (and, if wrong, counts toward the lockout), not a missing or malformed header."""
    if not header:
        return False
    scheme, _, given = header.partition(" ")
    return scheme.lower() == "bearer" and bool(given.strip())


def _client(scope: Mapping[str, object]) -> str:
    """The client's address (the TCP peer: behind a proxy, the proxy)."""
    peer = scope.get("client")
    if isinstance(peer, tuple | list) and peer:
        return str(peer[0])
    return "unknown"
