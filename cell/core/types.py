"""Plain data shared across the cell: frames, detections, joint states.

No behaviour lives here, only the shapes that cross module boundaries. Units: pixels for
image points, radians and rad/s for joints, seconds for times.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]

N_JOINTS = 6


@dataclass(frozen=True)
class Frame:
    """One camera image.

    Attributes:
        camera: the camera's configured name.
        seq: capture sequence number, counting from 0 per camera.
        t_capture: capture time in seconds on the cell's clock (wall or virtual).
        image: H×W×3 BGR uint8 image, as a real camera delivers it.
        t_exposure: when the exposure happened (s, cell clock), where the camera's
            backend reports it (a V4L2 buffer's timestamp); None where it does not.
        t_arrival: when the frame reached the host (s, cell clock): what latency is
            counted from. None where the camera does not say (a simulated camera, whose
            frames arrive at ``t_capture``).
    """

    camera: str
    seq: int
    t_capture: float
    image: Image
    t_exposure: float | None = None
    t_arrival: float | None = None


@dataclass(frozen=True)
class MarkerDetection:
    """The four marker dots found in one image.

    Attributes:
        points: 4×2 dot centres in pixels, sub-pixel, ordered clockwise from the upper-left
            dot of the marker (the wide edge of the trapezoid is the top).
        blob_areas: 4 dot areas in pixels².
        polygon_fit_px: how far the trapezoid's contour strays from its 4-gon, in pixels.
        affine_rms_px: RMS residual of the affine fit of the reference dots to these
            points, in pixels; NaN when no reference is set. The tracker fits the marker's
            nominal dot layout; a per-camera filter with reference points fits those.
    """

    points: FloatArray
    blob_areas: FloatArray
    polygon_fit_px: float
    affine_rms_px: float = float("nan")


@dataclass(frozen=True)
class DiceDetection:
    """One die found in one image.

    Attributes:
        color: the colour's name, as configured for the dice finder (e.g. "green").
        center: centre of the die's top face in pixels (where its diagonals cross).
        corners: 4×2 corners of the visible top face in pixels, clockwise on screen from
            the corner nearest the image's upper-left; they give the affine frame that
            teach-by-showing needs.
        area_px: area of the die's whole silhouette in pixels².
        edge: the image of the die's vertical edge, from a top-face corner down to the
            bottom corner below it (2, px), or None where the silhouette shows no side.
        centroid: the silhouette's area centroid (2, px): the image of the die's centre,
            the centre of symmetry of a cube's silhouette under weak perspective.
    """

    color: str
    center: FloatArray
    corners: FloatArray
    area_px: float
    edge: FloatArray | None = None
    centroid: FloatArray | None = None


class ControllerFault(enum.StrEnum):
    """Stable codes for what a robot controller reports as wrong (``ControllerStatus.faults``).

    Manual mode is no fault: it is the ``manual`` flag.
    """

    ESTOP = "ESTOP"  # an emergency stop is engaged
    MOTORS_OFF = "MOTORS_OFF"  # the drives are not powered
    CONTROLLER_ERROR = "CONTROLLER_ERROR"  # the controller reports an error of its own
    MOTION_IMPOSSIBLE = "MOTION_IMPOSSIBLE"  # it says it cannot move (any reason)
    RAPID_STOPPED = "RAPID_STOPPED"  # the RAPID program does not execute
    MCI_STOPPED = "MCI_STOPPED"  # EGM's motion-control interface is stopped or in error


@dataclass(frozen=True)
class ControllerStatus:
    """The robot controller's own state, as its driver decoded it (None: not reported).

    Attributes:
        e_stopped: an emergency stop is engaged.
        motors_on: the drives are powered.
        manual: the controller is in manual mode (the pendant's key switch; reduced speed).
        in_error: the controller reports an error (``error_code`` says which, where known).
        motion_possible: the controller says it can execute motion now.
        rapid_running: the RAPID program executes.
        mci_state: EGM's motion-control interface (``running``, ``stopped``, ``error``,
            ``undefined``), None for a driver without EGM.
        error_code: the controller's error number, or None.
        source: which message said it (``simple_message STATUS``, ``EGM``,
            ``simulated controller``), or ``none`` before any did.
    """

    e_stopped: bool | None = None
    motors_on: bool | None = None
    manual: bool | None = None
    in_error: bool | None = None
    motion_possible: bool | None = None
    rapid_running: bool | None = None
    mci_state: str | None = None
    error_code: int | None = None
    source: str = "none"

    @property
    def faults(self) -> tuple[ControllerFault, ...]:
        """The stable codes of what is wrong now; empty when nothing (known) is."""
        out: list[ControllerFault] = []
        if self.e_stopped:
            out.append(ControllerFault.ESTOP)
        if self.motors_on is False:
            out.append(ControllerFault.MOTORS_OFF)
        if self.in_error:
            out.append(ControllerFault.CONTROLLER_ERROR)
        if self.motion_possible is False:
            out.append(ControllerFault.MOTION_IMPOSSIBLE)
        if self.rapid_running is False:
            out.append(ControllerFault.RAPID_STOPPED)
        if self.mci_state in ("stopped", "error"):
            out.append(ControllerFault.MCI_STOPPED)
        return tuple(out)


#: What a driver that reports nothing of its controller says.
UNKNOWN_CONTROLLER = ControllerStatus()


@dataclass(frozen=True)
class JointState:
    """The robot's joint state as its driver reports it.

    Attributes:
        q: joint positions in rad, J1..J6.
        dq: joint velocities in rad/s.
        t: time of the reading in seconds on the cell's clock.
        moving: the controller is executing motion.
        gripper_closed: the gripper's last commanded state.
        holding: an object is held by the gripper (known in simulation; on a real cell,
            what the gripper's sensor says, or False when it has none).
        faults: driver-reported fault texts; empty when healthy.
        controller: the controller's own state (e-stop, drives, mode, error), as the
            driver decoded it; all None for a driver that cannot tell.
    """

    q: FloatArray
    dq: FloatArray
    t: float
    moving: bool = False
    gripper_closed: bool = False
    holding: bool = False
    faults: tuple[str, ...] = field(default_factory=tuple)
    controller: ControllerStatus = UNKNOWN_CONTROLLER
