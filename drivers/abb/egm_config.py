"""The EGM backend's config keys: ``robot: {driver: abb-egm, host, egm_port, ...}``.

Pure pydantic: importing this module opens no socket and loads no protobuf, so that a
config file loads without the driver (:mod:`cell.config`). Units as the keys say: ms,
s, degrees.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from cell.core.schema import Section

Deg = Annotated[float, Field(ge=-720.0, le=720.0, allow_inf_nan=False)]
Joints6 = tuple[Deg, Deg, Deg, Deg, Deg, Deg]
Speed = Annotated[float, Field(gt=0.0, le=1000.0)]


class EgmRobotConfig(Section):
    """``robot:`` an ABB controller streaming joint references over EGM (option 689-1).

    The controller starts the exchange: its UdpUc device sends to this computer's
    ``egm_port``, and the driver replies to whatever address a message came from.

    Attributes:
        driver: ``abb-egm``.
        host: the controller's IP address; datagrams from any other host are ignored
            and counted.
        egm_port: the UDP port this computer listens on (the UdpUc device's remote port);
            0 takes any free port (:meth:`EgmDriver.listen` tells which).
        bind_host: the local address to listen on (``0.0.0.0``: every interface).
        timeout_ms: silence from the robot longer than this is a fault: ``stream`` and
            ``move_joints`` raise and the robot, receiving nothing, holds.
        connect_timeout_s: how long ``connect`` waits for the first message (the RAPID
            program must be in EGMRunJoint by then).
        limits_deg: (lower, upper) joint limits; default the cell's IRB 2000 table.
        max_speed_deg_s: per-joint speed limits; default the IRB 2000 table.
        arrive_tol_deg: a ``move_joints`` has arrived when every joint's feedback is this
            close to its target.
        j23_coupled: the controller reports J3 relative to the ground (a parallel-linkage
            arm such as the IRB 2000): the cell's J3 is the controller's J3 minus J2.
        realtime_priority: run the EGM loop at SCHED_FIFO where allowed.
        link: ``process`` runs the EGM loop in a child process, out of reach of the cell's
            GIL; ``thread`` in a thread of the cell's process (misses cycles whenever a
            Python thread there is busy).
    """

    driver: Literal["abb-egm"] = "abb-egm"
    host: str = Field(min_length=1, description="the robot controller's IP address")
    egm_port: int = Field(
        6510, ge=0, le=65535, description="UDP port the driver listens on (0: any free one)"
    )
    bind_host: str = Field("0.0.0.0", min_length=1, description="local address to listen on")
    timeout_ms: float = Field(
        100.0, ge=8.0, le=10_000.0, description="robot silence longer than this is a fault"
    )
    connect_timeout_s: float = Field(5.0, gt=0.0, le=120.0)
    limits_deg: tuple[Joints6, Joints6] | None = Field(
        None, description="(lower, upper) joint limits; default the IRB 2000 table"
    )
    max_speed_deg_s: tuple[Speed, Speed, Speed, Speed, Speed, Speed] | None = Field(
        None, description="per-joint speed limits; default the IRB 2000 table"
    )
    arrive_tol_deg: float = Field(0.05, gt=0.0, le=5.0)
    j23_coupled: bool = False
    realtime_priority: bool = True
    link: Literal["process", "thread"] = "process"

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        if any(c.isspace() for c in v):
            raise ValueError("give the controller's address without spaces, e.g. 192.168.125.1")
        return v

    @model_validator(mode="after")
    def _limits(self) -> EgmRobotConfig:
        if self.limits_deg is not None:
            lo, hi = self.limits_deg
            if any(a >= b for a, b in zip(lo, hi, strict=True)):
                raise ValueError("limits_deg: every lower limit must be below its upper limit")
        return self
