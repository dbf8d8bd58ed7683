"""Client ``cell`` commands: ``calibrate``, ``jog``, ``teach``, ``move`` and ``status``, sent
to a running ``cell serve``.

The cell's state lives in the server: the arm's pose, the halt latch, the jobs, the taught
targets. Each command is one or a few HTTP requests to it, so a jog stays jogged and a target
taught by one command is there for the next. Each prints the API's JSON answer on stdout.

Where the server is: ``--url``, else ``CELL_URL``, else ``http://127.0.0.1:8000`` (the
default ``api.host`` and ``api.port``). The bearer token: ``--token``, else
``CELL_API_TOKEN``, else the token file that the server wrote at its first start
(``--token-file``, default ``var/api-token``, relative to where ``cell serve`` runs).

Exit status: 0 done; 1 the server refused (its error code and message on stderr, one line),
or the job did not succeed; 2 no server answers there, or no token was found.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

DEFAULT_URL = "http://127.0.0.1:8000"
# api.token_file's default: where `cell serve` stores the token it generated.
DEFAULT_TOKEN_FILE = "var/api-token"
# Connecting is quick or hopeless; an answer may wait for a jog's motion.
CONNECT_TIMEOUT_S = 5.0
READ_TIMEOUT_S = 120.0
POLL_S = 0.2
JOB_ENDED = ("succeeded", "failed", "cancelled")


class ClientError(Exception):
    """A command that cannot go on: one line for the operator, and the exit status."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.message = message
        self.exit_code = exit_code


@dataclass
class CellClient:
    """The REST API of one running cell server, with its bearer token."""

    url: str
    token: str
    token_source: str
    http: httpx.Client

    def request(self, method: str, path: str, body: Any = None) -> Any:
        """Send one request; returns the decoded JSON answer.

        Raises:
            ClientError: exit 2 when nothing answers at ``url`` (or not the cell's API),
                exit 1 with ``CODE: message`` when the server refuses.
        """
        try:
            resp = self.http.request(
                method,
                path,
                json=body,
                headers={"Authorization": f"Bearer {self.token}"},
            )
        except httpx.ConnectError as exc:
            raise ClientError(
                f"no cell server answers at {self.url} ({_reason(exc)}); start one with "
                "`cell serve`, or give --url / CELL_URL",
                2,
            ) from exc
        except httpx.TimeoutException as exc:
            raise ClientError(
                f"the cell server at {self.url} did not answer {method} {path} in time", 2
            ) from exc
        except httpx.TransportError as exc:
            raise ClientError(f"cannot talk to {self.url}: {_reason(exc)}", 2) from exc
        if resp.status_code < 400:
            return resp.json()
        err = _error_of(resp)
        if err is None:
            raise ClientError(
                f"{self.url} answered {method} {path} with HTTP {resp.status_code} and no "
                "error body of the cell's API: is it a cell server?",
                2,
            )
        code, message = err
        if code == "UNAUTHORIZED":
            message += f" (the token came from {self.token_source})"
        raise ClientError(f"{code}: {message}", 1)

    def wait_job(self, job_id: str) -> dict[str, Any]:
        """Poll the job until it has ended; Ctrl-C cancels it (the arm stops) and re-raises."""
        try:
            while True:
                job: dict[str, Any] = self.request("GET", f"/jobs/{job_id}")
                if job["state"] in JOB_ENDED:
                    return job
                time.sleep(POLL_S)
        except KeyboardInterrupt:
            self.request("POST", f"/jobs/{job_id}/cancel")
            print(f"cancelled job {job_id}", file=sys.stderr)
            raise


def _reason(exc: httpx.TransportError) -> str:
    text = str(exc)
    if "Connection refused" in text or "Errno 111" in text:
        return "connection refused"
    return text or type(exc).__name__


def _error_of(resp: httpx.Response) -> tuple[str, str] | None:
    """(code, message) of the API's error body, or None when the body is not one."""
    try:
        err = resp.json()["error"]
        return str(err["code"]), str(err["message"])
    except (ValueError, KeyError, TypeError):
        return None


def find_token(given: str | None, token_file: str | None, env: dict[str, str]) -> tuple[str, str]:
    """(token, where it came from): ``--token``, ``CELL_API_TOKEN``, then the token file.

    Raises:
        ClientError: exit 2 when none of the three gives a token.
    """
    if given:
        return given, "--token"
    if env.get("CELL_API_TOKEN"):
        return env["CELL_API_TOKEN"], "CELL_API_TOKEN"
    path = Path(token_file or DEFAULT_TOKEN_FILE)
    try:
        text = path.read_text(encoding="utf-8").strip()
    except OSError:
        text = ""
    if text:
        return text, str(path)
    raise ClientError(
        f"no API token: give --token or set CELL_API_TOKEN (none in {path}, where "
        "`cell serve` stores the token it generated, relative to where it runs)",
        2,
    )


