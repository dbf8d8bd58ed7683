"""The EGM loop at 250 Hz on loopback (``cell bench abb``): missed cycles and reply latency.

The robot is :class:`drivers.abb.egm_emulator.EgmRobotEmulator` in a process of its own
(as a controller is another machine); the sensor is :class:`drivers.abb.egm_driver.EgmDriver`
in this one (its link in a child process), with a 250 Hz asyncio loop calling ``stream``
as a servo loop at full rate would. The robot measures each cycle's reply latency, from
its ``EgmRobot`` leaving to the ``EgmSensor`` arriving, and counts the cycles that ended
without a reply. The target is a p99 below 1 ms.

The baseline, in the same run, is the floor this machine sets: the same kind of paced
sender in a child process, and a bare UDP echo (``recvfrom`` then ``sendto`` of the same
bytes, no protobuf, no reference) in a thread here, at the same SCHED_FIFO priorities
(70 for the robot, 60 for the sensor) where the system allows them.
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing as mp
import os
import select
import socket
import threading
import time
from multiprocessing.connection import Connection
from typing import Any, Final, Literal

import numpy as np

CYCLE_S: Final = 0.004
DURATION_S: Final = 30.0
BASELINE_S: Final = 10.0


def _fifo(priority: int) -> str:
    """Put the calling thread at SCHED_FIFO ``priority`` where allowed; says what it got."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return f"normal (SCHED_FIFO not allowed: {exc})"
    return f"SCHED_FIFO {priority}"


def _robot_process(sensor_port: int, duration_s: float, out: Connection) -> None:
    """Child: the emulated robot for ``duration_s``; sends its figures back."""
    from drivers.abb.egm_emulator import EgmRobotEmulator

    robot = EgmRobotEmulator(("127.0.0.1", sensor_port), comm_timeout_s=1.0, fifo_priority=70)
    robot.start()
    robot.wait_stopped(duration_s)
    robot.close()
    s = robot.stats
    out.send(
        {
            "cycles": s.cycles,
            "replies": s.replies,
            "missed": s.missed,
            "late": s.late,
            "stale_seqno": s.stale_seqno,
            "overruns": s.overruns,
            "rtt_s": list(s.rtt_s),
            "error": robot.error,
            "priority": robot.priority,
        }
    )
    out.close()


def _echo_sender_process(echo_port: int, duration_s: float, out: Connection) -> None:
    """Child: a bare paced sender, one datagram per cycle on absolute deadlines."""
    import numpy as np

    from drivers.abb.egm import RobotMessage, encode_robot

    payload = encode_robot(RobotMessage(seqno=1, tm_ms=0, q=np.zeros(6)))
    priority = _fifo(70)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    rtts: list[float] = []
    missed = 0
    t0 = time.monotonic()
    n = int(duration_s / CYCLE_S)
    for k in range(n):
        delay = t0 + k * CYCLE_S - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        t_sent = time.monotonic()
        sock.sendto(payload, ("127.0.0.1", echo_port))
        end = t0 + (k + 1) * CYCLE_S
        got = False
        while (left := end - time.monotonic()) > 0:
            if select.select([sock], [], [], left)[0]:
                sock.recvfrom(2048)
                rtts.append(time.monotonic() - t_sent)
                got = True
                break
        if not got:
            missed += 1
        while select.select([sock], [], [], 0)[0]:  # a late echo: not this cycle's
            sock.recvfrom(2048)
    sock.close()
    out.send({"cycles": n, "missed": missed, "rtt_s": rtts, "priority": priority})
    out.close()


def _percentiles_us(samples: list[float]) -> tuple[float, float, float]:
    if not samples:
        return (math.nan, math.nan, math.nan)
    arr = np.asarray(samples) * 1e6
    return (
        float(np.percentile(arr, 50)),
        float(np.percentile(arr, 99)),
        float(arr.max()),
    )


def _spawn(target: Any, port: int, duration_s: float) -> tuple[Any, Connection]:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=target, args=(port, duration_s, child), daemon=True)
    proc.start()
    child.close()
    return proc, parent


