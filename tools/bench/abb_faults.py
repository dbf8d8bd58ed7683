"""``cell bench abb-faults``: from a controller fault to the drivers' decoded state.

The emulated IRC5 runs on a thread and event loop of its own, as a separate controller
would. Each fault is injected over HTTP (``POST /emulator/fault``, as an operator of
``cell emulate-abb`` does) and timed from just before the request until the driver's
``state().controller`` shows it (polled every 0.5 ms), then cleared and waited out.

- ``abb`` (simple_message): STATUS comes on the 10 Hz state stream, so the figure is the
  time to the next broadcast, up to 100 ms plus delivery (each injection at a random
  phase of the stream);
- ``abb-egm``: the EgmRobot message every 4 ms carries the motor and RAPID states (EGM
  has no e-stop flag: an e-stop shows as the motors off).

The figures include the HTTP request (a few ms on loopback): an upper bound on the
controller-to-driver part. The issue's bound is 100 ms from the driver seeing a fault to
the cell's state; this measures the step before it.
"""

from __future__ import annotations

import asyncio
import json
import random
import threading
import time
import urllib.request
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from cell.core.types import ControllerStatus
from drivers.abb.config import AbbRobotConfig
from drivers.abb.driver import AbbRobot
from drivers.abb.egm_config import EgmRobotConfig
from drivers.abb.egm_driver import EgmDriver
from drivers.abb.egm_emulator import AttributeArm, EgmRobotEmulator
from drivers.abb.emulator import AbbControllerEmulator

#: fault -> (its request body, whether a decoded state shows it). Clearing an e-stop
#: releases the button only: the drives are switched on after it (``motors-off`` off).
_Fault = tuple[dict[str, Any], Callable[[ControllerStatus], bool]]
_SM_FAULTS: dict[str, _Fault] = {
    "estop": ({"fault": "estop"}, lambda c: bool(c.e_stopped)),
    "motors-off": ({"fault": "motors-off"}, lambda c: c.motors_on is False),
    "manual": ({"fault": "manual"}, lambda c: bool(c.manual)),
    "controller-error": ({"fault": "controller-error"}, lambda c: bool(c.in_error)),
}
_EGM_FAULTS: dict[str, _Fault] = {
    "estop": ({"fault": "estop"}, lambda c: c.motors_on is False),
    "motors-off": ({"fault": "motors-off"}, lambda c: c.motors_on is False),
    "controller-error": ({"fault": "controller-error"}, lambda c: c.mci_state == "error"),
}


def _post(url: str, body: dict[str, Any]) -> None:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST")
    with urllib.request.urlopen(req, timeout=5.0) as resp:
        resp.read()


async def _time_faults(
    url: str,
    state: Callable[[], Awaitable[ControllerStatus]],
    faults: dict[str, _Fault],
    n: int,
) -> dict[str, list[float]]:
    """For each fault, ``n`` times: inject, time until ``state`` shows it, clear it."""
    out: dict[str, list[float]] = {}
    rng = random.Random(0)
    for name, (body, shows) in faults.items():
        times: list[float] = []
        for _ in range(n):
            # at a random phase of the state stream: injecting just after the clear was
            # seen would time the worst case (a whole broadcast period) every time
            await asyncio.sleep(rng.uniform(0.0, 0.1))
            t0 = time.perf_counter()
            await asyncio.to_thread(_post, url, {**body, "on": True})
            while not shows(await state()):
                await asyncio.sleep(0.0005)
            times.append(time.perf_counter() - t0)
            await asyncio.to_thread(_post, url, {**body, "on": False})
            if name == "estop":
                await asyncio.to_thread(_post, url, {"fault": "motors-off", "on": False})
            while shows(await state()) or (await state()).motion_possible is False:
                await asyncio.sleep(0.0005)
        out[name] = times
    return out


async def _measure(emu: AbbControllerEmulator, n: int) -> dict[str, dict[str, list[float]]]:
    url = emu.url() + "/emulator/fault"
    cfg = AbbRobotConfig(motion_port=emu.motion_port, state_port=emu.state_port)
    robot = AbbRobot(cfg, time_origin=time.monotonic())
    await robot.connect()
    try:

        async def sm_state() -> ControllerStatus:
            return (await robot.state()).controller

        sm = await _time_faults(url, sm_state, _SM_FAULTS, n)
    finally:
        await robot.close()
    egm_cfg = EgmRobotConfig.model_validate(
        {"host": "127.0.0.1", "egm_port": 0, "bind_host": "127.0.0.1", "link": "thread"}
    )
    driver = EgmDriver(egm_cfg)
    port = driver.listen()
    egm = EgmRobotEmulator(("127.0.0.1", port), AttributeArm(emu, emu.params.max_speed))
    egm.start()
    try:
        await driver.connect()

        async def egm_state() -> ControllerStatus:
            return (await driver.state()).controller

        eg = await _time_faults(url, egm_state, _EGM_FAULTS, n)
    finally:
        await driver.close()
        egm.close()
    return {"abb": sm, "abb-egm": eg}


def bench_abb_faults(quick: bool = False) -> dict[str, Any]:
    """Time each controller fault to the drivers' decoded state (20 injections each; 5 in
    quick mode) and print p50 / p99 / max."""
    n = 5 if quick else 20
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=0)
    asyncio.run_coroutine_threadsafe(emu.start(), loop).result(10)
    try:
        got = asyncio.run(_measure(emu, n))
    finally:
        asyncio.run_coroutine_threadsafe(emu.close(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()
    figures: dict[str, Any] = {"injections": n}
    print(f"controller fault -> driver's decoded state ({n} injections each, HTTP included)")
    for driver, per in got.items():
        for fault, xs in per.items():
            a = np.asarray(xs) * 1e3
            p50, p99, worst = (float(np.percentile(a, 50)), float(np.percentile(a, 99)), a.max())
            key = f"{driver}_{fault}".replace("-", "_")
            figures[f"{key}_p50_ms"] = p50
            figures[f"{key}_p99_ms"] = p99
            figures[f"{key}_max_ms"] = float(worst)
            line = f"p50 {p50:6.1f} ms  p99 {p99:6.1f} ms  max {worst:6.1f} ms"
            print(f"  {driver:8s} {fault:17s} {line}")
    return figures
