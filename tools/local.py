"""Local ``cell`` commands: run the cell in-process, for scripting before or without the API.

Each command builds the runtime from the config (the simulated cell by default), does one
thing, prints JSON, and shuts down. Calibrations and taught targets persist in the store,
so ``cell calibrate`` followed by ``cell teach``/``cell move`` works across invocations.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from collections.abc import Awaitable, Callable
from typing import Any

from cell.config import load_config
from cell.core.errors import CellError


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``calibrate``, ``jog``, ``teach``, ``move`` and ``status``."""

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", metavar="F", help="cell config YAML (default: built-in)")

    p = sub.add_parser("calibrate", help="run the test movements and store the Jacobian")
    common(p)
    p.set_defaults(func=lambda a: _run(a, _calibrate))

    p = sub.add_parser("jog", help="move the joints (degrees), then print the status")
    common(p)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--joints", type=_six, metavar="J1,..,J6", help="absolute joint angles")
    g.add_argument("--delta", type=_six, metavar="D1,..,D6", help="joint offsets")
    p.set_defaults(func=lambda a: _run(a, _jog))

    p = sub.add_parser("teach", help="jog (optional), then store the marker image as a target")
    common(p)
    p.add_argument("name", help="the target's name")
    p.add_argument("--delta", type=_six, metavar="D1,..,D6", help="jog by these degrees first")
    p.set_defaults(func=lambda a: _run(a, _teach))

    p = sub.add_parser("move", help="servo to a taught target and print the result")
    common(p)
    p.add_argument("target", help="a taught target's name")
    p.add_argument("--duration", type=float, default=3.0, help="trajectory time (s)")
    p.add_argument("--profile", choices=["ramp", "min_jerk"], default="min_jerk")
    p.set_defaults(func=lambda a: _run(a, _move))

    p = sub.add_parser("status", help="print the cell's status as JSON")
    common(p)
    p.set_defaults(func=lambda a: _run(a, _status))


def _six(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError("give six comma-separated numbers") from exc
    if len(vals) != 6:
        raise argparse.ArgumentTypeError(f"give six comma-separated numbers, got {len(vals)}")
    return vals


Action = Callable[[Any, argparse.Namespace], Awaitable[dict[str, Any]]]


def _run(args: argparse.Namespace, action: Action) -> int:
    from cell.runtime.coordinator import CellRuntime

    async def main() -> dict[str, Any]:
        rt = CellRuntime.from_config(load_config(args.config))
        await rt.start()
        try:
            return await action(rt, args)
        finally:
            await rt.close()

    try:
        out = asyncio.run(main())
    except CellError as err:
        print(json.dumps({"error": {"code": err.code, "message": err.message}}), file=sys.stderr)
        return 1
    print(json.dumps(out, indent=2, default=float))
    return 0 if out.get("ok", True) else 1


async def _job(rt: Any, job: Any) -> dict[str, Any]:
    rec = await rt.wait_job(job.id)
    return {
        "ok": rec.state == "succeeded",
        "job": rec.id,
        "state": rec.state,
        "result": rec.result,
        "error": rec.error,
    }


async def _calibrate(rt: Any, _args: argparse.Namespace) -> dict[str, Any]:
    return await _job(rt, rt.start_calibration())


async def _jog(rt: Any, args: argparse.Namespace) -> dict[str, Any]:
    res: dict[str, Any] = await rt.jog(joints_deg=args.joints, delta_deg=args.delta)
    return res


async def _teach(rt: Any, args: argparse.Namespace) -> dict[str, Any]:
    if args.delta is not None:
        await rt.jog(delta_deg=args.delta)
    rec = await rt.teach(args.name)
    return {"name": rec.name, "affine": rec.affine, "calibration": rec.calibration}


async def _move(rt: Any, args: argparse.Namespace) -> dict[str, Any]:
    job = rt.start_move(target=args.target, duration_s=args.duration, profile=args.profile)
    return await _job(rt, job)


async def _status(rt: Any, _args: argparse.Namespace) -> dict[str, Any]:
    res: dict[str, Any] = await rt.status()
    return res