Action = Callable[[CellClient, argparse.Namespace], tuple[Any, int]]


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``calibrate``, ``jog``, ``teach``, ``move`` and ``status``."""

    def common(p: argparse.ArgumentParser, action: Action) -> None:
        p.add_argument("--url", help=f"the cell server (default: $CELL_URL, else {DEFAULT_URL})")
        p.add_argument("--token", help="the API token (default: $CELL_API_TOKEN)")
        p.add_argument(
            "--token-file",
            metavar="F",
            help=f"read the token from F when neither is set (default: {DEFAULT_TOKEN_FILE})",
        )
        p.set_defaults(func=lambda a: _run(a, action))

    p = sub.add_parser("calibrate", help="run the test movements on the server's cell")
    p.add_argument("--no-wait", action="store_true", help="print the job and return")
    common(p, _calibrate)

    p = sub.add_parser("jog", help="move the joints (degrees) and print where they are")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--joints", type=_six, metavar="J1,..,J6", help="absolute joint angles")
    g.add_argument("--delta", type=_six, metavar="D1,..,D6", help="joint offsets")
    common(p, _jog)

    p = sub.add_parser("teach", help="jog (optional), then store the marker image as a target")
    p.add_argument("name", help="the target's name")
    p.add_argument("--delta", type=_six, metavar="D1,..,D6", help="jog by these degrees first")
    common(p, _teach)

    p = sub.add_parser("move", help="servo to a taught target and print the job")
    p.add_argument("target", help="a taught target's name")
    p.add_argument("--duration", type=float, default=3.0, help="trajectory time (s)")
    p.add_argument("--profile", choices=["ramp", "min_jerk"], default="min_jerk")
    p.add_argument("--no-wait", action="store_true", help="print the job and return")
    common(p, _move)

    p = sub.add_parser("status", help="print the cell's status")
    common(p, _status)


def _six(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError("give six comma-separated numbers") from exc
    if len(vals) != 6:
        raise argparse.ArgumentTypeError(f"give six comma-separated numbers, got {len(vals)}")
    return vals


def _run(args: argparse.Namespace, action: Action) -> int:
    env = dict(os.environ)
    url = (args.url or env.get("CELL_URL") or DEFAULT_URL).rstrip("/")
    try:
        token, source = find_token(args.token, args.token_file, env)
        timeout = httpx.Timeout(READ_TIMEOUT_S, connect=CONNECT_TIMEOUT_S)
        with httpx.Client(base_url=url, timeout=timeout) as http:
            out, code = action(CellClient(url, token, source, http), args)
    except ClientError as err:
        print(f"cell {args.command}: {err.message}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        return 130
    print(json.dumps(out, indent=2))
    return code


def _job(client: CellClient, accepted: dict[str, Any], wait: bool) -> tuple[Any, int]:
    if not wait:
        return accepted, 0
    job = client.wait_job(accepted["job_id"])
    if job["state"] == "succeeded":
        return job, 0
    err = job.get("error") or {}
    print(
        f"{job['kind']} job {job['id']} {job['state']}: "
        f"{err.get('code', '?')}: {err.get('message', 'no reason given')}",
        file=sys.stderr,
    )
    return job, 1


def _calibrate(client: CellClient, args: argparse.Namespace) -> tuple[Any, int]:
    return _job(client, client.request("POST", "/calibrate"), not args.no_wait)


def _jog(client: CellClient, args: argparse.Namespace) -> tuple[Any, int]:
    body = {"joints_deg": args.joints} if args.joints is not None else {"delta_deg": args.delta}
    return client.request("POST", "/jog", body), 0


def _teach(client: CellClient, args: argparse.Namespace) -> tuple[Any, int]:
    if args.delta is not None:
        client.request("POST", "/jog", {"delta_deg": args.delta})
    return client.request("POST", "/teach", {"name": args.name}), 0


def _move(client: CellClient, args: argparse.Namespace) -> tuple[Any, int]:
    body = {"target": args.target, "duration_s": args.duration, "profile": args.profile}
    return _job(client, client.request("POST", "/move", body), not args.no_wait)


def _status(client: CellClient, _args: argparse.Namespace) -> tuple[Any, int]:
    return client.request("GET", "/status"), 0