def _receive(proc: Any, conn: Connection, timeout_s: float) -> dict[str, Any]:
    if not conn.poll(timeout_s):
        proc.kill()
        raise RuntimeError("the benchmark's robot process sent no figures")
    figures: dict[str, Any] = conn.recv()
    proc.join(5.0)
    return figures


def _burn(stop: threading.Event) -> None:
    """Pure-Python work that holds the GIL, as a busy thread of a whole cell would."""
    x = 0
    while not stop.is_set():
        for i in range(1000):
            x += i * i


async def _egm_run(
    duration_s: float, link: Literal["process", "thread"] = "process"
) -> tuple[dict[str, Any], dict[str, Any]]:
    from drivers.abb.egm_config import EgmRobotConfig
    from drivers.abb.egm_driver import EgmDriver
    from drivers.sim.model import IRB2000

    # connect_timeout_s: the child imports numpy and protobuf before its first message
    cfg = EgmRobotConfig(
        host="127.0.0.1",
        bind_host="127.0.0.1",
        egm_port=0,
        timeout_ms=200,
        connect_timeout_s=60,
        link=link,
    )
    driver = EgmDriver(cfg)
    port = driver.listen()
    proc, conn = _spawn(_robot_process, port, duration_s)
    try:
        await driver.connect()
        home = IRB2000.home
        t0 = time.monotonic()
        k = 0
        # A servo loop at full rate: a slow 2° sway on J1 and J6, streamed every 4 ms,
        # until the robot has finished and sent its figures.
        while not conn.poll(0):
            t = time.monotonic() - t0
            if t > duration_s + 30.0:
                raise RuntimeError("the benchmark's robot process sent no figures")
            sway = np.radians(2.0 * math.sin(2 * math.pi * 0.5 * t))
            await driver.stream(home + sway * np.array([1.0, 0, 0, 0, 0, 1.0]))
            k += 1
            await asyncio.sleep(max(t0 + k * CYCLE_S - time.monotonic(), 0.0))
        egm = driver.link
        stats = egm.stats
        side = {
            "replies": stats.replies,
            "drained": stats.drained,
            "bad": stats.bad,
            "max_gap_s": stats.max_gap_s,
            "turnaround_s": list(stats.turnaround_s),
            "priority": egm.priority,
            "streams": k,
        }
        await driver.close()
        robot = _receive(proc, conn, 5.0)
    finally:
        await driver.close()
        if proc.is_alive():
            proc.kill()
    return robot, side


def _echo_run(duration_s: float) -> dict[str, Any]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    stop = threading.Event()

    def echo() -> None:
        _fifo(60)
        while not stop.is_set():
            try:
                data, addr = sock.recvfrom(2048)
            except TimeoutError:
                continue
            sock.sendto(data, addr)

    thread = threading.Thread(target=echo, name="udp-echo", daemon=True)
    thread.start()
    proc, conn = _spawn(_echo_sender_process, sock.getsockname()[1], duration_s)
    try:
        return _receive(proc, conn, duration_s + 30.0)
    finally:
        stop.set()
        thread.join(1.0)
        sock.close()


def _loaded_run(duration_s: float, link: Literal["process", "thread"]) -> dict[str, Any]:
    """The EGM loop again with a CPU-bound Python thread in the cell's process."""
    stop = threading.Event()
    burner = threading.Thread(target=_burn, args=(stop,), name="gil-load", daemon=True)
    burner.start()
    try:
        robot, _ = asyncio.run(_egm_run(duration_s, link))
    finally:
        stop.set()
        burner.join(1.0)
    return robot


