"""The ``robot:`` section for ``driver: abb``: an IRC5 running the open RAPID server.

Plain pydantic and the arm's parameter table (:mod:`drivers.sim.model`, numpy only):
loading a config imports no socket and no driver. Angles in degrees, times in s unless the
key says ms, as everywhere in the cell's file.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from cell.core.schema import Section
from drivers.sim.model import IRB2000

Deg6 = tuple[float, float, float, float, float, float]
Positive = Annotated[float, Field(gt=0.0)]


def _six(v: tuple[float, ...]) -> Deg6:
    a, b, c, d, e, f = v
    return (a, b, c, d, e, f)


class RwsConfig(Section):
    """``robot.rws``: Robot Web Services, for the gripper's digital output.

    Attributes:
        url: the controller's RWS address (the WAN port; the emulator serves
            ``http://127.0.0.1:8080``); none: no RWS, so no gripper.
        username, password: RWS credentials (ABB's defaults).
        gripper_signal: the digital output that closes the gripper (1 closed); none: the
            cell has no gripper.
        network, unit: where the signal lives in the I/O system.
        timeout_s: one RWS request's time limit.
    """

    url: str | None = None
    username: str = "Default User"
    password: str = Field("robotics", repr=False)  # a secret: not in a repr or a log
    gripper_signal: str | None = Field(None, pattern=r"^[A-Za-z0-9_]{1,32}$")
    network: str = "Local"
    unit: str = "DRV_1"
    timeout_s: float = Field(2.0, gt=0, le=30)


class ReconnectConfig(Section):
    """``robot.reconnect``: the back-off between tries after the link is lost, s."""

    initial_s: float = Field(0.2, gt=0, le=10)
    max_s: float = Field(5.0, gt=0, le=60)


class AbbRobotConfig(Section):
    """``robot:`` with ``driver: abb``.

    Attributes:
        host: the controller's address.
        motion_port, state_port: the RAPID server's sockets (11000 and 11002).
        max_points: the most points in one downloaded trajectory: the RAPID buffer's size,
            200 in current abb_driver modules, 100 in older ones.
        stream_rate_hz: how often a servo move sends its next short trajectory.
        j23_coupled: a parallel-linkage arm (the IRB 2000): the controller's J3 is
            measured against the horizontal, so it reads J2 + J3 of the model.
        joint_limits_deg, max_speed_deg_s: the controller's limits (default: the IRB
            2000 table of :mod:`drivers.sim.model`).
        connect_timeout_s: a connection (and the first state) must come within this.
        reply_timeout_s: a request's reply must come within this, or the link is lost.
        state_timeout_s: a state stream silent for this long is a lost link (it runs at
            10 Hz).
        arrive_tolerance_deg: a move has arrived when every joint is this close.
    """

    driver: Literal["abb"] = "abb"
    host: str = "127.0.0.1"
    motion_port: int = Field(11000, ge=1, le=65535)
    state_port: int = Field(11002, ge=1, le=65535)
    max_points: int = Field(200, ge=2, le=10000)
    stream_rate_hz: float = Field(10.0, gt=0, le=50)
    j23_coupled: bool = False
    joint_limits_deg: tuple[Deg6, Deg6] = (_six(IRB2000.limits_deg[0]), _six(IRB2000.limits_deg[1]))
    max_speed_deg_s: tuple[Positive, Positive, Positive, Positive, Positive, Positive] = _six(
        IRB2000.max_speed_deg_s
    )
    connect_timeout_s: float = Field(3.0, gt=0, le=60)
    reply_timeout_s: float = Field(2.0, gt=0, le=60)
    state_timeout_s: float = Field(1.0, gt=0, le=60)
    arrive_tolerance_deg: float = Field(0.2, gt=0, le=5)
    reconnect: ReconnectConfig = ReconnectConfig()
    rws: RwsConfig = RwsConfig()

    @model_validator(mode="after")
    def _check(self) -> AbbRobotConfig:
        lo, hi = self.joint_limits_deg
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError("joint_limits_deg: each lower limit must be below its upper")
        if self.motion_port == self.state_port:
            raise ValueError("motion_port and state_port must differ")
        if self.rws.gripper_signal is not None and self.rws.url is None:
            raise ValueError("rws.gripper_signal needs rws.url: the gripper is set through RWS")
        return self
