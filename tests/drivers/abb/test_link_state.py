"""The cell's link_lost state with the ABB driver: entered when the link drops while the
cell is idle, shown by the status, and left by a reset only once the link is back."""

from __future__ import annotations

import asyncio
import time

import pytest

from cell.config import parse_config
from cell.core.errors import LinkLost
from cell.runtime.clock import WallClock
from cell.runtime.coordinator import CellRuntime
from cell.runtime.store import Store
from drivers.abb.driver import AbbRobot
from drivers.abb.emulator import AbbControllerEmulator

pytestmark = pytest.mark.serial  # the robot link's state on the wall clock


def test_reset_leaves_link_lost_only_after_reconnection() -> None:
    async def body() -> None:
        emu = AbbControllerEmulator(motion_port=0, state_port=0, rws_port=None)
        await emu.start()
        robot_cfg = {
            "driver": "abb",
            "motion_port": emu.motion_port,
            "state_port": emu.state_port,
            "state_timeout_s": 1.0,
            "connect_timeout_s": 0.5,
            "reconnect": {"initial_s": 0.05, "max_s": 0.1},
        }
        cam = {"name": "c", "distance": 2.5, "azimuth": 0, "elevation": 10}
        config = parse_config(
            {"robot": robot_cfg, "cameras": [cam], "control": {"realtime_priority": False}}
        )
        origin = time.monotonic()
        robot = AbbRobot(config.robot, time_origin=origin)  # type: ignore[arg-type]
        runtime = CellRuntime(
            config,
            robot=robot,
            cameras={},
            clock=WallClock(origin),
            store=Store(":memory:"),
            detectors={},
        )
        await runtime.start()
        try:
            assert (await runtime.status()).state == "idle"
            emu.faults.stall_state = True  # the state stream goes quiet: the link is lost
            t_end = time.monotonic() + 3
            while robot.link_up:
                assert time.monotonic() < t_end
                await asyncio.sleep(0.02)
            st = await runtime.status()
            assert st.state == "link_lost" and st.robot_link is not None
            assert not st.robot_link["up"] and "no joint state" in st.robot_link["last_error"]
            assert st.faults[-1].code == "DRIVER_UNAVAILABLE"
            with pytest.raises(LinkLost, match="still down"):
                await runtime.reset()  # reconnection keeps failing while the stream is quiet
            emu.faults.stall_state = False
            while not robot.link_up:
                assert time.monotonic() < t_end + 3
                await asyncio.sleep(0.02)
            assert (await runtime.status()).state == "link_lost"  # until the reset
            await runtime.reset()
            assert (await runtime.status()).state == "idle"
        finally:
            await runtime.close()
            await emu.close()

    asyncio.run(asyncio.wait_for(body(), 20))