def bench_abb(
    duration_s: float = DURATION_S,
    baseline_s: float = BASELINE_S,
    loaded_s: float = BASELINE_S,
    *,
    quick: bool = False,
) -> dict[str, Any]:
    """The EGM loop at 250 Hz for ``duration_s``: missed cycles, reply latency p50/p99.

    ``quick``: at most 5 s of loop, 3 s of baseline and 3 s per loaded run.

    Then the baseline (a bare UDP echo) for ``baseline_s``, and the loop twice more for
    ``loaded_s`` each (0: skip them) with a CPU-bound Python thread in the cell's process:
    with the link in its own process (the default), and in a thread of the cell's
    process, which shows what the GIL would cost it.
    """
    if quick:
        duration_s, baseline_s = min(duration_s, 5.0), min(baseline_s, 3.0)
        loaded_s = min(loaded_s, 3.0)
    robot, side = asyncio.run(_egm_run(duration_s))
    base = _echo_run(baseline_s)
    kinds: tuple[Literal["process", "thread"], ...] = ("process", "thread")
    loaded = {k: _loaded_run(loaded_s, k) for k in kinds} if loaded_s > 0 else {}
    p50, p99, pmax = _percentiles_us(robot["rtt_s"])
    t50, t99, tmax = _percentiles_us(side["turnaround_s"])
    b50, b99, bmax = _percentiles_us(base["rtt_s"])
    figures = {
        "cycles": robot["cycles"],
        "missed_cycles": robot["missed"],
        "late_replies": robot["late"],
        "stale_seqno": robot["stale_seqno"],
        "robot_overruns": robot["overruns"],
        "reply_p50_us": p50,
        "reply_p99_us": p99,
        "reply_max_us": pmax,
        "turnaround_p50_us": t50,
        "turnaround_p99_us": t99,
        "turnaround_max_us": tmax,
        "drained": side["drained"],
        "max_gap_ms": side["max_gap_s"] * 1e3,
        "baseline_cycles": base["cycles"],
        "baseline_missed": base["missed"],
        "baseline_p50_us": b50,
        "baseline_p99_us": b99,
        "baseline_max_us": bmax,
        "egm_thread": side["priority"],
    }
    n = max(robot["cycles"], 1)
    print(f"EGM loop, 250 Hz, {duration_s:g} s on loopback (robot in a child process)")
    print(f"  cycles                      : {robot['cycles']}")
    print(
        f"  missed cycles               : {robot['missed']} ({100 * robot['missed'] / n:.3f} %)"
        f", late replies {robot['late']}, stale seqno {robot['stale_seqno']}"
    )
    print(f"  reply latency p50 / p99     : {p50:7.1f} / {p99:7.1f} µs   (target p99 < 1000 µs)")
    print(f"  reply latency max           : {pmax:7.1f} µs")
    print(f"  driver turnaround p50 / p99 : {t50:7.1f} / {t99:7.1f} µs (max {tmax:.0f} µs)")
    print(
        f"  drained stale datagrams     : {side['drained']}, longest gap between robot "
        f"messages {side['max_gap_s'] * 1e3:.1f} ms"
    )
    print(
        f"  robot sender overruns       : {robot['overruns']}; robot thread: "
        f"{robot['priority']}, EGM link: {side['priority']}"
    )
    print(
        f"baseline: bare UDP echo, 250 Hz, {baseline_s:g} s, same machine "
        f"(sender {base['priority']})"
    )
    print(f"  missed cycles               : {base['missed']} of {base['cycles']}")
    print(f"  round trip p50 / p99        : {b50:7.1f} / {b99:7.1f} µs (max {bmax:.0f} µs)")
    if b50 > 0.0 and b99 > 0.0:
        figures["reply_p50_ratio_to_echo"] = p50 / b50
        figures["reply_p99_ratio_to_echo"] = p99 / b99
        print(f"  EGM reply / bare echo       : p50 {p50 / b50:.1f}×, p99 {p99 / b99:.1f}×")
    if robot["error"]:
        print(f"  robot: {robot['error']}")
    for kind, run in loaded.items():
        l50, l99, lmax = _percentiles_us(run["rtt_s"])
        ln = max(run["cycles"], 1)
        figures.update(
            {
                f"loaded_{kind}_cycles": run["cycles"],
                f"loaded_{kind}_missed": run["missed"],
                f"loaded_{kind}_p50_us": l50,
                f"loaded_{kind}_p99_us": l99,
            }
        )
        where = "its own process" if kind == "process" else "a thread of the cell's process"
        print(f"EGM loop, {loaded_s:g} s, a CPU-bound Python thread busy; the link in {where}")
        print(
            f"  missed cycles               : {run['missed']} of {run['cycles']} "
            f"({100 * run['missed'] / ln:.1f} %)"
        )
        print(f"  reply latency p50 / p99     : {l50:7.1f} / {l99:7.1f} µs (max {lmax:.0f} µs)")
    return figures
