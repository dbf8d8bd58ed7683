"""``cell emulate-abb``: the emulated IRC5 (:mod:`drivers.abb.emulator`) as a program.

With no arguments it listens on 127.0.0.1: motion 11000, state 11002, RWS 8080, and its EGM
robot (:mod:`drivers.abb.egm_emulator`) sends EgmRobot every 4 ms to 127.0.0.1:6510, moving
the same arm. Fault injection flags set :class:`drivers.abb.emulator.Faults` and the
controller's faults (``--fault``) from the start; ``POST /emulator/fault`` on the RWS port
changes them while it runs.
It prints one line when it listens and runs until interrupted (Ctrl-C or SIGTERM).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from collections.abc import Callable

from drivers.abb.emulator import FAULT_NAMES, AbbControllerEmulator, FaultError, Faults

log = logging.getLogger(__name__)

#: Other parts of the emulated controller (the EGM robot) register here: each is called
#: with the parsed arguments and the controller, and returns a coroutine that runs beside
#: it (cancelled at exit).
COMPANIONS: list[Callable[[argparse.Namespace, AbbControllerEmulator], object]] = []


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``emulate-abb``."""
    p = sub.add_parser(
        "emulate-abb",
        help="emulate an ABB IRC5 running the open RAPID server (simple_message, RWS)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--motion-port", type=int, default=11000)
    p.add_argument("--state-port", type=int, default=11002)
    p.add_argument("--rws-port", type=int, default=8080, help="RWS over HTTP; 0: any free port")
    p.add_argument("--max-points", type=int, default=200, help="the RAPID trajectory buffer")
    p.add_argument("--state-rate-hz", type=float, default=10.0)
    p.add_argument("--j23-coupled", action="store_true", help="report J3 against the horizontal")
    p.add_argument("--signal", action="append", default=None, metavar="NAME",
                   help="a digital output the I/O system has (default: DO_GRIPPER)")  # fmt: skip
    f = p.add_argument_group("fault injection")
    f.add_argument("--drop-after", type=int, metavar="N", help="drop the motion link after N")
    f.add_argument("--delay-ms", type=float, default=0.0, help="delay every reply and broadcast")
    f.add_argument("--corrupt-every", type=int, metavar="N", help="corrupt every n-th frame sent")
    f.add_argument("--stall-state", action="store_true", help="never broadcast the state")
    f.add_argument("--power-off", action="store_true", help="start with the drives off")
    f.add_argument("--fault", action="append", default=[], metavar="FAULT",
                   help="a controller fault from the start (repeatable): estop, motors-off, "
                   "manual, controller-error[=CODE], stall-joint=N, lag-joint=N:MS; at run "
                   "time: POST /emulator/fault on the RWS port")  # fmt: skip
    e = p.add_argument_group("EGM")
    e.add_argument("--egm-sensor", default="127.0.0.1:6510", metavar="HOST:PORT",
                   help="where the EGM robot sends (driver abb-egm); 'off': none")  # fmt: skip
    e.add_argument("--egm-restart-s", type=float, default=2.0, metavar="S",
                   help="after a communication timeout, re-enter EGMRunJoint after S seconds, "
                   "as a RAPID loop with an error handler does")  # fmt: skip
    p.add_argument("-v", "--verbose", action="store_true", help="log every connection")
    p.set_defaults(func=run)


def build(args: argparse.Namespace) -> AbbControllerEmulator:
    """The emulator the arguments describe."""
    emu = AbbControllerEmulator(
        args.host,
        args.motion_port,
        args.state_port,
        args.rws_port,
        max_points=args.max_points,
        state_rate_hz=args.state_rate_hz,
        j23_coupled=args.j23_coupled,
        signals=dict.fromkeys(args.signal or ["DO_GRIPPER"], 0),
        faults=Faults(
            drop_after=args.drop_after,
            delay_s=args.delay_ms / 1e3,
            corrupt_every=args.corrupt_every,
            stall_state=args.stall_state,
        ),
    )
    if args.power_off:
        emu.power_off()
    for spec in args.fault:
        name, joint, value = parse_fault(spec)
        emu.set_fault(name, True, joint=joint, value=value)
    return emu


def parse_fault(spec: str) -> tuple[str, int | None, float | None]:
    """``--fault``'s text as (name, joint 1..6 or None, value or None): ``stall-joint=3``,
    ``lag-joint=2:150`` (ms; the value returned in s), ``controller-error=50204``.

    Raises:
        FaultError: an unknown fault or a malformed argument.
    """
    name, _, arg = spec.partition("=")
    if name not in FAULT_NAMES:
        raise FaultError(f"unknown fault {name!r}; one of {', '.join(FAULT_NAMES)}")
    try:
        if name == "stall-joint":
            return name, int(arg), None
        if name == "lag-joint":
            joint, _, ms = arg.partition(":")
            return name, int(joint), float(ms) / 1e3
        if name == "controller-error" and arg:
            return name, None, float(int(arg))
    except ValueError:
        raise FaultError(
            f"--fault {spec!r}: write stall-joint=N, lag-joint=N:MS or controller-error=CODE"
        ) from None
    if arg:
        raise FaultError(f"--fault {name} takes no argument, got {spec!r}")
    return name, None, None


async def _serve(args: argparse.Namespace) -> int:
    try:
        emu = build(args)
    except FaultError as err:
        print(f"cell emulate-abb: {err}", file=sys.stderr)
        return 2
    try:
        await emu.start()
    except OSError as err:
        print(f"cell emulate-abb: cannot listen on {args.host}: {err.strerror}", file=sys.stderr)
        return 2
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    others = [asyncio.ensure_future(c(args, emu)) for c in COMPANIONS]  # type: ignore[call-overload]
    if args.egm_sensor != "off":
        try:
            host, _, port = args.egm_sensor.rpartition(":")
            sensor = (host or "127.0.0.1", int(port))
        except ValueError:
            await emu.close()
            print(f"cell emulate-abb: --egm-sensor {args.egm_sensor!r} is not HOST:PORT",
                  file=sys.stderr)  # fmt: skip
            return 2
        others.append(asyncio.ensure_future(_egm_robot(emu, sensor, args.egm_restart_s)))
    print(
        f"emulated IRC5 on {emu.host}: motion {emu.motion_port}, state {emu.state_port}, "
        f"RWS {emu.url() if emu.rws_port is not None else 'off'}, "
        f"EGM robot -> {args.egm_sensor}",
        flush=True,
    )
    try:
        await stop.wait()
    finally:
        for task in others:
            task.cancel()
        await emu.close()
    return 0


async def _egm_robot(emu: AbbControllerEmulator, sensor: tuple[str, int], restart_s: float) -> None:
    """The EGM robot moving ``emu``'s arm: restarted ``restart_s`` after each timeout."""
    from drivers.abb.egm_emulator import AttributeArm, EgmRobotEmulator

    robot = EgmRobotEmulator(sensor, AttributeArm(emu, emu.params.max_speed), fifo_priority=70)
    try:
        while True:
            robot.start()
            while robot.running:
                await asyncio.sleep(0.1)
            if robot.error:
                log.info("EGM robot: %s; re-entering EGMRunJoint in %.1f s", robot.error, restart_s)
            await asyncio.sleep(restart_s)
    finally:
        robot.close()


def run(args: argparse.Namespace) -> int:
    """Entry point of ``cell emulate-abb``."""
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return asyncio.run(_serve(args))
